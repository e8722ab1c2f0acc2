"""The KITTI pixel convention end to end (stated once, in ``depthformer.data.kitti``): the
training K is ``P_rect`` read 0-based, the Eigen ground truth keeps the published −1 shift."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from depthformer.data.kitti import KittiRawDataset, calibrated_intrinsics, read_calibration
from depthformer.evaluation.export_gt import project_velodyne, velodyne_projection
from depthformer.geometry import project, resize_intrinsics

DATE = "2011_09_26"
NET_HW = (192, 640)


def _velodyne_point(calib_dir, X_cam2: np.ndarray) -> np.ndarray:
    """The Velodyne coordinates of a point given in camera 2's frame (P_rect_02 = K [I | t])."""
    velo, cam = read_calibration(calib_dir / "calib_velo_to_cam.txt"), read_calibration(calib_dir / "calib_cam_to_cam.txt")
    P = cam["P_rect_02"].reshape(3, 4)
    t = np.linalg.solve(P[:, :3], P[:, 3])  # camera 2's offset from the rectified camera 0
    T_cam_velo = np.eye(4)
    T_cam_velo[:3, :3], T_cam_velo[:3, 3] = velo["R"].reshape(3, 3), velo["T"]
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam["R_rect_00"].reshape(3, 3)
    X_rect = np.append(X_cam2 - t, 1.0)  # P_rect_02 · X_rect = K (X_rect + t)
    return (np.linalg.inv(R_rect @ T_cam_velo) @ X_rect)[:3]


@pytest.mark.parametrize("uv", [(400.3, 150.2), (10.6, 300.8), (1000.0, 20.4)])
def test_ground_truth_sits_one_pixel_up_left_of_the_training_projection(kitti_fixture, uv):
    calib_dir = kitti_fixture / DATE
    K_raw, raw_hw = calibrated_intrinsics(calib_dir / "calib_cam_to_cam.txt", "l")
    u, v = uv
    z = 17.5
    X_cam2 = z * np.linalg.solve(K_raw, [u, v, 1.0])  # seen at (u, v) by our 0-based geometry
    uv_ours, z_ours = project(torch.tensor(X_cam2)[None, :, None], torch.tensor(K_raw)[None])
    assert torch.allclose(uv_ours[0, :, 0], torch.tensor([u, v], dtype=torch.float64), atol=1e-9)

    scan = np.append(_velodyne_point(calib_dir, X_cam2), 0.5)[None].astype(np.float32)
    gt = project_velodyne(scan, velodyne_projection(calib_dir, 2))
    rows, cols = np.nonzero(gt)
    assert (rows.tolist(), cols.tolist()) == ([round(v) - 1], [round(u) - 1])  # the published shift
    assert gt[rows[0], cols[0]] == pytest.approx(z, abs=1e-3)  # z-depth in camera 2's frame

    # At the network size the same point lands where the pixel-centre resize puts (u, v).
    K_net = resize_intrinsics(K_raw, raw_hw, NET_HW)
    uv_net, _ = project(torch.tensor(X_cam2)[None, :, None], torch.tensor(K_net)[None])
    sy, sx = NET_HW[0] / raw_hw[0], NET_HW[1] / raw_hw[1]
    expected = torch.tensor([(u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5], dtype=torch.float64)
    assert torch.allclose(uv_net[0, :, 0], expected, atol=1e-6)


def test_training_intrinsics_are_p_rect_unshifted(kitti_fixture):
    root = kitti_fixture
    P = read_calibration(root / DATE / "calib_cam_to_cam.txt")["P_rect_02"].reshape(3, 4)
    dataset = KittiRawDataset(root, root / "test_files.txt", *NET_HW, context_offsets=(-1,))
    K = dataset[0].K.double().numpy()
    np.testing.assert_allclose(K, resize_intrinsics(P[:, :3], (375, 1242), NET_HW), rtol=1e-6)
    assert K[0, 2] == pytest.approx((P[0, 2] + 0.5) * NET_HW[1] / 1242 - 0.5, rel=1e-6)

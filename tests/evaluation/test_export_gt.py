"""export-gt: Velodyne projection on the real KITTI scans, the published pixel convention, the
nearest-point rule, annotated maps, the .npz file and its errors."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from depthformer.cli import EXIT_INPUT_ERROR, main
from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence, write_kitti_layout
from depthformer.errors import InputError
from depthformer.evaluation.export_gt import (
    GroundTruth,
    VelodyneProjection,
    export_ground_truth,
    load_ground_truth,
    load_velodyne_points,
    project_velodyne,
    save_ground_truth,
    velodyne_projection,
)

DRIVE = "2011_09_26/2011_09_26_drive_0013_sync"


@pytest.fixture(scope="module")
def kitti_mini(kitti_fixture) -> Path:
    return kitti_fixture


@pytest.fixture(scope="module")
def eigen_mini(kitti_mini) -> GroundTruth:
    return export_ground_truth(kitti_mini, "eigen", kitti_mini / "test_files.txt")


def _published_depth_map(calib_dir: Path, velo_path: Path) -> np.ndarray:
    """Monodepth2's ``generate_depth_map`` (cam 2), transcribed literally as the reference."""

    def read(path: Path) -> dict[str, np.ndarray]:
        out = {}
        for line in path.read_text().splitlines():
            key, value = line.split(":", 1)
            try:
                out[key] = np.array([float(x) for x in value.split()])
            except ValueError:
                pass
        return out

    cam2cam, velo2cam = read(calib_dir / "calib_cam_to_cam.txt"), read(calib_dir / "calib_velo_to_cam.txt")
    velo2cam = np.vstack((np.hstack((velo2cam["R"].reshape(3, 3), velo2cam["T"][:, None])), [0, 0, 0, 1.0]))
    im_shape = cam2cam["S_rect_02"][::-1].astype(np.int32)
    R_cam2rect = np.eye(4)
    R_cam2rect[:3, :3] = cam2cam["R_rect_00"].reshape(3, 3)
    P_velo2im = cam2cam["P_rect_02"].reshape(3, 4) @ R_cam2rect @ velo2cam
    velo = np.fromfile(velo_path, dtype=np.float32).reshape(-1, 4)
    velo[:, 3] = 1.0
    velo = velo[velo[:, 0] >= 0, :]
    pts = (P_velo2im @ velo.T).T
    pts[:, :2] = pts[:, :2] / pts[:, 2][..., None]
    pts[:, 0] = np.round(pts[:, 0]) - 1
    pts[:, 1] = np.round(pts[:, 1]) - 1
    ok = (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] < im_shape[1]) & (pts[:, 1] < im_shape[0])
    pts = pts[ok, :]
    depth = np.zeros(im_shape[:2])
    depth[pts[:, 1].astype(int), pts[:, 0].astype(int)] = pts[:, 2]
    inds = pts[:, 1] * (im_shape[1] - 1) + pts[:, 0] - 1  # the published sub2ind, verbatim
    for dd in [item for item, count in Counter(inds).items() if count > 1]:
        where = np.where(inds == dd)[0]
        depth[int(pts[where[0], 1]), int(pts[where[0], 0])] = pts[where, 2].min()
    depth[depth < 0] = 0
    return depth


def test_real_scans_project_thousands_of_points(eigen_mini):
    assert len(eigen_mini) == 1 and eigen_mini.source == "velodyne"
    assert eigen_mini.lines[0] == f"{DRIVE} 0000000100 l"
    for depth in eigen_mini.depths:
        assert depth.shape == (375, 1242) and depth.dtype == np.float32
        valid = depth[depth > 0]
        assert 10_000 < valid.size < 40_000
        assert 1.5 < valid.min() < 6.0 and 60.0 < valid.max() < 90.0
        H = depth.shape[0]
        assert (depth[H // 2 :] > 0).sum() > 2 * (depth[: H // 2] > 0).sum()  # the sensor sits above the scene


def test_matches_the_published_projection(kitti_mini, eigen_mini):
    for line, ours in zip(eigen_mini.lines, eigen_mini.depths):
        frame = line.split()[1]
        reference = _published_depth_map(kitti_mini / "2011_09_26", kitti_mini / DRIVE / f"velodyne_points/data/{frame}.bin")
        assert ours.shape == reference.shape
        np.testing.assert_array_equal(ours > 0, reference > 0)
        np.testing.assert_allclose(ours, reference, rtol=1e-6)


def _camera_projection(f: float = 100.0, cx: float = 50.0, cy: float = 40.0) -> VelodyneProjection:
    # Velodyne axes (x forward, y left, z up) → camera (x right, y down, z forward), then K.
    P = np.array([[cx, -f, 0.0, 0.0], [cy, 0.0, -f, 0.0], [1.0, 0.0, 0.0, 0.0]])
    return VelodyneProjection(P, height=80, width=100)


def test_rounding_then_minus_one_shift():
    proj = _camera_projection()
    # z = 10 m at (u, v) = (10.4, 20.6): u = 50 − 100·y/10 → y = 3.96; v = 40 − 100·z/10 → z = 1.94.
    depth = project_velodyne(np.array([[10.0, 3.96, 1.94, 0.5]], np.float32), proj)
    assert np.argwhere(depth > 0).tolist() == [[20, 9]]  # row round(20.6) − 1, column round(10.4) − 1
    assert depth[20, 9] == pytest.approx(10.0, rel=1e-6)


def test_nearest_point_wins_and_points_behind_are_dropped():
    proj = _camera_projection()
    near = [5.0, 0.0, 0.0, 1.0]  # on the optical axis: (u, v) = (50, 40) → pixel (39, 49)
    far = [20.0, 0.0, 0.0, 1.0]
    behind = [-5.0, 0.0, 0.0, 1.0]
    for points in ([near, far], [far, near], [far, behind, near]):
        depth = project_velodyne(np.array(points, np.float32), proj)
        assert (depth > 0).sum() == 1 and depth[39, 49] == pytest.approx(5.0)


def test_projection_composes_the_days_calibration(kitti_mini):
    proj = velodyne_projection(kitti_mini / "2011_09_26", camera=2)
    assert (proj.height, proj.width) == (375, 1242)
    # A point 20 m ahead of the sensor lands near the principal point; the camera sits 0.27 m ahead of it.
    image = proj.P_velo_img @ np.array([20.0, 0.0, 0.0, 1.0])
    assert image[2] == pytest.approx(20.0 - 0.27, abs=0.02)
    assert abs(image[0] / image[2] - 609.6) < 30 and abs(image[1] / image[2] - 172.9) < 30


def test_annotated_maps_of_the_improved_split(tmp_path):
    seq = generate_sequence(5, SyntheticSceneSpec(height=32, width=64, num_frames=3, num_boxes=1))
    write_kitti_layout(seq, tmp_path, date="2011_01_01", drive=1)
    lines = tmp_path / "lines.txt"
    lines.write_text("2011_01_01/2011_01_01_drive_0001_sync 1 l\n2011_01_01/2011_01_01_drive_0001_sync 2 l\n")
    gt = export_ground_truth(tmp_path, "eigen_benchmark", lines)
    assert gt.source == "annotated" and len(gt) == 2
    expected = np.clip(np.rint(seq.depths[1].astype(np.float64) * 256), 0, 65535) / 256
    np.testing.assert_allclose(gt.depths[0], expected, atol=1e-6)


def test_missing_scan_names_the_file(kitti_mini, tmp_path):
    lines = tmp_path / "lines.txt"
    lines.write_text(f"{DRIVE} 101 l\n")  # frame 101 has an image but no scan
    with pytest.raises(InputError, match="0000000101.bin"):
        export_ground_truth(kitti_mini, "eigen", lines)
    with pytest.raises(InputError, match="nope.bin"):
        load_velodyne_points(tmp_path / "nope.bin")


def test_npz_round_trip_stacked_and_mixed_sizes(tmp_path):
    same = GroundTruth([np.ones((4, 5), np.float32), np.zeros((4, 5), np.float32)], ["a 1 l", "a 2 l"], "eigen", "velodyne")
    mixed = GroundTruth([np.ones((4, 5), np.float32), np.full((3, 6), 2.0, np.float32)], ["a 1 l", "b 2 l"], "x", "annotated")
    for gt in (same, mixed):
        path = save_ground_truth(gt, tmp_path / f"{gt.split}.npz")
        back = load_ground_truth(path)
        assert back.lines == gt.lines and back.split == gt.split and back.source == gt.source
        for a, b in zip(back.depths, gt.depths):
            np.testing.assert_array_equal(a, b)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eigen.npz", "x.npz"]  # no temporaries left


def test_cli_export_gt(kitti_mini, tmp_path, capsys):
    out = tmp_path / "gt_depths.npz"
    code = main(["export-gt", "--data", str(kitti_mini), "--split", "eigen",
                 "--split-file", str(kitti_mini / "test_files.txt"), "--out", str(out)])
    assert code == 0
    assert "wrote 1 velodyne ground-truth maps" in capsys.readouterr().out
    assert len(load_ground_truth(out)) == 1
    # The packaged 697-frame list needs scans this folder does not have: one line, exit code 2.
    assert main(["export-gt", "--data", str(kitti_mini), "--out", str(tmp_path / "all.npz")]) == EXIT_INPUT_ERROR
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Velodyne scan not found" in err[0] and ".bin" in err[0]
    assert not (tmp_path / "all.npz").exists()

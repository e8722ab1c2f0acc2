"""Tests of the synthetic driving-sequence generator (depthformer/data/synthetic.py)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from depthformer.data.synthetic import (
    SyntheticSceneSpec,
    SyntheticSequence,
    generate_sequence,
    write_kitti_layout,
)

SMALL = SyntheticSceneSpec(height=96, width=320, num_frames=8, static_frames=3)


@pytest.fixture(scope="module")
def seq() -> SyntheticSequence:
    return generate_sequence(3, SMALL)


@pytest.fixture(scope="module")
def seq_full() -> SyntheticSequence:
    return generate_sequence(5, SyntheticSceneSpec(num_frames=6))


def _warp_error(seq: SyntheticSequence, tgt: int, ctx: int,
                T_ctx_tgt: np.ndarray, valid_ref: np.ndarray | None = None
                ) -> tuple[float, np.ndarray]:
    """Mean |I_tgt - I_ctx(warped)| / 255 over static, in-view, unoccluded target pixels.

    Returns (error, valid mask (H, W)); ``valid_ref`` replaces the mask when given.
    """
    _, height, width = seq.depths.shape
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pix = np.stack([u, v, np.ones_like(u)], -1)
    X = seq.depths[tgt][..., None].astype(np.float64) * (pix @ np.linalg.inv(seq.K).T)
    Xc = X @ T_ctx_tgt[:3, :3].T + T_ctx_tgt[:3, 3]
    z = Xc[..., 2]
    proj = Xc @ seq.K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uc, vc = proj[..., 0] / proj[..., 2], proj[..., 1] / proj[..., 2]
    inside = (z > 1e-3) & (uc >= 0) & (uc <= width - 1) & (vc >= 0) & (vc <= height - 1)
    uc, vc = np.where(inside, uc, 0.0), np.where(inside, vc, 0.0)
    warped = cv2.remap(seq.images[ctx].astype(np.float32), uc.astype(np.float32),
                       vc.astype(np.float32), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    if valid_ref is None:
        ni, nj = np.rint(vc).astype(int), np.rint(uc).astype(int)
        depth_ctx = seq.depths[ctx][ni, nj]
        unoccluded = np.abs(depth_ctx - z) < 0.03 * z
        valid = inside & unoccluded & ~seq.dynamic[tgt] & ~seq.dynamic[ctx][ni, nj]
    else:
        valid = valid_ref
    err = np.abs(warped - seq.images[tgt].astype(np.float32)).mean(-1) / 255.0
    return float(err[valid].mean()), valid


def test_shapes_and_dtypes(seq: SyntheticSequence) -> None:
    n, h, w = SMALL.num_frames, SMALL.height, SMALL.width
    assert seq.images.shape == (n, h, w, 3) and seq.images.dtype == np.uint8
    assert seq.depths.shape == (n, h, w) and seq.depths.dtype == np.float32
    assert seq.dynamic.shape == (n, h, w) and seq.dynamic.dtype == np.bool_
    assert seq.K.shape == (3, 3) and seq.K.dtype == np.float64
    assert seq.T_world_cam.shape == (n, 4, 4) and seq.T_world_cam.dtype == np.float64
    assert seq.T_ctx_tgt(0, 1).shape == (4, 4)
    np.testing.assert_allclose(seq.K[:2, 2], [0.5 * w - 0.5, 0.5 * h - 0.5])


def test_poses_are_rigid_and_T_ctx_tgt_convention(seq: SyntheticSequence) -> None:
    for T in seq.T_world_cam:
        R = T[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
    T = seq.T_ctx_tgt(2, 5)
    expected = np.linalg.inv(seq.T_world_cam[2]) @ seq.T_world_cam[5]
    np.testing.assert_allclose(T, expected, atol=1e-10)
    np.testing.assert_allclose(seq.T_ctx_tgt(4, 4), np.eye(4), atol=1e-12)
    # forward drive: the target camera's centre lies ahead (z > 0) in an earlier camera
    moved = [i for i in range(1, SMALL.num_frames)
             if not np.array_equal(seq.T_world_cam[i], seq.T_world_cam[i - 1])]
    for i in moved:
        step = seq.T_ctx_tgt(i - 1, i)[:3, 3]
        assert 0.45 < step[2] < 1.55 and np.linalg.norm(step) < 1.6


def test_determinism_and_seed_dependence(seq: SyntheticSequence) -> None:
    again = generate_sequence(3, SMALL)
    for name in ("images", "depths", "dynamic", "K", "T_world_cam"):
        np.testing.assert_array_equal(getattr(again, name), getattr(seq, name))
    other = generate_sequence(4, SMALL)
    assert not np.array_equal(other.images, seq.images)
    assert not np.array_equal(other.depths, seq.depths)
    assert not np.allclose(other.T_world_cam, seq.T_world_cam)


def test_depth_positive_finite_and_bounded(seq: SyntheticSequence) -> None:
    assert np.isfinite(seq.depths).all()
    assert (seq.depths > 0.5).all()
    assert seq.depths.max() < SMALL.far_depth + 40.0
    # the backdrop is there: some pixels are far away
    assert (seq.depths > 150.0).mean() > 0.02


def test_road_depth_matches_plane_analytically() -> None:
    spec = SyntheticSceneSpec(height=96, width=320, num_frames=2, num_boxes=0,
                              static_frames=0, rotation_amplitude_deg=(0.0, 0.0, 0.0))
    s = generate_sequence(11, spec)
    fy, cy = s.K[1, 1], s.K[1, 2]
    rows = np.arange(spec.height - 20, spec.height)
    cols = slice(spec.width // 2 - 40, spec.width // 2 + 40)
    expected = spec.camera_height * fy / (rows - cy)
    for depth in s.depths:
        np.testing.assert_allclose(depth[rows, cols], expected[:, None].repeat(80, 1),
                                   rtol=1e-5)


def test_road_points_lie_on_the_ground_plane(seq: SyntheticSequence) -> None:
    """With pitch/roll: backproject bottom-centre pixels to the world, y = camera height."""
    h, w = SMALL.height, SMALL.width
    v, u = np.mgrid[h - 12:h, w // 2 - 30:w // 2 + 30].astype(np.float64)
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(seq.K).T
    for i in range(SMALL.num_frames):
        X = seq.depths[i, h - 12:h, w // 2 - 30:w // 2 + 30, None] * rays
        world = X @ seq.T_world_cam[i, :3, :3].T + seq.T_world_cam[i, :3, 3]
        np.testing.assert_allclose(world[..., 1], SMALL.camera_height, atol=2e-3)


def test_photometric_consistency_under_true_pose(seq_full: SyntheticSequence) -> None:
    s = seq_full
    n = len(s.images)
    pairs = [(tgt, ctx) for tgt in range(n) for ctx in (tgt - 1, tgt + 2) if 0 <= ctx < n
             and not np.array_equal(s.T_world_cam[tgt], s.T_world_cam[ctx])]
    assert len(pairs) >= 3
    for tgt, ctx in pairs[:: max(len(pairs) // 3, 1)][:3]:
        err, valid = _warp_error(s, tgt, ctx, s.T_ctx_tgt(ctx, tgt))
        assert valid.mean() > 0.5
        assert err < 8.0 / 255.0, f"({tgt}, {ctx}): {err * 255:.2f}/255"
        wrong = s.T_ctx_tgt(ctx, tgt).copy()
        wrong[2, 3] += 0.5  # half a metre too far
        err_wrong, _ = _warp_error(s, tgt, ctx, wrong, valid_ref=valid)
        assert err_wrong > 2.0 * err, (err, err_wrong)
        rot = np.deg2rad(1.0)
        R_err = np.array([[np.cos(rot), 0, np.sin(rot)], [0, 1, 0], [-np.sin(rot), 0, np.cos(rot)]])
        wrong = s.T_ctx_tgt(ctx, tgt).copy()
        wrong[:3, :3] = R_err @ wrong[:3, :3]
        err_rot, _ = _warp_error(s, tgt, ctx, wrong, valid_ref=valid)
        assert err_rot > 2.0 * err, (err, err_rot)


def test_static_stretch(seq: SyntheticSequence) -> None:
    same = [np.array_equal(seq.T_world_cam[i], seq.T_world_cam[i + 1])
            for i in range(SMALL.num_frames - 1)]
    assert sum(same) == SMALL.static_frames - 1
    first = same.index(True)
    assert all(same[first:first + SMALL.static_frames - 1])
    for i in range(first, first + SMALL.static_frames - 1):
        static = ~seq.dynamic[i] & ~seq.dynamic[i + 1]
        assert static.mean() > 0.5
        np.testing.assert_array_equal(seq.images[i][static], seq.images[i + 1][static])
        np.testing.assert_array_equal(seq.depths[i][static], seq.depths[i + 1][static])
    no_stretch = generate_sequence(3, SyntheticSceneSpec(height=32, width=64, num_frames=6,
                                                         static_frames=0))
    assert not any(np.array_equal(a, b) for a, b in zip(no_stretch.T_world_cam[:-1],
                                                         no_stretch.T_world_cam[1:]))


def test_dynamic_mask_follows_moving_boxes(seq: SyntheticSequence) -> None:
    assert seq.dynamic.any(axis=(1, 2)).mean() >= 0.5  # moving vehicles seen in most frames
    static_world = generate_sequence(3, SyntheticSceneSpec(height=96, width=320, num_frames=8,
                                                           moving_fraction=0.0))
    assert not static_world.dynamic.any()
    # on the static stretch the dynamic pixels are exactly where the images change
    same = [i for i in range(SMALL.num_frames - 1)
            if np.array_equal(seq.T_world_cam[i], seq.T_world_cam[i + 1])]
    assert same
    for i in same:
        changed = np.any(seq.images[i] != seq.images[i + 1], axis=-1)
        assert not (changed & ~seq.dynamic[i] & ~seq.dynamic[i + 1]).any()
        assert changed[seq.dynamic[i] | seq.dynamic[i + 1]].mean() > 0.5


def test_texture_has_gradient(seq: SyntheticSequence) -> None:
    gray = seq.images.astype(np.float32).mean(-1) / 255.0
    grad = np.abs(np.diff(gray, axis=1)).mean() + np.abs(np.diff(gray, axis=2)).mean()
    assert grad > 0.02, grad
    # every region has texture, not only a few edges: few flat 8×8 blocks
    n, h, w = gray.shape
    blocks = gray[:, : h // 8 * 8, : w // 8 * 8].reshape(n, h // 8, 8, w // 8, 8)
    assert (blocks.std(axis=(2, 4)) < 0.004).mean() < 0.1


def _read_calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        key, value = line.split(":", 1)
        try:
            out[key] = np.array([float(x) for x in value.split()])
        except ValueError:
            pass  # calib_time
    return out


def test_write_kitti_layout(seq: SyntheticSequence, tmp_path: Path) -> None:
    drive_dir = write_kitti_layout(seq, tmp_path, date="2011_01_01", drive=7)
    assert drive_dir == tmp_path / "2011_01_01" / "2011_01_01_drive_0007_sync"
    calib = _read_calib(tmp_path / "2011_01_01" / "calib_cam_to_cam.txt")
    for cam in ("00", "01", "02", "03"):
        P = calib[f"P_rect_{cam}"].reshape(3, 4)
        np.testing.assert_allclose(P[:, :3], seq.K, rtol=1e-6)
        np.testing.assert_array_equal(calib[f"S_rect_{cam}"], [SMALL.width, SMALL.height])
        assert calib[f"R_rect_{cam}"].shape == (9,) and calib[f"K_{cam}"].shape == (9,)
    velo = _read_calib(tmp_path / "2011_01_01" / "calib_velo_to_cam.txt")
    R = velo["R"].reshape(3, 3)
    np.testing.assert_allclose(R @ R.T, np.eye(3))
    assert velo["T"].shape == (3,)
    imu = _read_calib(tmp_path / "2011_01_01" / "calib_imu_to_velo.txt")
    assert imu["R"].shape == (9,) and imu["T"].shape == (3,)
    images = sorted((drive_dir / "image_02" / "data").glob("*.png"))
    assert [p.name for p in images] == [f"{i:010d}.png" for i in range(SMALL.num_frames)]
    for i in (0, SMALL.num_frames - 1):
        rgb = cv2.imread(str(images[i]), cv2.IMREAD_COLOR)[..., ::-1]
        np.testing.assert_array_equal(rgb, seq.images[i])
        png = drive_dir / "proj_depth" / "groundtruth" / "image_02" / f"{i:010d}.png"
        raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        assert raw.dtype == np.uint16 and raw.shape == seq.depths[i].shape
        near = seq.depths[i] < 255.0
        assert near.any() and (raw[near] > 0).all()
        assert np.abs(raw[near] / 256.0 - seq.depths[i][near]).max() <= 1.0 / 256.0
    poses = np.loadtxt(drive_dir / "poses.txt").reshape(-1, 3, 4)
    np.testing.assert_allclose(poses, seq.T_world_cam[:, :3], atol=1e-9)
    stamps = (drive_dir / "image_02" / "timestamps.txt").read_text().splitlines()
    assert len(stamps) == SMALL.num_frames


def test_rejects_bad_spec() -> None:
    with pytest.raises(ValueError, match="static_frames"):
        generate_sequence(0, SyntheticSceneSpec(num_frames=4, static_frames=5))
    with pytest.raises(ValueError, match="moving_fraction"):
        generate_sequence(0, SyntheticSceneSpec(moving_fraction=1.5))

"""Tests of the OXTS camera motion (depthformer/data/kitti_oxts.py) on the real drive of the KITTI fixture."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from depthformer.data.kitti_oxts import OxtsPacket, camera_from_imu, camera_motion, oxts_poses, read_oxts
from depthformer.errors import InputError

DAY = "2011_09_26"
DRIVE = f"{DAY}/{DAY}_drive_0013_sync"


@pytest.fixture(scope="module")
def root(kitti_fixture: Path) -> Path:
    return kitti_fixture


def _seconds(stamp: str) -> float:
    hours, minutes, seconds = stamp.split(" ")[1].split(":")
    return int(hours) * 3600 + int(minutes) * 60 + float(seconds)


@pytest.mark.parametrize("target", [97, 100, 120, 143])
def test_camera_motion_matches_the_measured_speed(root: Path, target: int) -> None:
    """Between t−1 and t the car drives forward: in the context camera the target camera sits
    ahead (+z) by the mean forward velocity × the time between the two packets, and turns little."""
    drive = root / DRIVE
    T = camera_motion(drive, root / DAY, target, target - 1)
    assert T.shape == (4, 4) and np.allclose(T[3], [0, 0, 0, 1])
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-9)
    stamps = (drive / "oxts" / "timestamps.txt").read_text().splitlines()
    dt = _seconds(stamps[target - 96]) - _seconds(stamps[target - 97])  # the folder starts at frame 96
    speed = 0.5 * sum(read_oxts(drive / "oxts" / "data" / f"{f:010d}.txt").vf for f in (target - 1, target))
    t = T[:3, 3]
    assert abs(np.linalg.norm(t) - speed * dt) < 0.02 * speed * dt
    assert t[2] > 0.99 * np.linalg.norm(t)  # forward is +z of the camera
    angle = math.degrees(math.acos(min(1.0, (np.trace(T[:3, :3]) - 1) / 2)))
    assert angle < 2.0


def test_motion_composes_and_inverts(root: Path) -> None:
    drive, calib = root / DRIVE, root / DAY
    T_a = camera_motion(drive, calib, 110, 108)
    T_b = camera_motion(drive, calib, 108, 110)
    assert np.allclose(T_a @ T_b, np.eye(4), atol=1e-9)
    chained = camera_motion(drive, calib, 109, 108) @ camera_motion(drive, calib, 110, 109)
    assert np.allclose(chained, T_a, atol=1e-6)
    right = camera_motion(drive, calib, 110, 108, camera=3)  # same rigid body, another camera: same length
    assert abs(np.linalg.norm(right[:3, 3]) - np.linalg.norm(T_a[:3, 3])) < 0.05


def test_camera_from_imu_places_the_cameras(root: Path) -> None:
    """Camera 2 sits left of camera 3 by the stereo baseline (~0.54 m), both about a metre in front
    of and above the IMU's origin frame by the devkit's calibration."""
    left, right = camera_from_imu(root / DAY, 2), camera_from_imu(root / DAY, 3)
    between = right @ np.linalg.inv(left)  # left camera coordinates → right camera coordinates
    assert np.allclose(between[:3, :3], np.eye(3), atol=1e-6)
    assert 0.50 < -between[0, 3] < 0.58 and abs(between[1, 3]) < 0.01 and abs(between[2, 3]) < 0.01


def test_oxts_pose_convention() -> None:
    """Zero angles: identity rotation; one degree of longitude at the reference latitude is
    cos(lat)·π·R/180 metres east (x), and the yaw turns x towards y."""
    a = OxtsPacket(lat=49.0, lon=8.0, alt=100.0, roll=0.0, pitch=0.0, yaw=0.0, vf=0.0)
    b = OxtsPacket(lat=49.0, lon=9.0, alt=101.0, roll=0.0, pitch=0.0, yaw=math.pi / 2, vf=0.0)
    poses = oxts_poses([a, b])
    assert np.allclose(poses[0, :3, :3], np.eye(3))
    east = poses[1, 0, 3] - poses[0, 0, 3]
    assert east == pytest.approx(math.cos(math.radians(49.0)) * math.pi * 6378137.0 / 180.0)
    assert poses[1, 2, 3] - poses[0, 2, 3] == pytest.approx(1.0)
    assert np.allclose(poses[1, :3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert oxts_poses([]).shape == (0, 4, 4)


def test_bad_packets_are_named(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        read_oxts(tmp_path / "missing.txt")
    short = tmp_path / "short.txt"
    short.write_text("1 2 3")
    with pytest.raises(InputError, match="expected 30 numbers"):
        read_oxts(short)
    text = tmp_path / "text.txt"
    text.write_text("a " * 30)
    with pytest.raises(InputError, match="not an OXTS packet"):
        read_oxts(text)
    with pytest.raises(InputError, match="calib_imu_to_velo"):
        camera_from_imu(tmp_path)


def test_motion_warps_the_context_onto_the_target(root: Path) -> None:
    """With the Velodyne depth of frame 100 and the OXTS motion, the context frame 99 sampled at
    the projected points matches the target's colours far better than with no motion or the
    reversed one (the sign and frame convention of ``T_ctx_tgt``)."""
    import cv2

    from depthformer.data._frames import read_rgb
    from depthformer.data.kitti import calibrated_intrinsics, read_split
    from depthformer.evaluation.export_gt import velodyne_depth

    info = read_split(root / "test_files.txt")[0]
    drive = root / info.folder

    def image(frame: int) -> np.ndarray:
        return read_rgb(min((drive / info.camera / "data").glob(f"{frame:010d}.*"))).astype(np.float32) / 255

    target, context = image(info.frame), image(info.frame - 1)
    K, _ = calibrated_intrinsics(drive.parent / "calib_cam_to_cam.txt", info.side)
    depth = velodyne_depth(root, info)
    v, u = np.nonzero(depth)
    points = np.linalg.inv(K) @ np.stack([u, v, np.ones_like(u)]).astype(np.float64) * depth[v, u]
    T = camera_motion(drive, drive.parent, info.frame, info.frame - 1)

    def error(motion: np.ndarray) -> float:
        p = K @ (motion[:3, :3] @ points + motion[:3, 3:])
        x, y = p[0] / p[2], p[1] / p[2]
        seen = (p[2] > 0.1) & (x >= 0) & (x < target.shape[1] - 1) & (y >= 0) & (y < target.shape[0] - 1)
        sampled = cv2.remap(context, x[seen].astype(np.float32)[None], y[seen].astype(np.float32)[None],
                            cv2.INTER_LINEAR)[0]  # fmt: skip
        return float(np.abs(sampled - target[v[seen], u[seen]]).mean())

    moved = error(T)
    assert moved < 0.6 * error(np.eye(4)) and moved < 0.6 * error(np.linalg.inv(T))


def test_kitti_dataset_loads_the_oxts_motion(root: Path, tmp_path: Path) -> None:
    from depthformer.data.batch import collate_frames
    from depthformer.data.kitti import KittiRawDataset
    from depthformer.data.transforms import flip_frames

    # The right camera's motion comes from the calibration, not the pixels: the fixture's left
    # frames stand in for the right ones it does not have.
    stand_in = tmp_path / "kitti"
    (stand_in / DRIVE).mkdir(parents=True)
    for name in ("calib_cam_to_cam.txt", "calib_imu_to_velo.txt", "calib_velo_to_cam.txt"):
        (stand_in / DAY / name).symlink_to(root / DAY / name)
    for folder, source in (("image_02", "image_02"), ("image_03", "image_02"), ("oxts", "oxts")):
        (stand_in / DRIVE / folder).symlink_to(root / DRIVE / source)
    root = stand_in
    lines = [f"{DRIVE} 100 l", f"{DRIVE} 100 r"]
    posed = KittiRawDataset(root, lines, 96, 320, context_offsets=(-1, 1), load_poses=True)
    for sample, (frame, camera) in zip((posed[0], posed[1]), ((100, 2), (100, 3))):
        want = np.stack([camera_motion(root / DRIVE, root / DAY, frame, frame + o, camera) for o in (-1, 1)])
        assert sample.T_ctx_tgt_gt.shape == (2, 4, 4)
        assert np.allclose(sample.T_ctx_tgt_gt.numpy(), want, atol=1e-5)
    assert collate_frames([posed[0], posed[1]]).T_ctx_tgt_gt.shape == (2, 2, 4, 4)
    assert KittiRawDataset(root, lines, 96, 320)[0].T_ctx_tgt_gt is None  # opt-in
    flipped = flip_frames(posed[0]).T_ctx_tgt_gt  # mirrored: x of the translation changes sign
    assert torch.allclose(flipped[0, :3, 3], posed[0].T_ctx_tgt_gt[0, :3, 3] * torch.tensor([-1.0, 1.0, 1.0]))


def test_factory_passes_load_poses_to_kitti_and_refuses_it_for_a_folder(root: Path, tmp_path: Path) -> None:
    from depthformer.config import DataConfig
    from depthformer.data.factory import build_dataset

    split = tmp_path / "files.txt"
    split.write_text(f"{DRIVE} 100 l\n")
    cfg = DataConfig(dataset="kitti", root=str(root), split=str(split), height=96, width=320, load_poses=True)
    assert build_dataset(cfg, "train")[0].T_ctx_tgt_gt.shape == (2, 4, 4)
    assert build_dataset(replace(cfg, load_poses=False), "train")[0].T_ctx_tgt_gt is None
    with pytest.raises(InputError, match="carries no camera motion"):
        build_dataset(DataConfig(dataset="folder", root=str(tmp_path), load_poses=True), "train")

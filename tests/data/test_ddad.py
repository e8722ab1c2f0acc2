"""Tests of the DDAD loader (depthformer/data/ddad.py) on the real sample scene."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from depthformer.data.ddad import DDADDataset, lidar_depth_map, pose_to_matrix, quaternion_to_matrix
from depthformer.errors import InputError

# CAMERA_01 intrinsics of scene_01/calibration/c0e1a6f1….json, copied by hand.
FX, FY, CX, CY, RAW_W, RAW_H = (
    2167.6926048451924,
    2156.230994942208,
    951.519334127026,
    604.9892891421556,
    1936,
    1216,
)


@pytest.fixture(scope="module")
def ddad_root(shared_data: Path) -> Path:
    return shared_data / "ddad_sample"


@pytest.fixture(scope="module")
def scene(ddad_root: Path) -> dict:
    """Sensor poses of the first sample straight from the JSON files: name → (datum pose, extrinsics)."""
    scene_dir = ddad_root / "scene_01"
    scene = json.loads(next(scene_dir.glob("scene_*.json")).read_text())
    calib = json.loads(next((scene_dir / "calibration").glob("*.json")).read_text())
    extrinsics = dict(zip(calib["names"], calib["extrinsics"], strict=True))
    datums = {d["key"]: d for d in scene["data"]}
    poses = {}
    for key in scene["samples"][0]["datum_keys"]:
        d = datums[key]
        body = next(iter(d["datum"].values()))
        poses[d["id"]["name"]] = (body["pose"], extrinsics[d["id"]["name"]])
    return poses


@pytest.fixture(scope="module")
def sample(ddad_root):
    ds = DDADDataset(ddad_root, "train", load_depth=True)
    assert len(ds) == 1  # 3 samples: only the middle one has t − 1 and t + 1
    return ds[0]


def _conjugate(pose: dict) -> dict:
    r = pose["rotation"]
    return {**pose, "rotation": {"qw": r["qw"], "qx": -r["qx"], "qy": -r["qy"], "qz": -r["qz"]}}


def test_quaternion_convention_matches_the_scene(scene):
    """``T_world_sensor · inv(T_vehicle_sensor)`` is the same ego pose for LiDAR and camera."""

    def ego(name: str, convert=lambda p: p) -> np.ndarray:
        datum_pose, extrinsic = scene[name]
        return pose_to_matrix(convert(datum_pose)) @ np.linalg.inv(pose_to_matrix(convert(extrinsic)))

    lidar, camera = ego("LIDAR"), ego("CAMERA_01")
    np.testing.assert_allclose(camera[:3, 3], lidar[:3, 3], atol=0.01)
    np.testing.assert_allclose(camera[:3, :3], lidar[:3, :3], atol=1e-3)
    # the other convention (conjugate quaternion, i.e. T_sensor_ref) does not close the loop
    wrong_lidar, wrong_camera = ego("LIDAR", _conjugate), ego("CAMERA_01", _conjugate)
    assert np.abs(wrong_camera[:3, 3] - wrong_lidar[:3, 3]).max() > 0.5


def test_camera_extrinsics_axes(scene):
    R = pose_to_matrix(scene["CAMERA_01"][1])[:3, :3]  # camera axes in the vehicle frame
    assert R[:, 2] @ np.array([1.0, 0.0, 0.0]) > 0.99  # optical axis looks forward (vehicle +x)
    assert R[:, 1] @ np.array([0.0, 0.0, -1.0]) > 0.95  # image down is vehicle down
    np.testing.assert_allclose(quaternion_to_matrix(2.0, 0, 0, 0), np.eye(3))
    np.testing.assert_allclose(
        quaternion_to_matrix(np.cos(0.5), 0, 0, np.sin(0.5)),
        [[np.cos(1), -np.sin(1), 0], [np.sin(1), np.cos(1), 0], [0, 0, 1]],
        atol=1e-12,
    )


def test_sample_images_intrinsics_and_poses(sample, scene):
    assert sample.name == "scene_01 000001 CAMERA_01"
    assert sample.target.shape == (3, 384, 640) and sample.contexts.shape == (2, 3, 384, 640)
    sx, sy = 640 / RAW_W, 384 / RAW_H
    expected = torch.tensor(
        [[FX * sx, 0, (CX + 0.5) * sx - 0.5], [0, FY * sy, (CY + 0.5) * sy - 0.5], [0, 0, 1]]
    )
    torch.testing.assert_close(sample.K, expected, rtol=1e-6, atol=1e-4)
    # the car waits at a light: the three camera poses agree to millimetres
    assert sample.T_ctx_tgt_gt.shape == (2, 4, 4)
    torch.testing.assert_close(sample.T_ctx_tgt_gt, torch.eye(4).expand(2, 4, 4), atol=1e-3, rtol=0)
    assert (sample.contexts - sample.target).abs().mean() < 0.1  # same view, one second apart


def test_projected_lidar_depth_is_plausible(sample):
    depth = sample.depth_gt
    assert depth.shape == (1, RAW_H, RAW_W)
    valid = depth[0] > 0
    values = depth[0][valid]
    assert valid.sum() > 3000
    assert (
        torch.quantile(values, 0.01) > 1.0 and torch.quantile(values, 0.99) < 200.0 and values.max() < 260.0
    )
    upper, lower = valid[: RAW_H // 2].sum(), valid[RAW_H // 2 :].sum()
    assert lower > 2 * upper  # road and cars below the horizon, sky above
    # nearer towards the bottom of the image (the road in front of the car)
    rows = torch.nonzero(valid)[:, 0]
    assert values[rows > 0.8 * RAW_H].median() < values[(rows > 0.4 * RAW_H) & (rows < 0.55 * RAW_H)].median()


def test_lidar_depth_map_known_answer():
    K = np.array([[10.0, 0, 4.0], [0, 10.0, 3.0], [0, 0, 1]])
    T = np.eye(4)
    T[0, 3] = 1.0  # LiDAR frame → camera frame: shift by +1 m in x
    points = np.array(
        [
            [-1.0, 0.0, 2.0, 0.5],  # → camera (0, 0, 2) → pixel (4, 3)
            [-1.0, 0.0, 5.0, 0.5],  # same pixel, farther: dropped
            [-0.8, 0.2, 1.0, 0.5],  # → (0.2, 0.2, 1) → (6, 5)
            [-1.0, 0.0, -3.0, 0.5],  # behind the camera
            [10.0, 0.0, 1.0, 0.5],  # outside the image
            [-1.0, 0.0, 2.5, 0.5],  # same pixel as the first, farther: dropped
        ]
    )
    depth = lidar_depth_map(points, T, K, (7, 9))
    expected = np.zeros((7, 9), np.float32)
    expected[3, 4], expected[5, 6] = 2.0, 1.0
    np.testing.assert_array_equal(depth, expected)


def test_bad_inputs(ddad_root, tmp_path):
    with pytest.raises(InputError, match="lists no scenes"):
        DDADDataset(ddad_root, "test")
    with pytest.raises(InputError, match="no DDAD scene dataset JSON"):
        DDADDataset(tmp_path)
    (tmp_path / "scene_dataset_v1.0.json").write_text(
        '{"scene_splits": {"0": {"filenames": ["s/scene.json"]}}}'
    )
    with pytest.raises(InputError, match=r"DDAD file not found: .*s/scene\.json"):
        DDADDataset(tmp_path)
    assert len(DDADDataset(tmp_path, skip_bad_samples=True)) == 0
    with pytest.raises(InputError, match=r"no image datum named 'CAMERA_09'"):
        DDADDataset(ddad_root, camera="CAMERA_09")


def test_factory_builds_ddad_from_config(ddad_root):
    from depthformer.config import DataConfig
    from depthformer.data.factory import build_dataset, build_eval_dataset

    cfg = DataConfig(dataset="ddad", root=str(ddad_root / "scene_dataset_v1.0.json"), height=96, width=160)
    train = build_dataset(cfg, "train")
    assert isinstance(train, DDADDataset) and train.augmentation is not None and train[0].depth_gt is None
    test = build_eval_dataset(cfg)  # DGP split "1" (val), contexts t − 1 only: samples 1 and 2
    assert len(test) == 2 and test[0].depth_gt.shape == (1, RAW_H, RAW_W) and test[0].context_offsets == (-1,)

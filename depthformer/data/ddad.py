"""DDAD (Dense Depth for Autonomous Driving) in the DGP JSON layout, one camera (paper §4.1).

Layout (what the files hold, as read here)::

    <root>/scene_dataset_v1.0.json (or ddad.json)   scene_splits: {"0": {"filenames": [...]}, ...}
        DGP split keys: "0" train, "1" val, "2" test, "3" train_overfit
    <scene>/scene_<hash>.json                       samples: [{calibration_key, datum_keys, id}]
                                                    data: [{key, id: {name}, datum: {image | point_cloud}}]
    <scene>/calibration/<calibration_key>.json      names, intrinsics {fx, fy, cx, cy, skew},
                                                    extrinsics {rotation, translation} per sensor
    <scene>/rgb/CAMERA_01/<timestamp>.jpg           1936×1216 front camera
    <scene>/point_cloud/LIDAR/<timestamp>.npz       key "data": (P, 4) X Y Z intensity, LiDAR frame

Samples are taken in the order of the scene JSON's ``samples`` list (DGP's order); the contexts
of sample ``t`` are the samples ``t + offset`` of the same scene. Datum ``prev_key`` /
``next_key`` links are not used.

Poses (DGP ``Pose``, pyquaternion): ``rotation`` is a unit Hamilton quaternion ``(qw, qx, qy,
qz)``, scalar first; with its rotation matrix ``R`` and ``translation`` ``t``, a pose maps
points of the sensor frame into its reference frame, ``p_ref = R p_sensor + t``. Calibration
extrinsics are ``T_vehicle_sensor``; a datum's ``pose`` is ``T_world_sensor`` at that datum.
On the sample scene, composing the LiDAR datum pose with the extrinsics reproduces the camera
datum pose to millimetres, which pins the convention down (``tests/data/test_ddad.py``).
Camera frames: x right, y down, z forward (optical axis); pixel centres at integer ``(u, v)``,
the convention of DGP's own ``Camera.scale_intrinsics``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from depthformer.data._frames import FileFrameDataset, load_frames, log_skipped
from depthformer.data.batch import FrameSample
from depthformer.data.transforms import Augmentation
from depthformer.errors import InputError
from depthformer.geometry import nearest_depth_map, resize_intrinsics

logger = logging.getLogger(__name__)

DGP_SPLITS = {"train": "0", "val": "1", "test": "2", "train_overfit": "3"}
_DATASET_JSON_NAMES = ("scene_dataset_v1.0.json", "ddad.json")


def quaternion_to_matrix(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    """(3, 3) float64 rotation of a Hamilton quaternion (scalar first; normalised here)."""
    q = np.array([qw, qx, qy, qz], dtype=np.float64)
    norm = np.linalg.norm(q)
    if not norm > 0:
        raise ValueError("quaternion of zero norm")
    w, x, y, z = q / norm
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_to_matrix(pose: dict[str, Any]) -> np.ndarray:
    """(4, 4) float64 ``T_ref_sensor`` of a DGP pose ``{rotation: {qw, qx, qy, qz},
    translation: {x, y, z}}`` (missing entries are zero; an absent rotation is identity)."""
    rot, trans = pose.get("rotation", {}), pose.get("translation", {})
    T = np.eye(4)
    T[:3, :3] = quaternion_to_matrix(
        rot.get("qw", 1.0), rot.get("qx", 0.0), rot.get("qy", 0.0), rot.get("qz", 0.0)
    )
    T[:3, 3] = [trans.get("x", 0.0), trans.get("y", 0.0), trans.get("z", 0.0)]
    return T


def _invert(T: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def lidar_depth_map(
    points: np.ndarray, T_cam_lidar: np.ndarray, K: np.ndarray, image_hw: tuple[int, int]
) -> np.ndarray:
    """Project a LiDAR scan into a camera: the nearest point per pixel.

    A point lands on the pixel whose centre is nearest to its projection (pixel centres at
    integer coordinates; DGP's ``generate_depth_map`` truncates instead and keeps whichever
    point it writes last).

    Args:
        points: (P, 3+) LiDAR-frame points, metres (extra columns such as intensity ignored).
        T_cam_lidar: (4, 4) LiDAR frame → camera frame.
        K: (3, 3) camera intrinsics in pixels at ``image_hw``.
        image_hw: (H, W) of the depth map.

    Returns:
        (H, W) float32 z-depth in metres of the camera frame, 0 where no point projects.
    """
    H, W = image_hw
    xyz = points[:, :3].astype(np.float64) @ T_cam_lidar[:3, :3].T + T_cam_lidar[:3, 3]  # (P, 3) camera frame
    xyz = xyz[xyz[:, 2] > 1e-3]
    uvw = xyz @ np.asarray(K, dtype=np.float64).T
    u = np.rint(uvw[:, 0] / uvw[:, 2])
    v = np.rint(uvw[:, 1] / uvw[:, 2])
    return nearest_depth_map(u, v, xyz[:, 2], H, W)


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InputError(f"DDAD file not found: {path}")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise InputError(f"DDAD file {path} is not valid JSON: {err}") from err


def _dataset_json(path: Path) -> Path:
    if path.is_file():
        return path
    for name in _DATASET_JSON_NAMES:
        if (path / name).is_file():
            return path / name
    raise InputError(f"no DDAD scene dataset JSON ({' or '.join(_DATASET_JSON_NAMES)}) at {path}")


@dataclass(frozen=True)
class _Frame:
    """One camera datum of a sample, with what its depth map needs."""

    image: str
    T_world_cam: np.ndarray  # (4, 4)
    K: np.ndarray  # (3, 3) raw pixels
    raw_hw: tuple[int, int]
    lidar: str | None
    T_cam_lidar: np.ndarray | None  # (4, 4)


def _datum(datums: dict[str, dict], keys: Sequence[str], name: str) -> dict | None:
    for key in keys:
        datum = datums.get(key)
        if datum is not None and datum.get("id", {}).get("name") == name:
            return datum["datum"]
    return None


def _calibration(
    scene_dir: Path, key: str, camera: str, lidar: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(K raw, T_vehicle_cam, T_vehicle_lidar or None) from a calibration JSON."""
    path = scene_dir / "calibration" / f"{key}.json"
    calib = _read_json(path)
    names = calib.get("names", [])
    if camera not in names:
        raise InputError(f"calibration {path} has no sensor {camera!r} (sensors: {names})")
    i = names.index(camera)
    intr = calib["intrinsics"][i]
    K = np.array(
        [[intr["fx"], intr.get("skew", 0.0), intr["cx"]], [0.0, intr["fy"], intr["cy"]], [0.0, 0.0, 1.0]]
    )
    T_vehicle_lidar = pose_to_matrix(calib["extrinsics"][names.index(lidar)]) if lidar in names else None
    return K, pose_to_matrix(calib["extrinsics"][i]), T_vehicle_lidar


def _scene_frames(scene_json: Path, camera: str, lidar: str, need_lidar: bool) -> list[_Frame | None]:
    """The camera frame of every sample of a scene, in sample order (None: no such datum).

    Raises:
        InputError: a missing or malformed scene or calibration file (names the file).
    """
    try:
        return _parse_scene(scene_json, camera, lidar, need_lidar)
    except (KeyError, IndexError, TypeError, ValueError) as err:
        raise InputError(f"{scene_json}: not a DGP scene as expected ({type(err).__name__}: {err})") from err


def _parse_scene(scene_json: Path, camera: str, lidar: str, need_lidar: bool) -> list[_Frame | None]:
    scene = _read_json(scene_json)
    datums = {d["key"]: d for d in scene.get("data", [])}
    calibrations: dict[str, tuple] = {}
    frames: list[_Frame | None] = []
    for sample in scene.get("samples", []):
        image = _datum(datums, sample.get("datum_keys", []), camera)
        if image is None or "image" not in image:
            frames.append(None)
            continue
        image = image["image"]
        key = sample["calibration_key"]
        if key not in calibrations:
            calibrations[key] = _calibration(scene_json.parent, key, camera, lidar)
        K, T_vehicle_cam, T_vehicle_lidar = calibrations[key]
        cloud = _datum(datums, sample.get("datum_keys", []), lidar)
        lidar_file = None if cloud is None or "point_cloud" not in cloud else cloud["point_cloud"]["filename"]
        if need_lidar and (lidar_file is None or T_vehicle_lidar is None):
            raise InputError(
                f"{scene_json}: a sample has no {lidar!r} point cloud or calibration (needed for depth)"
            )
        frames.append(
            _Frame(
                image=str(scene_json.parent / image["filename"]),
                T_world_cam=pose_to_matrix(image.get("pose", {})),
                K=K,
                raw_hw=(int(image["height"]), int(image["width"])),
                lidar=None if lidar_file is None else str(scene_json.parent / lidar_file),
                T_cam_lidar=None if T_vehicle_lidar is None else _invert(T_vehicle_cam) @ T_vehicle_lidar,
            )
        )
    if frames and all(f is None for f in frames):
        names = sorted({d.get("id", {}).get("name", "?") for d in datums.values()})
        raise InputError(f"{scene_json}: no image datum named {camera!r} (datums: {', '.join(names)})")
    return frames


def read_lidar(path: str | Path) -> np.ndarray:
    """(P, 4) float64 X Y Z intensity of a DGP point-cloud ``.npz`` (key ``data``), LiDAR frame.

    Raises:
        InputError: missing or unreadable file, or no ``data`` key of at least 3 columns.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"point cloud not found: {path}")
    try:
        with np.load(path) as npz:
            points = npz["data"]
    except (OSError, ValueError, KeyError) as err:
        raise InputError(f"cannot read point cloud {path} (expected an npz with key 'data'): {err}") from err
    if points.ndim != 2 or points.shape[1] < 3:
        raise InputError(f"point cloud {path}: expected (P, >=3) points, got {points.shape}")
    return points


class DDADDataset(FileFrameDataset):
    """One DDAD camera: samples ``(t, t + offsets)`` of the scenes of a DGP split.

    Every sample carries ``T_ctx_tgt_gt = inv(T_world_cam[ctx]) @ T_world_cam[t]`` from the
    camera datum poses. With ``load_depth``, ``depth_gt`` is the LiDAR scan of the sample
    projected into the camera (:func:`lidar_depth_map`) at the raw image size, through the
    calibration extrinsics, ``T_cam_lidar = inv(T_vehicle_cam) @ T_vehicle_lidar``. (PackNet-SfM
    goes through the two datum poses instead; the two agree when a sample's datum poses share
    one ego pose, as on the sample scene.)

    Args:
        root: the scene dataset JSON, or the folder holding ``scene_dataset_v1.0.json`` /
            ``ddad.json``.
        split: ``"train"``, ``"val"``, ``"test"`` or a DGP split key (``"0"``, ``"1"``, …).
        camera: datum name of the camera.
        height, width: network input size, pixels (the paper: 384 × 640).
        context_offsets: context offsets in samples (DDAD samples are 10 Hz).
        augmentation: colour jitter and flip (training); None for evaluation.
        load_depth: add the projected LiDAR depth.
        lidar: datum name of the LiDAR.
        skip_bad_samples: skip scenes whose JSON files fail to load (counted in one warning
            line) and samples whose files fail to load, instead of raising.
        seed: base seed of the augmentation draws.
    """

    def __init__(
        self,
        root: str | Path,
        split: str = "train",
        camera: str = "CAMERA_01",
        height: int = 384,
        width: int = 640,
        context_offsets: tuple[int, ...] = (-1, 1),
        augmentation: Augmentation | None = None,
        load_depth: bool = False,
        lidar: str = "LIDAR",
        skip_bad_samples: bool = False,
        seed: int = 0,
    ) -> None:
        super().__init__(context_offsets, augmentation, seed, skip_bad_samples)
        dataset_json = _dataset_json(Path(root))
        splits = _read_json(dataset_json).get("scene_splits", {})
        key = DGP_SPLITS.get(split, split)
        scene_files = splits.get(key, {}).get("filenames", [])
        if not scene_files:
            raise InputError(
                f"{dataset_json}: split {split!r} (key {key!r}) lists no scenes (keys: {list(splits)})"
            )
        self.size, self.camera, self.load_depth = (height, width), camera, load_depth
        self.entries: list[tuple[str, tuple[_Frame, ...]]] = []
        edge, bad = [], []
        for name in scene_files:
            scene_json = dataset_json.parent / name
            try:
                frames = _scene_frames(scene_json, camera, lidar, load_depth)
            except InputError as err:
                if not skip_bad_samples:
                    raise
                bad.append(f"{name} [{err}]" if not bad else name)
                continue
            self._add_scene(scene_json.parent.name, frames, edge)
        self.num_without_neighbours = len(edge)
        log_skipped(logger, logging.INFO, f"without {camera} frames at offsets {self.context_offsets}", edge)
        log_skipped(logger, logging.WARNING, "with bad or missing files", bad, what="scenes")
        logger.info("DDAD %s: %d samples from %d scenes", split, len(self.entries), len(scene_files))

    def _add_scene(self, scene: str, frames: list[_Frame | None], edge: list[str]) -> None:
        for t, frame in enumerate(frames):
            if frame is None:
                continue
            name = f"{scene} {t:06d} {self.camera}"
            ids = [t + o for o in self.context_offsets]
            if any(not 0 <= i < len(frames) or frames[i] is None for i in ids):
                edge.append(name)
                continue
            self.entries.append((name, (frame, *(frames[i] for i in ids))))

    def __len__(self) -> int:
        return len(self.entries)

    def load_sample(self, index: int) -> FrameSample:
        name, frames = self.entries[index]
        target = frames[0]
        images, raw_hw = load_frames([f.image for f in frames], self.size, target.raw_hw)  # (1 + N, 3, H, W)
        K = resize_intrinsics(target.K, raw_hw, self.size)
        T_ctx_tgt = np.stack([_invert(f.T_world_cam) @ target.T_world_cam for f in frames[1:]])  # (N, 4, 4)
        depth = None
        if self.load_depth:
            points = read_lidar(target.lidar)
            depth = torch.from_numpy(lidar_depth_map(points, target.T_cam_lidar, target.K, raw_hw))[None]
        return FrameSample(
            target=images[0],
            contexts=images[1:],
            target_photo=images[0],
            contexts_photo=images[1:],
            K=torch.from_numpy(K).float(),
            context_offsets=self.context_offsets,
            depth_gt=depth,
            T_ctx_tgt_gt=torch.from_numpy(T_ctx_tgt).float(),
            name=name,
        )

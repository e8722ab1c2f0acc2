"""Camera motion of KITTI raw drives from their GPS/IMU (OXTS) packets.

KITTI raw ships one OXTS packet per frame (``<drive>/oxts/data/<frame>.txt``: 30 numbers, the
first six latitude and longitude in degrees, altitude in metres, roll, pitch and yaw in radians;
the 9th the forward velocity in m/s; ``dataformat.txt`` beside them names all 30). The raw
devkit turns a packet into the IMU's pose in a local metric world frame: a Mercator projection
whose scale is fixed by the drive's first latitude, and the rotation ``R_z(yaw) R_y(pitch)
R_x(roll)``. This module does the same and moves the poses into a rectified colour camera
through the day's calibration (``calib_imu_to_velo.txt``, ``calib_velo_to_cam.txt``,
``calib_cam_to_cam.txt``), so that ``camera_motion`` returns ``T_ctx_tgt`` in the convention of
docs/design.md (geometry): it maps points of the target camera's frame into the context
camera's frame, in metres. The OXTS poses are good to a few centimetres between
neighbouring frames; they are the reference motion of the real frames (the pose network is
trained without them).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from depthformer.data.kitti_calib import read_calibration
from depthformer.errors import InputError

EARTH_RADIUS_M = 6378137.0  # the raw devkit's Mercator radius
OXTS_FIELDS = 30


@dataclass(frozen=True)
class OxtsPacket:
    """The fields of one OXTS packet this module uses.

    Attributes:
        lat, lon: degrees; alt: metres; roll, pitch, yaw: radians (the devkit's axes:
            x forward, y left, z up); vf: forward velocity in m/s.
    """

    lat: float
    lon: float
    alt: float
    roll: float
    pitch: float
    yaw: float
    vf: float


def read_oxts(path: str | Path) -> OxtsPacket:
    """Parse one ``oxts/data/<frame>.txt``.

    Raises:
        InputError: the file is missing or does not hold 30 numbers.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"OXTS packet not found: {path}")
    try:
        values = [float(v) for v in path.read_text().split()]
    except ValueError as error:
        raise InputError(f"{path}: not an OXTS packet ({error})") from None
    if len(values) != OXTS_FIELDS:
        raise InputError(f"{path}: expected {OXTS_FIELDS} numbers in an OXTS packet, found {len(values)}")
    lat, lon, alt, roll, pitch, yaw = values[:6]
    return OxtsPacket(lat, lon, alt, roll, pitch, yaw, values[8])


def _rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def oxts_poses(packets: Sequence[OxtsPacket], reference_lat: float | None = None) -> np.ndarray:
    """(N, 4, 4) float64 ``T_world_imu`` of each packet: IMU coordinates → a local metric frame.

    Args:
        packets: the packets, any order.
        reference_lat: latitude (degrees) fixing the Mercator scale; default the first packet's
            (the devkit uses the drive's first frame; relative poses of nearby frames barely
            depend on it).
    """
    if not packets:
        return np.zeros((0, 4, 4))
    lat0 = packets[0].lat if reference_lat is None else reference_lat
    scale = math.cos(math.radians(lat0))
    poses = np.tile(np.eye(4), (len(packets), 1, 1))
    for i, p in enumerate(packets):
        poses[i, 0, 3] = scale * math.radians(p.lon) * EARTH_RADIUS_M
        poses[i, 1, 3] = scale * EARTH_RADIUS_M * math.log(math.tan(math.radians(90.0 + p.lat) / 2.0))
        poses[i, 2, 3] = p.alt
        poses[i, :3, :3] = _rotation(p.roll, p.pitch, p.yaw)
    return poses


def _rigid(calib: dict[str, np.ndarray], path: Path) -> np.ndarray:
    if calib.get("R", np.zeros(0)).size != 9 or calib.get("T", np.zeros(0)).size != 3:
        raise InputError(f"{path}: expected a rigid transform (R: 9 values, T: 3 values)")
    T = np.eye(4)
    T[:3, :3] = calib["R"].reshape(3, 3)
    T[:3, 3] = calib["T"]
    return T


def camera_from_imu(calib_dir: str | Path, camera: int = 2) -> np.ndarray:
    """(4, 4) float64 ``T_cam_imu``: IMU coordinates → rectified camera ``camera`` (metres).

    ``T_cam_imu = [I | t_c] · R_rect_00 · T_cam0_velo · T_velo_imu`` with ``t_c = K_c⁻¹ P_rect_0c[:, 3]``
    (the rectified camera's offset from rectified camera 0).

    Raises:
        InputError: a calibration file or key is missing or malformed.
    """
    calib_dir = Path(calib_dir)
    imu_path, velo_path, cam_path = (calib_dir / f for f in ("calib_imu_to_velo.txt", "calib_velo_to_cam.txt", "calib_cam_to_cam.txt"))
    T_velo_imu = _rigid(read_calibration(imu_path), imu_path)
    T_cam0_velo = _rigid(read_calibration(velo_path), velo_path)
    cam = read_calibration(cam_path)
    for key, size in (("R_rect_00", 9), (f"P_rect_0{camera}", 12)):
        if cam.get(key, np.zeros(0)).size != size:
            raise InputError(f"{cam_path}: expected {size} values for {key!r}")
    R_rect = np.eye(4)
    R_rect[:3, :3] = cam["R_rect_00"].reshape(3, 3)
    P = cam[f"P_rect_0{camera}"].reshape(3, 4)
    offset = np.eye(4)
    offset[:3, 3] = np.linalg.solve(P[:, :3], P[:, 3])
    return offset @ R_rect @ T_cam0_velo @ T_velo_imu


def camera_motion(
    drive_dir: str | Path, calib_dir: str | Path, target: int, context: int, camera: int = 2
) -> np.ndarray:
    """(4, 4) float64 ``T_ctx_tgt`` of rectified camera ``camera`` between two frames of a drive.

    Args:
        drive_dir: ``<root>/<date>/<date>_drive_XXXX_sync`` (holds ``oxts/data``).
        calib_dir: ``<root>/<date>`` (the day's calibration files).
        target, context: frame indices (the files ``oxts/data/%010d.txt``).
        camera: 2 (left colour) or 3 (right colour).

    Returns:
        The rigid transform taking target-camera coordinates to context-camera coordinates:
        ``T_cam_imu · T_world_imu(context)⁻¹ · T_world_imu(target) · T_cam_imu⁻¹``, both poses
        in the Mercator frame of the drive's first packet (so motions of one drive compose).
    """
    data = Path(drive_dir) / "oxts" / "data"
    packets = [read_oxts(data / f"{frame:010d}.txt") for frame in (target, context)]
    T_w_tgt, T_w_ctx = oxts_poses(packets, reference_lat=_reference_lat(str(data)))
    T_cam_imu = _camera_from_imu_cached(str(calib_dir), camera)
    return T_cam_imu @ np.linalg.inv(T_w_ctx) @ T_w_tgt @ np.linalg.inv(T_cam_imu)


# A dataset asks for the motion of every sample: the drive's directory listing and the day's
# three calibration files are read once per process, not once per call.
@functools.lru_cache(maxsize=64)
def _reference_lat(data_dir: str) -> float:
    """Latitude of the drive's first packet, which fixes the Mercator scale (as in the devkit)."""
    return read_oxts(min(Path(data_dir).glob("*.txt"))).lat


@functools.lru_cache(maxsize=64)
def _camera_from_imu_cached(calib_dir: str, camera: int) -> np.ndarray:
    T = camera_from_imu(calib_dir, camera)
    T.setflags(write=False)  # shared between calls
    return T

"""KITTI raw calibration files: the ``key: v1 v2 …`` parser and the colour cameras' K.

The day folder of a KITTI raw drive holds ``calib_cam_to_cam.txt`` (per camera ``P_rect_0X``,
the rectified 3 × 4 projection in pixels, and ``S_rect_0X``, the rectified image size),
``calib_velo_to_cam.txt`` and ``calib_imu_to_velo.txt`` (``R`` and ``T`` of a rigid transform, metres).
Both the frame loader (:mod:`depthformer.data.kitti`) and the OXTS motion
(:mod:`depthformer.data.kitti_oxts`) read them through this module.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from depthformer.errors import InputError

# Split-file side → the index of its rectified colour camera (``image_02`` left, ``image_03`` right).
CAMERA_INDEX = {"l": "02", "r": "03"}


def read_calibration(path: str | Path) -> dict[str, np.ndarray]:
    """Parse a KITTI ``key: v1 v2 …`` calibration file into float64 arrays (non-numeric
    entries such as ``calib_time`` are left out).

    Raises:
        InputError: the file is missing.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"calibration file not found: {path}")
    values = {}
    for line in path.read_text().splitlines():
        key, sep, rest = line.partition(":")
        if not sep:
            continue
        try:
            values[key.strip()] = np.array([float(x) for x in rest.split()])
        except ValueError:
            continue
    return values


def calibrated_intrinsics(path: str | Path, side: str) -> tuple[np.ndarray, tuple[int, int]]:
    """K of a colour camera from ``calib_cam_to_cam.txt``.

    Args:
        path: the day's ``calib_cam_to_cam.txt``.
        side: ``"l"`` (``P_rect_02``) or ``"r"`` (``P_rect_03``).

    Returns:
        (3, 3) float64 K in pixels of the rectified image, and that image's (height, width)
        from ``S_rect_0X``.

    Raises:
        InputError: missing file or key, or a key of the wrong length (names file and key).
    """
    calib = read_calibration(path)
    cam = CAMERA_INDEX[side]
    for key, length in ((f"P_rect_{cam}", 12), (f"S_rect_{cam}", 2)):
        if key not in calib:
            raise InputError(f"calibration file {path} has no key {key}")
        if calib[key].size != length:
            raise InputError(
                f"calibration file {path}: {key} has {calib[key].size} values, expected {length}"
            )
    K = calib[f"P_rect_{cam}"].reshape(3, 4)[:, :3].copy()
    width, height = (round(float(v)) for v in calib[f"S_rect_{cam}"])
    return K, (height, width)

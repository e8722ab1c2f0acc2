"""Coloured point clouds as PLY files (``depthformer predict --ply``).

The files hold one ``vertex`` element with ``float x, y, z`` (metres, in the frame the caller
chose: a camera frame, or the first camera of a sequence) and ``uchar red, green, blue``;
``binary_little_endian`` (compact, the default) or ``ascii``. :func:`read_ply` reads back
exactly this layout (as written here or by common tools that keep it) to validate outputs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from depthformer.errors import InputError
from depthformer.geometry import backproject
from depthformer.viz.files import atomic_path

_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])


def _header(count: int, binary: bool) -> bytes:
    fmt = "binary_little_endian" if binary else "ascii"
    lines = [
        "ply", f"format {fmt} 1.0", "comment written by depthformer", f"element vertex {count}",
        "property float x", "property float y", "property float z",
        "property uchar red", "property uchar green", "property uchar blue", "end_header",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None, binary: bool = True) -> Path:
    """Write a coloured point cloud, atomically.

    Args:
        path: destination ``.ply`` file.
        points: (N, 3) coordinates in metres (stored as float32).
        colors: (N, 3) uint8 RGB, or None for grey.
        binary: binary little-endian (default) or ASCII.

    Raises:
        ValueError: when the shapes do not match.
    """
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points: expected shape (N, 3), got {points.shape}")
    if colors is None:
        colors = np.full(points.shape, 128, np.uint8)
    colors = np.asarray(colors)
    if colors.shape != points.shape:
        raise ValueError(f"colors: expected shape {points.shape} (that of points), got {colors.shape}")
    vertices = np.empty(len(points), _VERTEX)
    for i, axis in enumerate("xyz"):
        vertices[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertices[channel] = colors[:, i]
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        f.write(_header(len(points), binary))
        if binary:
            f.write(vertices.tobytes())
        elif len(points):
            rows = [f"{x:.6g} {y:.6g} {z:.6g} {r} {g} {b}" for x, y, z, r, g, b in vertices.tolist()]
            f.write(("\n".join(rows) + "\n").encode("ascii"))
    return path


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read a PLY file of the layout :func:`write_ply` writes.

    Returns:
        points (N, 3) float32 metres and colors (N, 3) uint8 RGB.

    Raises:
        InputError: the file is missing or not in that layout.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: PLY file not found")
    data = path.read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0:
        raise InputError(f"{path}: not a PLY file")
    header = data[:end].decode("ascii", errors="replace").splitlines()
    body = data[end + len(b"end_header\n") :]
    fmt = next((line.split()[1] for line in header if line.startswith("format ")), "")
    counts = [int(line.split()[2]) for line in header if line.startswith("element vertex ")]
    props = [line.split()[-1] for line in header if line.startswith("property ")]
    if not counts or props != list(_VERTEX.names):
        raise InputError(f"{path}: expected one vertex element with x y z red green blue, got {props}")
    count = counts[0]
    if fmt == "binary_little_endian":
        if len(body) != count * _VERTEX.itemsize:
            raise InputError(f"{path}: expected {count} vertices ({count * _VERTEX.itemsize} bytes), got {len(body)} bytes")
        vertices = np.frombuffer(body, _VERTEX)
        points = np.stack([vertices[a] for a in "xyz"], axis=1)
        colors = np.stack([vertices[c] for c in ("red", "green", "blue")], axis=1)
    elif fmt == "ascii":
        rows = np.loadtxt(body.decode("ascii").splitlines(), dtype=np.float64, ndmin=2).reshape(-1, 6)
        if len(rows) != count:
            raise InputError(f"{path}: expected {count} vertices, got {len(rows)}")
        points, colors = rows[:, :3], rows[:, 3:]
    else:
        raise InputError(f"{path}: unsupported PLY format {fmt!r}")
    return points.astype(np.float32), colors.astype(np.uint8)


def depth_to_points(
    depth: np.ndarray, K: np.ndarray, image: np.ndarray, max_depth: float | None = None, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """Unproject a depth map with ``K`` into a coloured point cloud (docs/design.md: geometry).

    Args:
        depth: (H, W) z-depth in metres, camera frame (non-positive or non-finite = no point).
        K: (3, 3) intrinsics in pixels at H×W.
        image: (H, W, 3) uint8 RGB colours of the pixels.
        max_depth: drop points at or beyond this depth (e.g. sky at the last bin), or None.
        stride: keep every ``stride``-th pixel along each axis.

    Returns:
        points (M, 3) float32 in metres in the camera frame, colors (M, 3) uint8.
    """
    H, W = depth.shape
    if image.shape[:2] != (H, W) or K.shape != (3, 3):
        raise ValueError(f"image: expected ({H}, {W}, 3) and K (3, 3), got {image.shape} and {K.shape}")
    d = torch.as_tensor(np.ascontiguousarray(depth), dtype=torch.float64)[None, None]
    xyz = backproject(d, torch.as_tensor(K, dtype=torch.float64)[None])[0].permute(1, 2, 0).numpy()  # (H, W, 3)
    keep = np.isfinite(depth) & (depth > 0)
    if max_depth is not None:
        keep &= depth < max_depth
    if stride > 1:
        grid = np.zeros_like(keep)
        grid[::stride, ::stride] = True
        keep &= grid
    return xyz[keep].astype(np.float32), image[keep].astype(np.uint8)

"""Backprojection, rigid transformation and projection of pixels (docs/design.md: geometry).

Target pixel ``p = (u, v)`` at z-depth ``d``: ``X = d · K⁻¹ [u, v, 1]ᵀ``; in the context frame
``X' = R X + t``; ``x' = K X'``, ``(u', v') = x'[:2] / x'[2]``. A projection whose depth
``x'[2] ≤ MIN_PROJECTED_DEPTH`` is invalid (behind or at the camera).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from depthformer.geometry.precision import full_precision, small_matmul

MIN_PROJECTED_DEPTH = 1e-3
# Validity bounds are widened by this many pixels: a pixel that maps onto itself under the identity
# pose must stay valid, yet ``K⁻¹`` and back round the border column to e.g. ``u' = W − 1 + 2e-5``.
# A sample that far out still takes > 99.9 % of its bilinear weight from inside the image.
VALIDITY_TOLERANCE_PX = 1e-3


def pixel_grid(
    height: int, width: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> torch.Tensor:
    """Homogeneous integer pixel centres.

    Returns:
        (3, H, W) with rows ``u`` (column index), ``v`` (row index) and ones.
    """
    v, u = torch.meshgrid(
        torch.arange(height, dtype=dtype, device=device),
        torch.arange(width, dtype=dtype, device=device),
        indexing="ij",
    )
    return torch.stack([u, v, torch.ones_like(u)], dim=0)


@full_precision
def backproject(depth: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Lift every pixel of a depth map to a 3-D point.

    Args:
        depth: (B, 1, H, W) z-depth in metres.
        K: (B, 3, 3) intrinsics in pixels at H×W.

    Returns:
        (B, 3, H, W) points in the camera frame, metres.
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth: expected shape (B, 1, H, W), got {tuple(depth.shape)}")
    B, _, H, W = depth.shape
    # inv_ex: the same inverse without inv's error check, which would sync a CUDA stream.
    pixels = pixel_grid(H, W, depth.dtype, depth.device).reshape(1, 3, H * W)
    rays = small_matmul(torch.linalg.inv_ex(K)[0], pixels)
    return (rays * depth.reshape(B, 1, H * W)).reshape(B, 3, H, W)


@full_precision
def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply rigid transforms to point sets.

    Args:
        T: (B, 4, 4) transforms (e.g. ``T_ctx_tgt``: target frame → context frame).
        points: (B, 3, *S) points in the source frame, any trailing spatial shape ``S``.

    Returns:
        (B, 3, *S) points in the destination frame.
    """
    B = points.shape[0]
    flat = points.reshape(B, 3, math.prod(points.shape[2:]))  # not -1: a batch of zero is fine too
    out = small_matmul(T[:, :3, :3], flat) + T[:, :3, 3:]
    return out.reshape(points.shape)


@full_precision
def project(points: torch.Tensor, K: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Project camera-frame points to pixels.

    Args:
        points: (B, 3, *S) points in metres in the camera frame of ``K``.
        K: (B, 3, 3) intrinsics in pixels.

    Returns:
        uv: (B, 2, *S) continuous pixel coordinates; finite even for invalid points, whose
            depth is clamped to ``MIN_PROJECTED_DEPTH`` before the division.
        z: (B, 1, *S) projected depth in metres; ``z > MIN_PROJECTED_DEPTH`` marks validity.
    """
    B = points.shape[0]
    flat = small_matmul(K, points.reshape(B, 3, math.prod(points.shape[2:])))  # (B, 3, N)
    z = flat[:, 2:3]
    uv = flat[:, :2] / z.clamp(min=MIN_PROJECTED_DEPTH)
    spatial = points.shape[2:]
    return uv.reshape(B, 2, *spatial), z.reshape(B, 1, *spatial)


def reproject(depth: torch.Tensor, K: torch.Tensor, T_ctx_tgt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Where every target pixel, at its depth, lands in a context view with the same intrinsics.

    Args:
        depth: (B, 1, H, W) target z-depth in metres.
        K: (B, 3, 3) intrinsics in pixels at H×W, shared by both views.
        T_ctx_tgt: (B, 4, 4) target camera frame → context camera frame.

    Returns:
        uv: (B, 2, H, W) continuous pixel coordinates in the context view (see :func:`project`).
        z: (B, 1, H, W) depth in the context camera, metres.
    """
    return project(transform_points(T_ctx_tgt, backproject(depth, K)), K)


def infinity_parallax(
    depth: torch.Tensor, K: torch.Tensor, T_ctx_tgt: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """The depth-dependent part of every target pixel's motion into a context view.

    The distance between where the pixel lands at its depth and where the point at infinite
    depth on its ray lands (the same motion without its translation): how far along the
    epipolar line depth moves it, what a plane sweep can resolve. A pure rotation gives 0.

    Args:
        depth: (B, 1, H, W) target z-depth in metres.
        K: (B, 3, 3) intrinsics in pixels at H×W, shared by both views.
        T_ctx_tgt: (B, 4, 4) target camera frame → context camera frame.

    Returns:
        in_front: (B, 1, H, W) bool, the point at its depth lands in front of the context camera
            (``z > MIN_PROJECTED_DEPTH``); elsewhere the parallax means nothing.
        parallax: (B, 1, H, W) that distance in pixels of K.
    """
    turn = T_ctx_tgt.clone()
    turn[..., :3, 3] = 0.0
    uv, z = reproject(depth, K, T_ctx_tgt)
    uv_infinity, _ = reproject(depth, K, turn)
    return z > MIN_PROJECTED_DEPTH, (uv - uv_infinity).norm(dim=1, keepdim=True)


def in_view_mask(uv: torch.Tensor, z: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Validity of projections: ``0 ≤ u ≤ W − 1``, ``0 ≤ v ≤ H − 1`` and ``z > MIN_PROJECTED_DEPTH``.

    The image bounds are widened by ``VALIDITY_TOLERANCE_PX`` to absorb rounding (the
    conventions of docs/design.md, geometry, state them exactly; every backend uses the same
    tolerance).

    Args:
        uv: (B, 2, *S) pixel coordinates.
        z: (B, 1, *S) projected depths.
        height, width: size of the image sampled.

    Returns:
        (B, 1, *S) bool mask.
    """
    u, v = uv[:, 0:1], uv[:, 1:2]
    tol = VALIDITY_TOLERANCE_PX
    inside_u = (u >= -tol) & (u <= width - 1 + tol)
    inside_v = (v >= -tol) & (v <= height - 1 + tol)
    return inside_u & inside_v & (z > MIN_PROJECTED_DEPTH)


def pixel_to_grid(uv: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Normalised sampling coordinates for ``grid_sample(..., align_corners=False)``.

    Pixel centre ``u`` maps to ``(2u + 1) / W − 1``, so ``u = 0`` is the centre of the first
    column and ``u = −0.5`` the image edge (``−1``).

    Args:
        uv: (B, 2, *S) pixel coordinates.

    Returns:
        (B, *S, 2) grid in ``[-1, 1]`` for in-image points, last axis ``(x, y)``.
    """
    x = (2.0 * uv[:, 0] + 1.0) / width - 1.0
    y = (2.0 * uv[:, 1] + 1.0) / height - 1.0
    return torch.stack([x, y], dim=-1)


def nearest_depth_map(u: np.ndarray, v: np.ndarray, z: np.ndarray, height: int, width: int) -> np.ndarray:
    """Rasterise projected points into a sparse depth map, keeping the nearest point per pixel.

    Used for LiDAR / Velodyne ground truth. The caller chooses the rounding of ``u, v``.

    Args:
        u, v: (N,) integer-valued pixel coordinates (float or int arrays); points outside
            ``[0, W) × [0, H)`` are dropped.
        z: (N,) depths in metres.
        height, width: size of the map.

    Returns:
        (H, W) float32 depth in metres, 0 where no point lands.
    """
    inside = (u >= 0) & (v >= 0) & (u <= width - 1) & (v <= height - 1)
    pixel = v[inside].astype(np.int64) * width + u[inside].astype(np.int64)
    z = z[inside]
    order = np.lexsort((z, pixel))  # by pixel, then nearest first
    pixel, z = pixel[order], z[order]
    first = np.ones(len(pixel), dtype=bool)
    first[1:] = pixel[1:] != pixel[:-1]
    depth = np.zeros(height * width, dtype=np.float32)
    depth[pixel[first]] = z[first]
    return depth.reshape(height, width)

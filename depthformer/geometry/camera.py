"""Pinhole intrinsics and their rescaling (docs/design.md: geometry).

Rescaling an image by ``s`` maps ``f → s·f`` and ``c → s·(c + 0.5) − 0.5``: pixel centres are at
integer coordinates, so the continuous image edge is at ``−0.5``, which is the convention of
``F.interpolate``/``grid_sample`` with ``align_corners=False``. Every resize in the library goes
through :func:`scale_intrinsics`.
"""

from __future__ import annotations

import numpy as np
import torch



def _copy(K: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    return K.clone() if isinstance(K, torch.Tensor) else np.array(K, dtype=np.float64, copy=True)


def _check(K: torch.Tensor | np.ndarray) -> None:
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"K: expected shape (..., 3, 3), got {tuple(K.shape)}")


def scale_intrinsics(K: torch.Tensor | np.ndarray, sx: float, sy: float) -> torch.Tensor | np.ndarray:
    """Intrinsics of an image resized by ``(sx, sy)`` along (width, height).

    Args:
        K: (..., 3, 3) intrinsics in pixels of the original image (tensor or array).
        sx: width scale factor (new width / old width).
        sy: height scale factor (new height / old height).

    Returns:
        (..., 3, 3) intrinsics in pixels of the resized image, same type as ``K``.
    """
    _check(K)
    out = _copy(K)
    out[..., 0, 0] = K[..., 0, 0] * sx
    out[..., 0, 1] = K[..., 0, 1] * sx
    out[..., 1, 1] = K[..., 1, 1] * sy
    out[..., 0, 2] = sx * (K[..., 0, 2] + 0.5) - 0.5
    out[..., 1, 2] = sy * (K[..., 1, 2] + 0.5) - 0.5
    return out


def resize_intrinsics(
    K: torch.Tensor | np.ndarray, from_hw: tuple[int, int], to_hw: tuple[int, int]
) -> torch.Tensor | np.ndarray:
    """Intrinsics after resizing an image from ``from_hw`` to ``to_hw`` (height, width) pixels."""
    return scale_intrinsics(K, to_hw[1] / from_hw[1], to_hw[0] / from_hw[0])


def flip_intrinsics(K: torch.Tensor | np.ndarray, width: int) -> torch.Tensor | np.ndarray:
    """Intrinsics of a horizontally flipped image of ``width`` pixels: ``cx → (W − 1) − cx``.

    The flip ``u → W − 1 − u`` also negates the skew, which is zero for all our cameras.
    """
    _check(K)
    out = _copy(K)
    out[..., 0, 2] = (width - 1) - K[..., 0, 2]
    out[..., 0, 1] = -K[..., 0, 1]
    return out

"""Geometry in full precision under mixed-precision training.

``torch.autocast`` runs every matrix product in bfloat16, whose 8-bit mantissa spaces the
numbers 512–1024 four apart: a pixel coordinate of a 640-wide image comes back up to 4 px off.
Under bf16 autocast the projection of a 640×192 depth map with a small forward motion was
off by 0.9 px on average and 7.2 px at worst (``tests/geometry/test_precision.py``), and the
photometric loss diverged within 77–101 steps on an H100. The camera-geometry functions with
matrix products or exp/log therefore run with autocast disabled and half-precision inputs
promoted to float32 (:func:`full_precision`); float64 inputs (gradcheck) stay float64. Their
small matrix products go through
:func:`small_matmul`, a sum of elementwise products, because CUDA may run float32 matrix
products in TF32 (``torch.set_float32_matmul_precision("high")``), whose 10-bit mantissa spaces
coordinates of 512–1024 px half a pixel apart.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, TypeVar

import torch

_Fn = TypeVar("_Fn", bound=Callable[..., Any])

_HALF = (torch.float16, torch.bfloat16)


def promote_half(value: Any) -> Any:
    """``value`` as float32 if it is a bf16/fp16 tensor; anything else unchanged."""
    if isinstance(value, torch.Tensor) and value.dtype in _HALF:
        return value.float()
    return value


def full_precision(fn: _Fn) -> _Fn:
    """Decorator: call ``fn`` with autocast off and bf16/fp16 tensor arguments cast to float32.

    The device type of autocast is taken from the first tensor argument (``"cpu"`` if none).
    """

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        tensors = [a for a in (*args, *kwargs.values()) if isinstance(a, torch.Tensor)]
        device = tensors[0].device.type if tensors else "cpu"
        if not torch.is_autocast_enabled(device) and not any(t.dtype in _HALF for t in tensors):
            return fn(*args, **kwargs)
        with torch.autocast(device_type=device, enabled=False):
            return fn(*[promote_half(a) for a in args], **{k: promote_half(v) for k, v in kwargs.items()})

    return wrapper  # type: ignore[return-value]


def small_matmul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a @ b`` for a small inner dimension, exact in the inputs' precision.

    Computed as ``Σ_i a[..., :, i] b[..., i, :]`` with elementwise products, so neither autocast
    nor TF32 applies; it allocates a few tensors of the result's size.

    Args:
        a: (..., m, k) with small ``k`` (3 or 4 here).
        b: (..., k, n), broadcastable with ``a`` in the leading dimensions.

    Returns:
        (..., m, n).
    """
    if a.shape[-1] != b.shape[-2]:
        raise ValueError(f"small_matmul: inner sizes differ, {tuple(a.shape)} @ {tuple(b.shape)}")
    out = a[..., :, 0:1] * b[..., 0:1, :]
    for i in range(1, a.shape[-1]):
        out = out + a[..., :, i : i + 1] * b[..., i : i + 1, :]
    return out

"""Depth discretisations for the epipolar cost volume (paper §3.2; docs/design.md: geometry).

SID (spacing-increasing discretisation) is the paper's choice:
``d_i = exp(ln d_min + ln(d_max / d_min) · i / (D − 1))`` for ``i = 0 … D − 1``, both ends
included (the paper's ``i / D`` would leave ``d_max`` out; we include it).
"""

from __future__ import annotations

import torch

from depthformer.geometry.precision import full_precision

SPACINGS = ("sid", "linear", "inverse")


def depth_bins(
    num_bins: int,
    min_depth: float | torch.Tensor,
    max_depth: float | torch.Tensor,
    spacing: str = "sid",
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Depth candidates in increasing order.

    Args:
        num_bins: D ≥ 1. With ``D = 1`` the single bin is ``min_depth``.
        min_depth: smallest depth in metres, a float or a (B,) tensor (per-sample range).
        max_depth: largest depth in metres, a float or a (B,) tensor; must exceed ``min_depth``.
        spacing: ``"sid"`` (uniform in log depth), ``"linear"`` (uniform in depth) or
            ``"inverse"`` (uniform in inverse depth).
        dtype, device: of the result (taken from the tensors when ``min_depth`` is one).

    Returns:
        (D,) bins in metres for float limits, (B, D) for tensor limits.
    """
    if num_bins < 1:
        raise ValueError(f"num_bins: expected >= 1, got {num_bins}")
    if spacing not in SPACINGS:
        raise ValueError(f"spacing: expected one of {SPACINGS}, got {spacing!r}")
    batched = isinstance(min_depth, torch.Tensor) or isinstance(max_depth, torch.Tensor)
    if isinstance(min_depth, torch.Tensor):
        dtype, device = min_depth.dtype, min_depth.device
    # Computed in float64 so both ends are exact after the cast (inverse spacing loses digits).
    lo = torch.as_tensor(min_depth, dtype=torch.float64, device=device).reshape(-1, 1)
    hi = torch.as_tensor(max_depth, dtype=torch.float64, device=device).reshape(-1, 1)
    if bool((lo <= 0).any()) or bool((hi <= lo).any()):
        raise ValueError(f"depth range: expected 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    bins = spaced_bins(lo, hi, num_bins, spacing).to(dtype)
    return bins if batched else bins[0]


@full_precision
def spaced_bins(lo: torch.Tensor, hi: torch.Tensor, num_bins: int, spacing: str = "sid") -> torch.Tensor:
    """The maths of :func:`depth_bins` without its checks (no host sync: device tensors stay put).

    Args:
        lo, hi: (..., 1) depth limits in metres, ``0 < lo < hi`` (not checked).
        num_bins: D ≥ 1; spacing: as for :func:`depth_bins`.

    Returns:
        (..., D) bins in the dtype of ``lo``.
    """
    steps = torch.arange(num_bins, dtype=lo.dtype, device=lo.device)
    frac = steps / (num_bins - 1) if num_bins > 1 else steps  # (D,)
    if spacing == "sid":
        return torch.exp(torch.log(lo) + torch.log(hi / lo) * frac)
    if spacing == "linear":
        return lo + (hi - lo) * frac
    return 1.0 / (1.0 / lo + (1.0 / hi - 1.0 / lo) * frac)

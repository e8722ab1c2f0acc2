"""Depth-supervised pre-training of the matching module (paper §4.5).

With the **true** relative pose, the matcher's own depths ``D̂_H`` and ``D̂_C`` are regressed
onto the true depth with a smooth L1 loss. We measure the error in **bins**:
``e = (ln D̂ − ln D*) / Δ``, ``Δ`` the mean log step of the bins (exact for SID bins), and take
``smooth_l1(e, β = 1)``: quadratic within one bin of the truth, linear beyond. The paper names
only "smooth L1"; in metres it would weigh a far pixel's error a thousand times a near one's
(bins span 0.1–100 m), while the bins, and a matcher's precision, are uniform in ``ln d``.

The true depth is taken to the matching grid h×w by averaging ``ln d`` over each pixel's
block of valid ground truth (a grid pixel counts where at least half its block is valid) and
clipped to the bin range, whose ends are the nearest answer the matcher can give. Pixels
without any valid candidate are left out, and so are samples whose cost volume says nothing
about depth: matching-augmented ones and those whose camera did not move (the generator's static
stretches, where every bin matches equally).

``D̂_H`` passes a gradient only through the ``2s + 1`` bins around the volume's arg-max, so
while the peak is far from the truth the smooth L1 can only reshape a window that holds no
right answer. An optional cross-entropy of the volume itself (``volume_weight > 0``,
``loss.matching_volume``) reaches every bin: ``−[(1 − f) ln A[k] + f ln A[k + 1]]``, the truth
lying a fraction ``f`` of the way from bin ``k`` to bin ``k + 1`` in ``ln d`` (any increasing
bins), on the pixels whose two bins are both valid candidates. The paper names no such term; it
is ours, off by default.

Used by the trainer with ``train.objective=matching_supervised``; the pre-trained matcher
initialises self-supervised runs with ``train.matcher_init`` (frozen with
``train.freeze_matcher``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from depthformer.models.outputs import MatchingOutput

# Below this true translation (metres) a camera counts as still: its cost volume holds no depth.
STILL_TRANSLATION = 1e-3


def still_camera(T_ctx_tgt: torch.Tensor) -> torch.Tensor:
    """(..., 4, 4) true transforms → (...) bool, the translation shorter than :data:`STILL_TRANSLATION`."""
    return T_ctx_tgt[..., :3, 3].norm(dim=-1) < STILL_TRANSLATION


@dataclass
class SupervisedMatchingTerms:
    """The pre-training loss and its parts, scalars.

    Attributes:
        total: ``λ_H · high_response + λ_C · context + λ_V · volume``.
        high_response: mean smooth L1 of ``D̂_H`` in bins.
        context: mean smooth L1 of ``D̂_C`` in bins.
        volume: mean cross-entropy of the volume at the truth's two bins (nats; 0 when its
            weight is 0).
        supervised_fraction: fraction of h×w pixels that carry the loss.
        within_one_bin: fraction of those where ``D̂_H`` is within one bin of the truth.
    """

    total: torch.Tensor
    high_response: torch.Tensor
    context: torch.Tensor
    volume: torch.Tensor
    supervised_fraction: torch.Tensor
    within_one_bin: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        """Every term as a Python float, keyed by its attribute name."""
        names = ("total", "high_response", "context", "volume", "supervised_fraction", "within_one_bin")
        return {name: float(getattr(self, name).detach()) for name in names}


def log_depth_on_grid(depth_gt: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean log depth of each grid pixel's block of valid ground truth.

    Args:
        depth_gt: (B, 1, H, W) true z-depth in metres, 0 (or any non-positive value) = invalid;
            H, W multiples of the grid ``size``.
        size: (h, w) the matching grid.

    Returns:
        log_depth: (B, 1, h, w) mean ``ln d`` over the block's valid pixels (0 where none).
        valid: (B, 1, h, w) bool, at least half the block valid.
    """
    H, W = depth_gt.shape[-2:]
    h, w = size
    if H % h or W % w:
        raise ValueError(f"depth_gt: expected a size that is a multiple of the grid {size}, got {(H, W)}")
    valid = (depth_gt > 0).to(depth_gt.dtype)
    logs = torch.where(depth_gt > 0, depth_gt.clamp_min(1e-12).log(), torch.zeros_like(depth_gt))
    fraction = F.avg_pool2d(valid, (H // h, W // w))
    total = F.avg_pool2d(logs, (H // h, W // w))
    return total / fraction.clamp_min(1e-12), fraction >= 0.5


def supervised_matching_loss(
    matched: MatchingOutput,
    depth_gt: torch.Tensor,
    excluded: torch.Tensor,
    high_response_weight: float = 0.5,
    context_weight: float = 0.5,
    volume_weight: float = 0.0,
) -> SupervisedMatchingTerms:
    """Smooth L1 in bins of ``D̂_H`` and ``D̂_C`` against the true depth, and optionally the
    volume's cross-entropy at the truth (module docstring).

    Args:
        matched: the matcher's outputs with the true pose; ``depth_bins`` (B, D) in metres.
        depth_gt: (B, 1, H, W) true z-depth in metres (0 = invalid), H×W a multiple of h×w.
        excluded: (B,) bool, samples left out (matching-augmented, or without camera motion).
        high_response_weight, context_weight: ``λ_H``, ``λ_C`` (the objective's, 0.5 each).
        volume_weight: ``λ_V`` of the cross-entropy (0: not computed).

    Returns:
        :class:`SupervisedMatchingTerms`; ``total`` is 0 (with gradients) when no pixel carries the loss.
    """
    if volume_weight < 0:
        raise ValueError(f"volume_weight (loss.matching_volume): expected a weight >= 0, got {volume_weight}")
    depth_hr, depth_ctx, bins = matched.high_response_depth, matched.context_depth, matched.depth_bins
    h, w = depth_hr.shape[-2:]
    if depth_gt.dim() != 4 or depth_gt.shape[:2] != (depth_hr.shape[0], 1):
        raise ValueError(f"depth_gt: expected shape (B={depth_hr.shape[0]}, 1, H, W), got {tuple(depth_gt.shape)}")
    log_bins = bins.log()  # (B, D)
    if bins.shape[1] < 2:
        raise ValueError(f"depth_bins: expected at least two bins, got shape {tuple(bins.shape)}")
    lo, hi = log_bins[:, :1, None, None], log_bins[:, -1:, None, None]  # (B, 1, 1, 1)
    step = (hi - lo) / (bins.shape[1] - 1)  # increasing bins (geometry.bins) make it positive
    target, valid = log_depth_on_grid(depth_gt.to(depth_hr.dtype), (h, w))
    target = torch.maximum(torch.minimum(target, hi), lo)
    keep = valid & matched.cost_volume.valid.any(dim=1, keepdim=True)
    keep = keep & ~excluded.to(keep.device)[:, None, None, None]
    count = keep.sum().clamp_min(1)

    def term(depth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        error = (depth.clamp_min(1e-6).log() - target) / step  # (B, 1, h, w), in bins
        loss = F.smooth_l1_loss(error, torch.zeros_like(error), reduction="none", beta=1.0)
        return (loss * keep).sum() / count, error

    high, error = term(depth_hr)
    ctx, _ = term(depth_ctx)
    within = ((error.detach().abs() <= 1.0) & keep).sum() / count
    total = high_response_weight * high + context_weight * ctx
    volume = torch.zeros_like(total)
    if volume_weight:
        volume = volume_cross_entropy(matched.cost_volume.attention, matched.cost_volume.valid, log_bins, target, keep)
        total = total + volume_weight * volume
    return SupervisedMatchingTerms(
        total=total,
        high_response=high,
        context=ctx,
        volume=volume,
        supervised_fraction=keep.float().mean(),
        within_one_bin=within,
    )


def volume_cross_entropy(
    attention: torch.Tensor, valid: torch.Tensor, log_bins: torch.Tensor, target: torch.Tensor, keep: torch.Tensor
) -> torch.Tensor:
    """Mean cross-entropy of the cost volume at the truth's two neighbouring bins.

    Args:
        attention: (B, D, h, w) head-averaged attention over the bins (sums to 1 over the valid ones).
        valid: (B, D, h, w) bool candidate validity.
        log_bins: (B, D) ``ln`` of increasing bin depths.
        target: (B, 1, h, w) true ``ln d``; outside the bin range it counts at the end bin.
        keep: (B, 1, h, w) bool pixels that carry the loss.

    Returns:
        () ``−[(1 − f) ln A[k] + f ln A[k + 1]]`` averaged over the kept pixels whose two bins
        are valid, where ``ln d = (1 − f) ln d_k + f ln d_{k+1}``; 0 (with a gradient) when none.
    """
    B, D, h, w = attention.shape
    flat = target.reshape(B, -1).contiguous()  # (B, h·w)
    k = (torch.searchsorted(log_bins.contiguous(), flat, right=True) - 1).clamp(0, D - 2)
    lo, hi = log_bins.gather(1, k), log_bins.gather(1, k + 1)
    f = ((flat - lo) / (hi - lo)).clamp(0.0, 1.0).reshape(B, 1, h, w)
    k = k.reshape(B, 1, h, w)
    both = valid.gather(1, k) & valid.gather(1, k + 1) & keep
    tiny = torch.finfo(attention.dtype).tiny
    log_a = attention.clamp_min(tiny).log()
    nll = -((1 - f) * log_a.gather(1, k) + f * log_a.gather(1, k + 1))  # (B, 1, h, w)
    return (nll * both).sum() / both.sum().clamp_min(1)


__all__ = ["STILL_TRANSLATION", "SupervisedMatchingTerms", "log_depth_on_grid", "still_camera", "supervised_matching_loss", "volume_cross_entropy"]

"""Classical plane-sweep baselines on the matching features (paper Table 2).

The same depth candidates as the transformer: for every bin ``d_i`` the context features are
sampled at the projection of each target pixel at depth ``d_i`` (which is the candidate
``X_p[i]`` of :func:`~depthformer.ops.epipolar_sample`), giving one warped plane
``(B, C, h, w)``. The plane is compared with the target features by

* SAD: ``mean_c |t − x_i|``, arg-min over valid bins;
* SSIM: per-channel SSIM on 3×3 windows with reflection padding, averaged over channels,
  arg-max over valid bins.

No gradient; bins are processed one at a time so memory stays ``O(B·C·h·w)``. A pixel without
any valid bin gets the largest bin ``d_{D−1}`` (the depth least affected by the baseline).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F

from depthformer.ops import EpipolarSource, epipolar_sample

SSIM_C1 = 0.01**2  # the photometric-loss constants (Monodepth2), for features as well
SSIM_C2 = 0.03**2


def _check(target_features: torch.Tensor, source: EpipolarSource) -> None:
    if not isinstance(source, EpipolarSource):
        raise TypeError(f"source: expected EpipolarSource, got {type(source).__name__}")
    if tuple(target_features.shape) != tuple(source.context.shape):
        raise ValueError(
            f"target_features: expected shape (B, C, h, w) = {tuple(source.context.shape)} "
            f"(that of source.context), got {tuple(target_features.shape)}"
        )


def _plane(source: EpipolarSource, index: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Context features warped into the target grid at bin ``index``.

    Returns:
        plane: (B, C, h, w) candidates ``X_p[index]``; valid: (B, h, w) bool.
    """
    B, C, h, w = source.context.shape
    single = EpipolarSource(source.context, source.K, source.T_ctx_tgt, source.depth_bins[:, index : index + 1])
    x, valid = epipolar_sample(single)  # (B, P, 1, C), (B, P, 1)
    return x[:, :, 0].transpose(1, 2).reshape(B, C, h, w), valid.reshape(B, h, w)  # (B, P, C) → (B, C, h, w)


@torch.no_grad()
def _sweep(
    target_features: torch.Tensor, source: EpipolarSource, score: Callable[[torch.Tensor], torch.Tensor]
) -> torch.Tensor:
    """Depth of the lowest ``score(plane)`` (B, h, w) over valid bins, as (B, 1, h, w) metres."""
    B, _, h, w = target_features.shape
    D = source.num_bins
    best = torch.full((B, h, w), float("inf"), dtype=target_features.dtype, device=target_features.device)
    best_index = torch.full((B, h, w), D - 1, dtype=torch.long, device=target_features.device)
    for index in range(D):
        plane, valid = _plane(source, index)
        cost = score(plane).masked_fill(~valid, float("inf"))
        better = cost < best  # strict: the first of equal costs wins
        best = torch.where(better, cost, best)
        best_index = torch.where(better, index, best_index)
    depth = source.depth_bins.gather(1, best_index.reshape(B, h * w))  # (B, P)
    return depth.reshape(B, 1, h, w)


def sad_argmin_depth(target_features: torch.Tensor, source: EpipolarSource) -> torch.Tensor:
    """Plane-sweep depth by the sum of absolute differences (paper Table 2, "SAD").

    Args:
        target_features: (B, C, h, w) matching features of the target image.
        source: context features of the same shape, K at h×w, T_ctx_tgt, depth_bins (B, D).

    Returns:
        (B, 1, h, w) z-depth in metres (a bin value), target camera; ``d_{D−1}`` where no bin is
        valid. No gradient.
    """
    _check(target_features, source)
    target = target_features.detach()
    return _sweep(target, source, lambda plane: (target - plane).abs().mean(dim=1))


def _local_stats(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance over 3×3 windows with reflection padding: two (B, C, h, w) tensors."""
    mu = F.avg_pool2d(F.pad(x, (1, 1, 1, 1), mode="reflect"), 3, stride=1)
    var = F.avg_pool2d(F.pad(x * x, (1, 1, 1, 1), mode="reflect"), 3, stride=1) - mu * mu
    return mu, var


def _ssim(target: torch.Tensor, target_stats: tuple[torch.Tensor, torch.Tensor], plane: torch.Tensor) -> torch.Tensor:
    """(B, h, w) SSIM between target and plane on 3×3 windows, averaged over channels."""
    mu_t, var_t = target_stats
    mu_p, var_p = _local_stats(plane)
    cov = F.avg_pool2d(F.pad(target * plane, (1, 1, 1, 1), mode="reflect"), 3, stride=1) - mu_t * mu_p
    numerator = (2 * mu_t * mu_p + SSIM_C1) * (2 * cov + SSIM_C2)
    denominator = (mu_t**2 + mu_p**2 + SSIM_C1) * (var_t + var_p + SSIM_C2)
    return (numerator / denominator).mean(dim=1)


def ssim_argmin_depth(target_features: torch.Tensor, source: EpipolarSource) -> torch.Tensor:
    """Plane-sweep depth by structural similarity (paper Table 2, "SSIM").

    Reflection padding needs ``h, w ≥ 2``. The SSIM constants are the photometric loss's
    (``C1 = 0.01²``, ``C2 = 0.03²``), whatever the feature scale.

    Args:
        target_features: (B, C, h, w) matching features of the target image.
        source: context features of the same shape, K at h×w, T_ctx_tgt, depth_bins (B, D).

    Returns:
        (B, 1, h, w) z-depth in metres of the most similar valid bin, target camera;
        ``d_{D−1}`` where no bin is valid. No gradient.
    """
    _check(target_features, source)
    target = target_features.detach()
    stats = _local_stats(target)
    return _sweep(target, source, lambda plane: -_ssim(target, stats, plane))


@torch.no_grad()
def ssim_volume(target_features: torch.Tensor, source: EpipolarSource) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-bin SSIM of the target features with each warped plane (for plots of the matching
    distribution, paper Fig. 3); the arg-max over valid bins is :func:`ssim_argmin_depth`.

    Returns:
        ssim: (B, D, h, w) in [−1, 1], averaged over channels; valid: (B, D, h, w) bool.
    """
    _check(target_features, source)
    target = target_features.detach()
    stats = _local_stats(target)
    scores, valids = [], []
    for index in range(source.num_bins):  # one plane at a time: memory O(B·C·h·w)
        plane, valid = _plane(source, index)
        scores.append(_ssim(target, stats, plane))
        valids.append(valid)
    return torch.stack(scores, dim=1), torch.stack(valids, dim=1)

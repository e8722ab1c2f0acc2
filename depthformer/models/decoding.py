"""Depth from the cost volume: high-response depth and context adjustment (paper §3.3.1–3.3.2).

* :func:`high_response_depth` (paper §3.3.1): ``h* = argmax_i A[i]``, a window of ``2s + 1``
  bins around it clipped to the bin range, ``D̂_H = Σ_window d_i A_i / Σ_window A_i``, and the
  confidence ``c = max_i A[i]``.
* :func:`mask_low_confidence`: zeroes the cost-volume column of pixels with ``c < λ_min``;
  :func:`mask_cost_volume` picks that or the released code's validity mask for the decoder.
* :class:`ContextAdjustment` (paper §3.3.2): a small residual CNN that refines the normalised
  ``D̂_H`` with the target image, giving ``D̂_C``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _check_volume(attention: torch.Tensor) -> None:
    if attention.dim() != 4:
        raise ValueError(f"attention: expected shape (B, D, h, w), got {tuple(attention.shape)}")


def high_response_depth(
    attention: torch.Tensor, depth_bins: torch.Tensor, radius: int = 1
) -> tuple[torch.Tensor, torch.Tensor]:
    """High-response depth ``D̂_H`` and confidence of a cost volume (paper §3.3.1).

    The window ``[h* − s, h* + s]`` is clipped (shrunk, not shifted) at the ends of the bin
    range. A column whose window holds no attention at all (e.g. a pixel without any valid
    candidate, ``A = 0``) gets uniform window weights: its depth is the mean of the bins
    ``0 … s`` (``argmax`` of a zero column is bin 0) and its confidence 0, so it is finite and
    positive and falls below any confidence threshold. Gradients flow through the window
    weights and the maximum; ``argmax`` itself is piecewise constant.

    Args:
        attention: (B, D, h, w) non-negative cost volume (head-averaged attention).
        depth_bins: (B, D) or (D,) bin depths in metres.
        radius: s ≥ 0, half-width of the window in bins.

    Returns:
        depth: (B, 1, h, w) ``D̂_H`` in metres, target camera.
        confidence: (B, 1, h, w) ``max_i A[i]``.
    """
    _check_volume(attention)
    B, D, h, w = attention.shape
    if depth_bins.dim() == 1:
        depth_bins = depth_bins.expand(B, -1)
    if tuple(depth_bins.shape) != (B, D):
        raise ValueError(f"depth_bins: expected shape (B={B}, D={D}) or (D,), got {tuple(depth_bins.shape)}")
    if radius < 0:
        raise ValueError(f"radius: expected >= 0, got {radius}")
    confidence, peak = attention.max(dim=1, keepdim=True)  # (B, 1, h, w) each
    offsets = torch.arange(-radius, radius + 1, device=attention.device).view(1, -1, 1, 1)
    window = peak + offsets  # (B, 2s+1, h, w) bin indices
    inside = (window >= 0) & (window <= D - 1)
    window = window.clamp(0, D - 1)
    weights = attention.gather(1, window) * inside  # (B, 2s+1, h, w)
    bins = depth_bins[:, :, None, None].expand(B, D, h, w).gather(1, window)  # (B, 2s+1, h, w)
    total = weights.sum(dim=1, keepdim=True)  # (B, 1, h, w)
    empty = total <= 0
    uniform = inside / inside.sum(dim=1, keepdim=True)
    weights = torch.where(empty, uniform.to(weights.dtype), weights / torch.where(empty, 1.0, total))
    depth = (weights * bins).sum(dim=1, keepdim=True)  # (B, 1, h, w)
    return depth, confidence


def mask_low_confidence(
    attention: torch.Tensor, confidence: torch.Tensor, threshold: float = 0.1
) -> tuple[torch.Tensor, torch.Tensor]:
    """Zero the cost-volume column of unconfident pixels (paper §3.3.1, ``λ_min``).

    Args:
        attention: (B, D, h, w) cost volume.
        confidence: (B, 1, h, w) ``max_i A[i]``.
        threshold: λ_min; pixels with ``confidence < threshold`` are masked.

    Returns:
        masked_attention: (B, D, h, w), zero at masked pixels.
        mask: (B, 1, h, w) bool, True where the pixel is kept (``confidence ≥ threshold``).
    """
    _check_volume(attention)
    B, _, h, w = attention.shape
    if tuple(confidence.shape) != (B, 1, h, w):
        raise ValueError(f"confidence: expected shape (B={B}, 1, h={h}, w={w}), got {tuple(confidence.shape)}")
    mask = confidence >= threshold
    return attention * mask, mask


VOLUME_MASKS = ("confidence", "valid", "none", "all")


def mask_cost_volume(
    attention: torch.Tensor,
    confidence: torch.Tensor,
    valid: torch.Tensor,
    mode: str = "confidence",
    threshold: float = 0.1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The cost volume the multi-frame depth network sees (paper §3.3.1, §3.3.3).

    Modes:
        ``"confidence"``: our reading of the paper, columns with ``c < λ_min`` zeroed
            (:func:`mask_low_confidence`).
        ``"valid"``: the released code's (and ManyDepth's) mask, columns zeroed where any of the
            D candidates is invalid (out of view or behind the camera); the mask does not depend
            on the attention, so the decoder's loss reaches the matcher from the first step.
        ``"none"``: the volume as it is (invalid candidates already carry zero weight).
        ``"all"``: every column zeroed, an ablation: the multi-frame depth network then sees the
            image alone, with its architecture and objective unchanged (what a depth network
            gains from a volume it has learnt to ignore).

    Args:
        attention: (B, D, h, w) cost volume.
        confidence: (B, 1, h, w) ``max_i A[i]``.
        valid: (B, D, h, w) bool candidate validity.
        mode: one of :data:`VOLUME_MASKS`.
        threshold: λ_min, used by ``"confidence"`` only.

    Returns:
        masked_attention: (B, D, h, w); mask: (B, 1, h, w) bool, True where the column is kept.
    """
    _check_volume(attention)
    if mode == "confidence":
        return mask_low_confidence(attention, confidence, threshold)
    if mode == "valid":
        if tuple(valid.shape) != tuple(attention.shape):
            raise ValueError(f"valid: expected shape {tuple(attention.shape)}, got {tuple(valid.shape)}")
        mask = valid.all(dim=1, keepdim=True)
        return attention * mask, mask
    if mode == "none":
        return attention, torch.ones_like(confidence, dtype=torch.bool)
    if mode == "all":
        return torch.zeros_like(attention), torch.zeros_like(confidence, dtype=torch.bool)
    raise ValueError(f"volume mask: expected one of {VOLUME_MASKS}, got {mode!r}")


class _ConditionedResidualBlock(nn.Module):
    """Residual block fed the normalised depth: ``x ← ReLU(x + GN(conv(ReLU(GN(conv([x, z]))))))``."""

    def __init__(self, channels: int, expansion: int, groups: int) -> None:
        super().__init__()
        hidden = channels * expansion
        self.conv1 = nn.Conv2d(channels + 1, hidden, 3, padding=1)
        self.norm1 = nn.GroupNorm(groups, hidden)
        self.conv2 = nn.Conv2d(hidden, channels, 3, padding=1)
        self.norm2 = nn.GroupNorm(groups, channels)

    def forward(self, x: torch.Tensor, depth_norm: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.norm1(self.conv1(torch.cat([x, depth_norm], dim=1))))  # (B, C·e, h, w)
        return F.relu(x + self.norm2(self.conv2(y)))


class ContextAdjustment(nn.Module):
    """Context adjustment ``D̂_H → D̂_C`` (paper §3.3.2 and supplementary).

    The per-image normalised log depth ``z = (ln D̂_H − mean) / std`` and the target image
    resized to h×w (4 channels) → 3×3 conv + GroupNorm + ReLU to ``channels`` →
    ``num_blocks`` residual blocks, each fed ``z`` concatenated to its input, expansion ×3
    inside → 3×3 conv to 1 channel ``r`` → ``D̂_C = exp((z + r) · std + mean)``.

    Deviation from paper §3.3.2, which normalises the depth itself: with depth in metres the
    heavy-tailed ``D̂_H`` (0.1–100 m) gives ``std`` of tens of metres, most refined pixels go
    negative and sit on the positivity clamp without gradient. In log depth the output is
    positive by construction and the residual is a relative correction.

    Args:
        num_blocks: residual blocks (8).
        channels: feature channels (16).
        expansion: channel expansion inside a block (3).
        groups: GroupNorm groups, dividing ``channels`` (batch-size independent normalisation).
        min_depth: floor of the output in metres, a safety clamp that keeps depth positive.
    """

    def __init__(
        self, num_blocks: int = 8, channels: int = 16, expansion: int = 3, groups: int = 4, min_depth: float = 1e-3
    ) -> None:
        super().__init__()
        if channels % groups != 0:
            raise ValueError(f"groups: expected a divisor of channels={channels}, got {groups}")
        if min_depth <= 0:
            raise ValueError(f"min_depth: expected > 0, got {min_depth}")
        self.min_depth = min_depth
        self.stem = nn.Sequential(nn.Conv2d(4, channels, 3, padding=1), nn.GroupNorm(groups, channels), nn.ReLU())
        self.blocks = nn.ModuleList(_ConditionedResidualBlock(channels, expansion, groups) for _ in range(num_blocks))
        self.head = nn.Conv2d(channels, 1, 3, padding=1)

    def forward(self, depth_hr: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """Refine the high-response depth.

        Args:
            depth_hr: (B, 1, h, w) ``D̂_H`` in metres, target camera.
            image: (B, 3, H, W) target image (values in [0, 1]), any size; resized to h×w.

        Returns:
            (B, 1, h, w) ``D̂_C`` in metres, ``≥ min_depth``.
        """
        if depth_hr.dim() != 4 or depth_hr.shape[1] != 1:
            raise ValueError(f"depth_hr: expected shape (B, 1, h, w), got {tuple(depth_hr.shape)}")
        B, _, h, w = depth_hr.shape
        if image.dim() != 4 or image.shape[:2] != (B, 3):
            raise ValueError(f"image: expected shape (B={B}, 3, H, W), got {tuple(image.shape)}")
        # Normalised in log depth: D̂_H spans 0.1–100 m with a heavy tail, so a residual in
        # metres scaled by its std (~25 m) pushed most pixels below zero, onto the clamp, where
        # no gradient could bring them back (81 % of pixels after 2000 tiny-config steps).
        log_depth = depth_hr.clamp(min=self.min_depth).log()
        mean = log_depth.mean(dim=(1, 2, 3), keepdim=True)  # (B, 1, 1, 1), per image
        std = (log_depth.var(dim=(1, 2, 3), unbiased=False, keepdim=True) + 1e-6).sqrt()
        depth_norm = (log_depth - mean) / std
        small = F.interpolate(image, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        x = self.stem(torch.cat([depth_norm, small.to(depth_hr.dtype)], dim=1))  # (B, channels, h, w)
        for block in self.blocks:
            x = block(x, depth_norm)
        refined = depth_norm + self.head(x)
        # Capped in log depth (e^20 m) so that a diverging residual gives a finite depth, not inf.
        return (refined * std + mean).clamp(max=20.0).exp().clamp(min=self.min_depth)

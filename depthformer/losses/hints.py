"""Depth hints from the model's own cost volume (ours; off by default, not the paper's).

Watson et al. ("Self-supervised monocular depth hints", ICCV 2019) supervise a self-supervised
depth network with an external depth *hint* (SGM stereo) only at the pixels where the hint
explains the images better than the prediction does: where the photometric error of warping
with the hint is below the prediction's. Here the hint is the matcher's context-adjusted depth
``D̂_C``, detached, and it teaches the multi-frame decoded depths.

Why (``benchmarks/results/photometric_by_parallax_tiny_cpu.json``): where pixels move
far between frames (near points), the single-frame cues of the teacher and of the decoded
depth are off by more than 2× at about 4 % of the pixels, while the matcher (taught on the truth),
which searches the whole epipolar line, is at 0.5 %. The photometric loss prefers the truth there,
but from a depth that far off its warp lands many pixels away, outside the reach of a 3×3 SSIM
and bilinear gradient, so it cannot pull the decoded depth over; the decoded network never learns
to read the volume where the volume is right. A hint gives that gradient, and only where the
photometric error says the hint is better.

The comparison is trusted only where it can decide: where the hint and the prediction project
at least ``min_shift`` image pixels apart in the matching context. Below that they predict
nearly the same image and the comparison is decided by noise (the untrained volume at low
parallax is noise as well).
"""

from __future__ import annotations

import torch

from depthformer.geometry.projection import MIN_PROJECTED_DEPTH, reproject
from depthformer.losses.photometric import reprojection_losses, upsample_depth


def hint_mask(
    target_photo: torch.Tensor,
    contexts_photo: torch.Tensor,
    depth: torch.Tensor,
    hint: torch.Tensor,
    K: torch.Tensor,
    T_ctx_tgt: torch.Tensor,
    match_index: int,
    min_shift: float,
    alpha: float = 0.85,
    hint_error: torch.Tensor | None = None,
    own_error: torch.Tensor | None = None,
) -> torch.Tensor:
    """Pixels where the hint explains the frames better than the prediction (no gradient).

    Args:
        target_photo: (B, 3, H, W) un-augmented target image in [0, 1].
        contexts_photo: (B, N, 3, H, W) un-augmented context images.
        depth: (B, 1, h, w) predicted z-depth in metres (upsampled to H×W here).
        hint: (B, 1, H, W) hint z-depth in metres.
        K: (B, 3, 3) intrinsics at H×W.
        T_ctx_tgt: (B, N, 4, 4) target → context transforms.
        match_index: which context the shift is measured in (the matching context).
        min_shift: image pixels; below it the two depths count as indistinguishable.
        alpha: SSIM weight of the photometric error.
        hint_error: (B, 1, H, W) the hint's per-pixel minimum reprojection error, +inf where no
            context sees it (:func:`hint_error_map`); computed here when None.
        own_error: (B, 1, H, W) the same map of ``depth`` (upsampled to H×W); computed here
            when None.

    Returns:
        (B, 1, H, W) bool: some context sees the pixel with both depths, the hint's error is the
        smaller, and the two project ``≥ min_shift`` pixels apart, both in front of the camera.
    """
    if min_shift < 0:
        raise ValueError(f"min_shift: expected image pixels >= 0, got {min_shift}")
    with torch.no_grad():
        H, W = target_photo.shape[-2:]
        depth = upsample_depth(depth.detach(), (H, W))
        if hint_error is None:
            hint_error = hint_error_map(target_photo, contexts_photo, hint, K, T_ctx_tgt, alpha)
        if own_error is None:
            own_error = hint_error_map(target_photo, contexts_photo, depth, K, T_ctx_tgt, alpha)
        T = T_ctx_tgt[:, match_index].detach()
        uv_own, z_own = reproject(depth, K, T)
        uv_hint, z_hint = reproject(hint.detach(), K, T)
        in_front = (z_own > MIN_PROJECTED_DEPTH) & (z_hint > MIN_PROJECTED_DEPTH)
        apart = (uv_own - uv_hint).norm(dim=1, keepdim=True) >= min_shift
        return (hint_error < own_error) & in_front & apart


def hint_error_map(
    target_photo: torch.Tensor,
    contexts_photo: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    T_ctx_tgt: torch.Tensor,
    alpha: float = 0.85,
) -> torch.Tensor:
    """(B, 1, H, W) per-pixel minimum reprojection error of ``depth`` over the contexts, without
    auto-masking, ``+inf`` where no context sees the pixel (no gradient)."""
    with torch.no_grad():
        r = reprojection_losses(
            target_photo, contexts_photo, depth.detach(), K, T_ctx_tgt.detach(), automask=False, alpha=alpha
        )
        return r.seen_error()


def hint_loss(depth: torch.Tensor, hint: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``|ln depth − ln hint|`` on the masked pixels, averaged over all ``B·H·W`` pixels.

    Args:
        depth: (B, 1, h, w) predicted z-depth in metres; bilinearly upsampled to H×W first.
        hint: (B, 1, H, W) hint z-depth in metres (detached here).
        mask: (B, 1, H, W) bool, the pixels taught (:func:`hint_mask`).
    """
    depth = upsample_depth(depth, tuple(hint.shape[-2:]))
    error = (depth.clamp_min(1e-6).log() - hint.detach().clamp_min(1e-6).log()).abs()
    return (error * mask).mean()

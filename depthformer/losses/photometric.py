"""Photometric reprojection loss (paper §3.4; Monodepth2/ManyDepth practice).

``L_p = α (1 − SSIM(I_t, Î_t)) / 2 + (1 − α) |I_t − Î_t|`` with ``α = 0.85`` and SSIM on 3×3
windows with reflection padding. ``Î_t`` is a context frame inverse-warped into the target view
with the predicted depth and pose (:func:`depthformer.geometry.inverse_warp`). Over the contexts
``t−1, t+1`` the per-pixel minimum is taken; pixels are dropped where

* the un-warped context already explains the target better (auto-masking: static camera,
  objects moving with the camera, textureless regions), or
* no context sees the pixel (projection out of view or behind the camera).

Depths of lower resolution are bilinearly upsampled to the image size before warping.

Memory: the SSIM's local statistics are a dozen image-sized maps per context. With gradients on,
:func:`reprojection_losses` keeps none of them for the backward: the error is recomputed there
from the warped and target images (activation checkpointing; the same values and gradients).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from depthformer.geometry.warp import inverse_warp

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
IDENTITY_NOISE = 1e-5
# Error given to a context at pixels it does not see, so that it cannot win the minimum. The
# photometric error of images in [0, 1] is at most 1.
OUT_OF_VIEW_ERROR = 1e4


def ssim_dissimilarity(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per-pixel structural dissimilarity ``(1 − SSIM(x, y)) / 2`` clamped to ``[0, 1]``.

    Local statistics are 3×3 box averages of the reflection-padded images (Monodepth2),
    ``C1 = 0.01²``, ``C2 = 0.03²`` (images in ``[0, 1]``).

    Args:
        x: (B, C, H, W) image.
        y: (B, C, H, W) image of the same shape.

    Returns:
        (B, C, H, W) dissimilarity per channel; 0 for identical images.
    """
    if x.shape != y.shape or x.dim() != 4:
        raise ValueError(
            f"x, y: expected equal shapes (B, C, H, W), got {tuple(x.shape)} and {tuple(y.shape)}"
        )
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x = F.avg_pool2d(x, 3, 1)
    mu_y = F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x * mu_x
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y * mu_y
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return torch.clamp((1 - numerator / denominator) / 2, 0, 1)


def photometric_error(pred: torch.Tensor, target: torch.Tensor, alpha: float = 0.85) -> torch.Tensor:
    """Per-pixel photometric error ``α·mean_c SSIM-dissimilarity + (1 − α)·mean_c |pred − target|``.

    Args:
        pred: (B, C, H, W) synthesised image ``Î_t`` in [0, 1].
        target: (B, C, H, W) target image ``I_t`` in [0, 1].
        alpha: weight of the SSIM term.

    Returns:
        (B, 1, H, W) error, in [0, 1] for images in [0, 1].
    """
    l1 = (pred - target).abs().mean(dim=1, keepdim=True)
    ssim = ssim_dissimilarity(pred, target).mean(dim=1, keepdim=True)
    return alpha * ssim + (1 - alpha) * l1


def upsample_depth(depth: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Bilinearly resize a depth map to ``size`` (``align_corners=False``, docs/design.md: geometry).

    Args:
        depth: (B, 1, h, w) z-depth in metres.
        size: target ``(H, W)``.

    Returns:
        (B, 1, H, W) z-depth in metres; ``depth`` itself when it already has that size.
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth: expected shape (B, 1, h, w), got {tuple(depth.shape)}")
    if tuple(depth.shape[-2:]) == tuple(size):
        return depth
    return F.interpolate(depth, size=tuple(size), mode="bilinear", align_corners=False)


def identity_reprojection_error(
    target_photo: torch.Tensor,
    contexts_photo: torch.Tensor,
    alpha: float = 0.85,
    noise: float = IDENTITY_NOISE,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Photometric error of the *un-warped* contexts against the target (auto-masking, Monodepth2).

    Tiny noise ``|randn|·noise`` is *subtracted*, so that exact ties (bit-identical frames, flat
    regions where both errors vanish) always go to the identity and the pixel is masked, as
    Monodepth2's ``argmin`` over ``[identity, reprojection]`` does for exact ties; the noise only
    keeps the comparison free of systematic ties.

    Args:
        target_photo: (B, 3, H, W) un-augmented target image in [0, 1].
        contexts_photo: (B, N, 3, H, W) un-augmented context images in [0, 1].
        alpha: SSIM weight of :func:`photometric_error`.
        noise: scale of the tie-breaking noise (0 disables it).
        generator: random generator for the noise (torch's default when None).

    Returns:
        (B, N, H, W) identity error per context.
    """
    B, N, C, H, W = contexts_photo.shape
    target = target_photo.unsqueeze(1).expand(B, N, C, H, W).reshape(B * N, C, H, W)
    error = photometric_error(contexts_photo.reshape(B * N, C, H, W), target, alpha).reshape(B, N, H, W)
    if noise > 0:
        device = error.device if generator is None else generator.device
        eps = torch.randn(error.shape, generator=generator, dtype=error.dtype, device=device)
        error = error - noise * eps.to(error.device).abs()
    return error


@dataclass
class ReprojectionResult:
    """Outcome of :func:`reprojection_losses` at the image resolution H×W.

    Attributes:
        loss: (B, 1, H, W) per-pixel minimum photometric error over the contexts that see the
            pixel; 0 where no context sees it. Average it over ``mask``.
        mask: (B, 1, H, W) bool, the pixels that count (seen by a context, not auto-masked).
        winner: (B, 1, H, W) int64 index into the contexts of the minimum (0 where none sees).
        automasked: (B, 1, H, W) bool, pixels removed because an identity error was smaller.
        out_of_view: (B, 1, H, W) bool, pixels no context sees.
        warped: (B, N, 3, H, W) contexts warped into the target view ``Î_t``.
        valid: (B, N, 1, H, W) bool per-context projection validity.
    """

    loss: torch.Tensor
    mask: torch.Tensor
    winner: torch.Tensor
    automasked: torch.Tensor
    out_of_view: torch.Tensor
    warped: torch.Tensor
    valid: torch.Tensor

    def seen_error(self) -> torch.Tensor:
        """(B, 1, H, W) detached ``loss``, ``+inf`` where no context sees the pixel (auto-masked
        pixels keep their error): what the depth hints compare (:mod:`depthformer.losses.hints`)."""
        return torch.where(self.out_of_view, torch.full_like(self.loss, float("inf")), self.loss.detach())

    def masked_mean(self, extra_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Mean of ``loss`` over ``mask`` (and ``extra_mask``, (B, 1, H, W) bool); 0 when empty."""
        mask = self.mask if extra_mask is None else self.mask & extra_mask
        return masked_mean(self.loss, mask)


def masked_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over the True entries of ``mask`` (same shape); 0 (with graph) when empty."""
    weight = mask.to(values.dtype)
    return (values * weight).sum() / weight.sum().clamp(min=1.0)


def _check_inputs(
    target: torch.Tensor,
    contexts: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    T_ctx_tgt: torch.Tensor,
) -> None:
    if target.dim() != 4:
        raise ValueError(f"target_photo: expected shape (B, 3, H, W), got {tuple(target.shape)}")
    B, C, H, W = target.shape
    if contexts.dim() != 5 or contexts.shape[0] != B or contexts.shape[2:] != (C, H, W):
        raise ValueError(
            f"contexts_photo: expected shape ({B}, N, {C}, {H}, {W}), got {tuple(contexts.shape)}"
        )
    N = contexts.shape[1]
    if depth.dim() != 4 or depth.shape[:2] != (B, 1):
        raise ValueError(f"depth: expected shape ({B}, 1, h, w), got {tuple(depth.shape)}")
    if K.shape != (B, 3, 3):
        raise ValueError(f"K: expected shape ({B}, 3, 3), got {tuple(K.shape)}")
    if T_ctx_tgt.shape != (B, N, 4, 4):
        raise ValueError(f"T_ctx_tgt: expected shape ({B}, {N}, 4, 4), got {tuple(T_ctx_tgt.shape)}")


def reprojection_losses(
    target_photo: torch.Tensor,
    contexts_photo: torch.Tensor,
    depth: torch.Tensor,
    K: torch.Tensor,
    T_ctx_tgt: torch.Tensor,
    automask: bool = True,
    *,
    alpha: float = 0.85,
    identity_error: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
) -> ReprojectionResult:
    """Minimum reprojection error over the context frames with auto- and out-of-view masking.

    Args:
        target_photo: (B, 3, H, W) un-augmented target image ``I_t`` in [0, 1].
        contexts_photo: (B, N, 3, H, W) un-augmented context images in [0, 1].
        depth: (B, 1, h, w) predicted z-depth in metres of the target view; bilinearly
            upsampled to H×W first when smaller.
        K: (B, 3, 3) intrinsics in pixels at H×W.
        T_ctx_tgt: (B, N, 4, 4) target camera frame → context camera frame, per context.
        automask: apply Monodepth2 auto-masking.
        alpha: SSIM weight of :func:`photometric_error`.
        identity_error: (B, N, H, W) precomputed :func:`identity_reprojection_error` (it depends
            only on the images, so callers with several depths compute it once); computed here
            when None and ``automask``.
        generator: random generator of the identity noise when it is computed here.

    Returns:
        :class:`ReprojectionResult`.
    """
    _check_inputs(target_photo, contexts_photo, depth, K, T_ctx_tgt)
    B, N, C, H, W = contexts_photo.shape
    depth = upsample_depth(depth, (H, W))
    # Warp all contexts in one call: (B, N, ...) → (B·N, ...), batch-major.
    warped, valid = inverse_warp(
        contexts_photo.reshape(B * N, C, H, W),
        depth.unsqueeze(1).expand(B, N, 1, H, W).reshape(B * N, 1, H, W),
        K.unsqueeze(1).expand(B, N, 3, 3).reshape(B * N, 3, 3),
        T_ctx_tgt.reshape(B * N, 4, 4),
    )
    target = target_photo.unsqueeze(1).expand(B, N, C, H, W).reshape(B * N, C, H, W)
    if torch.is_grad_enabled() and warped.requires_grad:  # module docstring: memory
        errors = checkpoint(photometric_error, warped, target, alpha, use_reentrant=False)
    else:
        errors = photometric_error(warped, target, alpha)
    errors = errors.reshape(B, N, H, W)
    valid = valid.reshape(B, N, H, W)
    errors = torch.where(valid, errors, torch.full_like(errors, OUT_OF_VIEW_ERROR))
    min_error, winner = errors.min(dim=1, keepdim=True)  # (B, 1, H, W)
    seen = valid.any(dim=1, keepdim=True)
    loss = torch.where(seen, min_error, torch.zeros_like(min_error))

    automasked = torch.zeros_like(seen)
    if automask:
        if identity_error is None:
            identity_error = identity_reprojection_error(
                target_photo, contexts_photo, alpha, generator=generator
            )
        if identity_error.shape != (B, N, H, W):
            raise ValueError(
                f"identity_error: expected shape ({B}, {N}, {H}, {W}), got {tuple(identity_error.shape)}"
            )
        min_identity = identity_error.min(dim=1, keepdim=True).values
        automasked = (min_identity <= min_error.detach()) & seen
    return ReprojectionResult(
        loss=loss,
        mask=seen & ~automasked,
        winner=winner,
        automasked=automasked,
        out_of_view=~seen,
        warped=warped.reshape(B, N, C, H, W),
        valid=valid.unsqueeze(2),
    )

"""Inverse warping (view synthesis) of a context image into the target view (paper §3.4).

For every target pixel, backproject with the target depth, move into the context camera with
``T_ctx_tgt``, project, and bilinearly sample the context image there. Used by the photometric
loss; the result ``Î_t`` should equal ``I_t`` wherever depth and pose are right and the scene is
static and visible in both views.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from depthformer.geometry.precision import full_precision
from depthformer.geometry.projection import in_view_mask, pixel_to_grid, reproject


@full_precision
def inverse_warp(
    image_ctx: torch.Tensor,
    depth_tgt: torch.Tensor,
    K: torch.Tensor,
    T_ctx_tgt: torch.Tensor,
    padding_mode: str = "zeros",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Synthesise the target view from a context image.

    Args:
        image_ctx: (B, C, H, W) context image (any values; bilinear sampling).
        depth_tgt: (B, 1, H, W) z-depth in metres of the target view.
        K: (B, 3, 3) intrinsics at H×W, shared by both views.
        T_ctx_tgt: (B, 4, 4) target camera frame → context camera frame.
        padding_mode: ``grid_sample`` padding for samples outside the image.

    Returns:
        warped: (B, C, H, W) context image resampled into the target view.
        valid: (B, 1, H, W) bool, the projection lands inside the context image in front of
            the camera (docs/design.md: geometry).
    """
    if image_ctx.shape[-2:] != depth_tgt.shape[-2:]:
        raise ValueError(
            f"image_ctx {tuple(image_ctx.shape)} and depth_tgt {tuple(depth_tgt.shape)} differ in size"
        )
    H, W = depth_tgt.shape[-2:]
    uv, z = reproject(depth_tgt, K, T_ctx_tgt)
    grid = pixel_to_grid(uv, H, W)  # (B, H, W, 2)
    warped = F.grid_sample(image_ctx, grid, mode="bilinear", padding_mode=padding_mode, align_corners=False)
    return warped, in_view_mask(uv, z, H, W)

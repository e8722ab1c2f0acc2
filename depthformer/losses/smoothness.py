"""Edge-aware depth smoothness (paper §3.4; Monodepth2's ``get_smooth_loss``).

``L_s = mean |∂_x d*| e^{−|∂_x I|} + mean |∂_y d*| e^{−|∂_y I|}`` on the mean-normalised inverse
depth ``d* = d⁻¹ / mean(d⁻¹)`` (per image), with first derivatives as forward differences and
image gradients averaged over the colour channels. Normalising removes the scale of the
prediction, so the term cannot be lowered by shrinking the depth range.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def _resize_image(image: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(B, 3, H, W) → (B, 3, h, w) bilinear with anti-aliasing (like the PIL pyramid of Monodepth2)."""
    if tuple(image.shape[-2:]) == tuple(size):
        return image
    return F.interpolate(image, size=tuple(size), mode="bilinear", align_corners=False, antialias=True)


def edge_aware_smoothness(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """First-derivative edge-aware smoothness of the mean-normalised inverse depth.

    Args:
        depth: (B, 1, h, w) predicted z-depth in metres (positive), target view.
        image: (B, 3, H, W) target image in [0, 1]; resized to h×w when the sizes differ.

    Returns:
        Scalar loss (0 for a constant depth).
    """
    if depth.dim() != 4 or depth.shape[1] != 1:
        raise ValueError(f"depth: expected shape (B, 1, h, w), got {tuple(depth.shape)}")
    if image.dim() != 4 or image.shape[0] != depth.shape[0]:
        raise ValueError(f"image: expected shape ({depth.shape[0]}, C, H, W), got {tuple(image.shape)}")
    image = _resize_image(image, depth.shape[-2:])
    inv_depth = 1.0 / depth
    norm = inv_depth / (inv_depth.mean(dim=(2, 3), keepdim=True) + 1e-7)

    grad_depth_x = (norm[:, :, :, :-1] - norm[:, :, :, 1:]).abs()
    grad_depth_y = (norm[:, :, :-1, :] - norm[:, :, 1:, :]).abs()
    grad_image_x = (image[:, :, :, :-1] - image[:, :, :, 1:]).abs().mean(dim=1, keepdim=True)
    grad_image_y = (image[:, :, :-1, :] - image[:, :, 1:, :]).abs().mean(dim=1, keepdim=True)
    return (grad_depth_x * torch.exp(-grad_image_x)).mean() + (grad_depth_y * torch.exp(-grad_image_y)).mean()

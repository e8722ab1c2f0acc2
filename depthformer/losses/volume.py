"""The photometric loss of the cost volume itself: ``L_H`` taken over every candidate (ours).

The paper trains the matcher through ``L_H``, the photometric error ``L_p`` of the high-response
depth ``D̂_H`` (§3.3.1, §3.4). That gradient reaches the attention only through the window of
``2s + 1`` bins around its arg-max, and only as the local slope of ``L_p`` at ``D̂_H``; while
the attention is near uniform (max ≈ 1/D, below ``λ_min``, which masks the term out as well) the
arg-max is noise and the matcher gets no usable signal (``docs/design.md``, "Training the
matcher").

Here ``L_p`` is evaluated at every candidate depth instead and weighted by the attention:

    ``L_V = mean_p Σ_i A_p[i] · (e_p[i] − min_j e_p[j])``,

where ``e_p[i]`` is ``L_p`` (min over the context frames, SSIM + L1) of the image pixels of grid
cell ``p`` warped with the fronto-parallel depth ``d_i`` and the predicted pose, averaged over
the cell. For a peaked attention ``L_V`` is ``L_p`` at the peak's depth (less its minimum), the
paper's ``L_H``; for a flat one its gradient ``∂L_V/∂A_p[i] = e_p[i] − min e_p`` reaches every
bin and says which depths explain the images. No ground truth is involved: the errors come from
the same images and predicted poses as every photometric term, and are detached (a target for
the attention, not a path into the pose). Cells the auto-mask would drop (the un-warped context
explains them at least as well as the best bin) and cells without a valid candidate are left
out.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from depthformer.geometry.warp import inverse_warp
from depthformer.losses.photometric import OUT_OF_VIEW_ERROR, photometric_error

# Depth planes warped at once: memory B·N·chunk·3·H·W floats.
PLANE_CHUNK = 8


@torch.no_grad()
def photometric_volume(
    target_photo: torch.Tensor,
    contexts_photo: torch.Tensor,
    K: torch.Tensor,
    T_ctx_tgt: torch.Tensor,
    depth_bins: torch.Tensor,
    grid_size: tuple[int, int],
    alpha: float = 0.85,
    chunk: int = PLANE_CHUNK,
) -> torch.Tensor:
    """Plane-sweep photometric error of every depth bin, pooled onto the matching grid.

    Args:
        target_photo: (B, 3, H, W) un-augmented target image in [0, 1].
        contexts_photo: (B, N, 3, H, W) un-augmented context images in [0, 1].
        K: (B, 3, 3) intrinsics in pixels at H×W.
        T_ctx_tgt: (B, N, 4, 4) target camera frame → context camera frame, per context.
        depth_bins: (B, D) candidate depths in metres.
        grid_size: (h, w) of the cost volume; H and W must be multiples of h and w.
        alpha: SSIM weight of the photometric error.
        chunk: bins warped at once.

    Returns:
        (B, D, h, w) error ``e[i]``: per image pixel the minimum over contexts of the
        photometric error at depth ``d_i`` (``OUT_OF_VIEW_ERROR`` where no context sees it),
        averaged over each grid cell's pixels. No gradient.
    """
    B, N, C, H, W = contexts_photo.shape
    h, w = grid_size
    if H % h or W % w:
        raise ValueError(f"grid_size: expected divisors of the image size {(H, W)}, got {(h, w)}")
    if tuple(depth_bins.shape[:1]) != (B,) or depth_bins.dim() != 2:
        raise ValueError(f"depth_bins: expected shape (B={B}, D), got {tuple(depth_bins.shape)}")
    if chunk < 1:
        raise ValueError(f"chunk: expected >= 1, got {chunk}")
    D = depth_bins.shape[1]
    errors = []
    for start in range(0, D, chunk):
        bins = depth_bins[:, start : start + chunk].float()  # (B, c)
        c = bins.shape[1]
        # Every (sample, bin, context) is one warp of a constant-depth plane: (B·c·N, ...) batch-major.
        depth = bins[:, :, None, None, None, None].expand(B, c, N, 1, H, W).reshape(B * c * N, 1, H, W)
        images = contexts_photo[:, None].expand(B, c, N, C, H, W).reshape(B * c * N, C, H, W)
        warped, valid = inverse_warp(
            images.float(), depth,
            K[:, None, None].expand(B, c, N, 3, 3).reshape(-1, 3, 3).float(),
            T_ctx_tgt[:, None].expand(B, c, N, 4, 4).reshape(-1, 4, 4).float(),
        )  # fmt: skip
        target = target_photo[:, None, None].expand(B, c, N, C, H, W).reshape(B * c * N, C, H, W).float()
        error = photometric_error(warped, target, alpha)  # (B·c·N, 1, H, W)
        error = torch.where(valid, error, torch.full_like(error, OUT_OF_VIEW_ERROR))
        error = error.reshape(B * c, N, H, W).min(dim=1, keepdim=True).values  # (B·c, 1, H, W)
        errors.append(F.adaptive_avg_pool2d(error, (h, w)).reshape(B, c, h, w))  # cell means
    return torch.cat(errors, dim=1)  # (B, D, h, w)


def expected_photometric_error(
    attention: torch.Tensor,
    error: torch.Tensor,
    valid: torch.Tensor,
    keep: torch.Tensor,
    identity_error: torch.Tensor | None = None,
) -> torch.Tensor:
    """``mean_p Σ_i A_p[i] (e_p[i] − min_j e_p[j])`` over the kept cells (module docstring).

    Args:
        attention: (B, D, h, w) cost volume ``A`` (sums to 1 over the valid bins).
        error: (B, D, h, w) detached :func:`photometric_volume`.
        valid: (B, D, h, w) bool candidate validity; invalid bins are ignored.
        keep: (B, 1, h, w) bool cells that count.
        identity_error: (B, 1, h, w) the un-warped contexts' error pooled onto the grid, or None:
            cells it explains at least as well as the best bin are auto-masked (Monodepth2).

    Returns:
        Scalar excess photometric error of the attention over each cell's best bin (0 when no
        cell is kept).
    """
    if error.shape != attention.shape or valid.shape != attention.shape:
        raise ValueError(
            f"attention, error, valid: expected one shape (B, D, h, w), got {tuple(attention.shape)}, "
            f"{tuple(error.shape)}, {tuple(valid.shape)}"
        )
    error = error.detach().masked_fill(~valid, OUT_OF_VIEW_ERROR)
    best = error.min(dim=1, keepdim=True).values  # (B, 1, h, w)
    excess = (error - best).masked_fill(~valid, 0.0)  # (B, D, h, w)
    per_cell = (attention * excess).sum(dim=1, keepdim=True)  # (B, 1, h, w)
    kept = keep & valid.any(dim=1, keepdim=True)
    if identity_error is not None:
        kept = kept & (identity_error > best)
    count = kept.sum()
    return torch.where(count > 0, (per_cell * kept).sum() / count.clamp(min=1), per_cell.sum() * 0.0)

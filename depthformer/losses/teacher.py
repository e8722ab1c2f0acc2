"""Teacher–student consistency of ManyDepth (DESIGN §3; ManyDepth, Watson et al. CVPR 2021 §3.3).

Multi-frame matching fails on moving objects, at pixels without any valid candidate and when
the matching context was replaced by the target (static-frame augmentation). At such pixels the
multi-frame outputs are not trained photometrically but pulled (L1) towards the detached depth of
the single-frame teacher. Matching is *unreliable* where the high-response depth ``D̂_H`` and the
teacher disagree by more than a factor ``ratio`` (ManyDepth: ``|D_cv − D_mono| / D_mono < 1`` and
``|D_mono − D_cv| / D_cv < 1``, i.e. ``ratio = 2``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from depthformer.geometry.projection import MIN_PROJECTED_DEPTH, infinity_parallax, reproject
from depthformer.losses.photometric import masked_mean, upsample_depth

# How the L1-to-teacher term is averaged (l1_to_teacher).
CONSISTENCY_MEANS = ("image", "mask")


def unreliable_matching_mask(
    high_response_depth: torch.Tensor,
    teacher_depth: torch.Tensor,
    matching_valid: torch.Tensor,
    matching_augmented: torch.Tensor,
    ratio: float = 2.0,
    tested: torch.Tensor | None = None,
) -> torch.Tensor:
    """Pixels where multi-frame matching must not be trusted, at full resolution.

    The h×w inputs are upsampled to H×W by nearest neighbour (ManyDepth upsamples its
    lowest-cost depth the same way), so a matching cell flags all the pixels it covers.

    Args:
        high_response_depth: (B, 1, h, w) ``D̂_H`` in metres (DESIGN §2.3).
        teacher_depth: (B, 1, H, W) single-frame teacher z-depth in metres (finest scale); it
            is detached here.
        matching_valid: (B, 1, h, w) bool, the pixel has at least one valid candidate.
        matching_augmented: (B,) bool, the sample's matching context was replaced (the whole
            image is unreliable).
        ratio: disagreement factor above which a pixel is unreliable (``math.inf`` disables the
            test).
        tested: (B, 1, h, w) bool, the cells the ratio test applies to (e.g. the confident
            ones, ``c ≥ λ_min``); None applies it everywhere (ManyDepth). Cells without a
            candidate and augmented samples are unreliable either way.

    Returns:
        (B, 1, H, W) bool, True where matching is unreliable.
    """
    B, _, H, W = teacher_depth.shape
    if high_response_depth.dim() != 4 or high_response_depth.shape[:2] != (B, 1):
        raise ValueError(
            f"high_response_depth: expected shape ({B}, 1, h, w), got {tuple(high_response_depth.shape)}"
        )
    if matching_valid.shape != high_response_depth.shape:
        raise ValueError(
            f"matching_valid: expected shape {tuple(high_response_depth.shape)}, "
            f"got {tuple(matching_valid.shape)}"
        )
    if tested is not None and tested.shape != high_response_depth.shape:
        raise ValueError(
            f"tested: expected shape {tuple(high_response_depth.shape)}, got {tuple(tested.shape)}"
        )
    if matching_augmented.shape != (B,):
        raise ValueError(f"matching_augmented: expected shape ({B},), got {tuple(matching_augmented.shape)}")
    teacher = teacher_depth.detach()
    matching = F.interpolate(high_response_depth.detach(), size=(H, W), mode="nearest")
    has_candidate = F.interpolate(matching_valid.float(), size=(H, W), mode="nearest") > 0.5
    eps = 1e-7
    disagreement = torch.maximum(matching / (teacher + eps), teacher / (matching + eps))
    disagrees = disagreement > ratio
    if tested is not None:
        disagrees &= F.interpolate(tested.float(), size=(H, W), mode="nearest") > 0.5
    augmented = matching_augmented.to(teacher.device).view(B, 1, 1, 1)
    return disagrees | ~has_candidate | augmented


def unresolved_matching_mask(
    teacher_depth: torch.Tensor, K: torch.Tensor, T_ctx_tgt: torch.Tensor, ratio: float, min_parallax: float
) -> torch.Tensor:
    """Cells whose match cannot tell the teacher's depth from ``ratio`` times more or less (ours).

    The points at ``teacher / ratio`` and ``teacher · ratio`` on a cell's ray are projected into
    the matching context; where they land within ``min_parallax`` pixels of each other, the cost
    volume cannot resolve depth to the ratio test's precision (near the epipole, far away, or a
    small motion), so the ratio test cannot vouch for the cell either. The untrained matcher's
    answer there is noise that the photometric loss cannot correct (the decoded depth's worst
    band in ``benchmarks/results/consistency_mean_tiny_cpu.json``).

    Args:
        teacher_depth: (B, 1, h, w) detached teacher z-depth in metres at the matching grid.
        K: (B, 3, 3) intrinsics of that grid, in its pixels.
        T_ctx_tgt: (B, 4, 4) target → matching-context transform (detached).
        ratio: the ratio test's factor (> 1).
        min_parallax: grid pixels.

    Returns:
        (B, 1, h, w) bool, True where both points are in front of the context camera and
        project closer than ``min_parallax``. A point behind the camera counts as resolved:
        its candidates are invalid, which the validity masks handle.
    """
    _check_grid_depth(teacher_depth)
    if ratio <= 1.0:
        raise ValueError(f"ratio: expected a factor > 1, got {ratio}")
    depth, T = teacher_depth.detach(), T_ctx_tgt.detach()
    uv_near, z_near = reproject(depth / ratio, K, T)
    uv_far, z_far = reproject(depth * ratio, K, T)
    in_front = (z_near > MIN_PROJECTED_DEPTH) & (z_far > MIN_PROJECTED_DEPTH)
    return in_front & ((uv_near - uv_far).norm(dim=1, keepdim=True) < min_parallax)


def _check_grid_depth(teacher_depth: torch.Tensor) -> None:
    if teacher_depth.dim() != 4 or teacher_depth.shape[1] != 1:
        raise ValueError(f"teacher_depth: expected shape (B, 1, h, w), got {tuple(teacher_depth.shape)}")


def large_parallax_mask(
    teacher_depth: torch.Tensor, K: torch.Tensor, T_ctx_tgt: torch.Tensor, max_parallax: float
) -> torch.Tensor:
    """Cells whose teacher depth moves more than ``max_parallax`` grid pixels between the views (ours).

    The parallax of a cell is the distance between where its point at the teacher's depth and
    a point at infinite depth on the same ray land in the matching context: the depth-dependent
    part of its motion. Where it is large (the nearest surfaces), matching itself is least
    reliable: at 640×192 even an SSIM plane sweep of the RGB with the true pose is twice as far
    off at ≥ 4 grid pixels as below (``benchmarks/results/oracle_by_parallax_seed1000_640x192_cpu.json``).
    In the one GPU run with it (issue 7, session 24, without the ratio test) it did not help at
    those pixels; the ratio test did.

    Args:
        teacher_depth: (B, 1, h, w) detached teacher z-depth in metres at the matching grid.
        K: (B, 3, 3) intrinsics of that grid, in its pixels.
        T_ctx_tgt: (B, 4, 4) target → matching-context transform (detached).
        max_parallax: grid pixels (> 0).

    Returns:
        (B, 1, h, w) bool, True where the point is in front of the context camera and its
        parallax exceeds ``max_parallax``; a point behind the camera is left to the validity masks.
    """
    _check_grid_depth(teacher_depth)
    if max_parallax <= 0.0:
        raise ValueError(f"max_parallax: expected grid pixels > 0, got {max_parallax}")
    in_front, parallax = infinity_parallax(teacher_depth.detach(), K, T_ctx_tgt.detach())
    return in_front & (parallax > max_parallax)


def l1_to_teacher(
    depth: torch.Tensor, teacher_depth: torch.Tensor, mask: torch.Tensor, mean_over: str = "image"
) -> torch.Tensor:
    """``|depth − teacher|`` on the masked pixels, averaged, no gradient into the teacher.

    Args:
        depth: (B, 1, h, w) multi-frame z-depth in metres; bilinearly upsampled to H×W first.
        teacher_depth: (B, 1, H, W) teacher z-depth in metres (detached here).
        mask: (B, 1, H, W) bool, the pixels that get the term (the unreliable ones).
        mean_over: ``"image"`` (ManyDepth): the masked error averaged over all ``B·H·W``
            pixels, so that each masked pixel weighs what it would weigh in the photometric
            mean it replaces and the term shrinks with the mask; ``"mask"``: averaged over the
            masked pixels only, a term of constant total weight however few they are.

    Returns:
        Scalar in metres; 0 (still connected to ``depth``'s graph) when the mask is empty.
    """
    if mean_over not in CONSISTENCY_MEANS:
        raise ValueError(f"mean_over: expected one of {CONSISTENCY_MEANS}, got {mean_over!r}")
    if teacher_depth.dim() != 4 or teacher_depth.shape[1] != 1:
        raise ValueError(f"teacher_depth: expected shape (B, 1, H, W), got {tuple(teacher_depth.shape)}")
    if mask.shape != teacher_depth.shape:
        raise ValueError(f"mask: expected shape {tuple(teacher_depth.shape)}, got {tuple(mask.shape)}")
    depth = upsample_depth(depth, teacher_depth.shape[-2:])
    error = (depth - teacher_depth.detach()).abs()
    if mean_over == "image":
        return (error * mask).mean()
    return masked_mean(error, mask)

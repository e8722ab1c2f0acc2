"""Teacher–student consistency of ManyDepth (paper §3.4; ManyDepth, Watson et al. CVPR 2021 §3.3).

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
        high_response_depth: (B, 1, h, w) ``D̂_H`` in metres (paper §3.3.1).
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

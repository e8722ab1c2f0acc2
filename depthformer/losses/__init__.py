"""Self-supervised training losses (paper §3.4): photometric reprojection with
auto-masking, edge-aware smoothness, the ManyDepth teacher–student terms and the full objective.
"""

from depthformer.losses.objective import LossTerms, LossWeights, compute_objective, scale_weights
from depthformer.losses.photometric import (
    ReprojectionResult,
    identity_reprojection_error,
    masked_mean,
    photometric_error,
    reprojection_losses,
    ssim_dissimilarity,
    upsample_depth,
)
from depthformer.losses.smoothness import edge_aware_smoothness
from depthformer.losses.teacher import l1_to_teacher, unreliable_matching_mask

__all__ = [
    "LossTerms",
    "LossWeights",
    "ReprojectionResult",
    "compute_objective",
    "edge_aware_smoothness",
    "identity_reprojection_error",
    "l1_to_teacher",
    "masked_mean",
    "photometric_error",
    "reprojection_losses",
    "scale_weights",
    "ssim_dissimilarity",
    "unreliable_matching_mask",
    "upsample_depth",
]

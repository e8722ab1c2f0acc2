"""Evaluation presets per dataset and flip post-processing (paper §4.3).

Presets (``EvalConfig`` values; the per-image protocol itself is
:func:`~depthformer.evaluation.metrics.evaluate_image`):

==================  =========  =========  ==========================================
split               Garg crop  cap (m)    ground truth
==================  =========  =========  ==========================================
``eigen``           yes        80         raw Velodyne projected (``export-gt``)
``eigen_benchmark`` yes        80         depth-benchmark annotated maps ("improved")
``ddad``            no         200        front-camera LiDAR
``synthetic``       no         80         exact rendered depth (the ~250 m backdrop is
                                          beyond the cap and so excluded)
``folder``          no         80         a user ``--gt`` file
==================  =========  =========  ==========================================

Every preset uses ``min_depth = 1e-3`` and per-image median scaling.

Flip post-processing (Monodepth2, Godard et al. 2017/2019): the network also sees the
horizontally mirrored input (target, contexts, and intrinsics ``cx → W − 1 − cx``); its
prediction ``d_f`` is flipped back and blended with the plain one ``d`` in disparity (inverse
depth) space, as Monodepth2's ``batch_post_process_disparity``:

    l = linspace(0, 1, W) per column;  m_l = 1 − clip(20 (l − 0.05), 0, 1);  m_r = flip(m_l)
    disp = m_r · disp(d) + m_l · disp(d_f) + (1 − m_l − m_r) · ½ (disp(d) + disp(d_f))

i.e. the mean in the interior and, in the outer 5–10 % of columns, the prediction whose
border is not the disoccluded one. It is applied to every output at its own resolution.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from depthformer.config import EvalConfig
from depthformer.errors import InputError

EVAL_PRESETS: dict[str, EvalConfig] = {
    "eigen": EvalConfig(min_depth=1e-3, max_depth=80.0, garg_crop=True, median_scaling=True),
    "eigen_benchmark": EvalConfig(min_depth=1e-3, max_depth=80.0, garg_crop=True, median_scaling=True),
    "ddad": EvalConfig(min_depth=1e-3, max_depth=200.0, garg_crop=False, median_scaling=True),
    "synthetic": EvalConfig(min_depth=1e-3, max_depth=80.0, garg_crop=False, median_scaling=True),
    "folder": EvalConfig(min_depth=1e-3, max_depth=80.0, garg_crop=False, median_scaling=True),
}


def eval_preset(split: str, post_process: bool = False) -> EvalConfig:
    """The protocol of a split (see the table above), with flip post-processing on or off.

    Raises:
        InputError: unknown split name.
    """
    if split not in EVAL_PRESETS:
        raise InputError(f"--split: expected one of {sorted(EVAL_PRESETS)}, got {split!r}")
    return replace(EVAL_PRESETS[split], post_process=post_process)


def edge_masks(width: int, device: torch.device | str | None = None, dtype: torch.dtype = torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Monodepth2's column weights ``(m_l, m_r)``, each (width,), for :func:`blend_flipped`."""
    l = torch.linspace(0.0, 1.0, width, dtype=torch.float64)
    m_l = 1.0 - torch.clamp(20.0 * (l - 0.05), 0.0, 1.0)
    return m_l.to(device=device, dtype=dtype), m_l.flip(0).to(device=device, dtype=dtype)


def blend_flipped(depth: torch.Tensor, depth_of_flipped: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Blend a prediction with the (un-flipped back) prediction of the mirrored input.

    Args:
        depth: (B, 1, H, W) z-depth in metres predicted for the input.
        depth_of_flipped: (B, 1, H, W) z-depth predicted for the mirrored input, still mirrored
            (this function flips it back).
        eps: floor of the depths before inversion.

    Returns:
        (B, 1, H, W) blended z-depth in metres (blending in disparity, see the module docstring).
    """
    if depth.shape != depth_of_flipped.shape or depth.dim() != 4:
        raise ValueError(f"depth, depth_of_flipped: expected equal (B, 1, H, W) shapes, "
                         f"got {tuple(depth.shape)} and {tuple(depth_of_flipped.shape)}")
    disp = 1.0 / depth.clamp(min=eps)
    disp_f = 1.0 / depth_of_flipped.flip(-1).clamp(min=eps)
    m_l, m_r = edge_masks(depth.shape[-1], depth.device, depth.dtype)
    blended = m_r * disp + m_l * disp_f + (1.0 - m_l - m_r) * 0.5 * (disp + disp_f)
    return 1.0 / blended


def post_process_depths(depths: dict[str, torch.Tensor], depths_of_flipped: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """:func:`blend_flipped` applied to every output (name → (B, 1, h, w) z-depth in metres)."""
    missing = set(depths) ^ set(depths_of_flipped)
    if missing:
        raise ValueError(f"post_process_depths: outputs {sorted(missing)} are not in both predictions")
    return {name: blend_flipped(depths[name], depths_of_flipped[name]) for name in depths}

"""Gradient-flow diagnostics: how much each module's gradient and optimiser step amount to.

Adam moves a parameter by ``lr · m̂ / (√v̂ + eps)``: a module whose gradients sit below ``eps``
(1e-8) moves at a small fraction of the learning rate whatever its loss says. Two numbers per
module show it:

* the gradient RMS over all of the module's parameter elements (after freezing and clipping,
  what the optimiser sees);
* the step ratio, the median over its elements of ``|Δθ| / lr`` for one optimiser step (over
  the parameters the loss reached): about 1 for Adam's first step on a healthy gradient,
  ``g / (g + eps)`` where ``g ≪ eps``;
* the matching parallax: how far the predicted motion moves the teacher's depth along the
  epipolar line on the matching grid (median over cells, grid pixels). Near 0, every candidate of
  a pixel samples the same context feature, the attention cannot tell them apart and the
  matcher's gradient cancels over the bins;
* where the data carries the true motion, how the predicted one agrees with it
  (:func:`motion_statistics`): a translation cosine below 0 is a motion guessed backwards.

:class:`StepProbe` records both around one ``optimizer.step()``; the trainer runs it on the steps
it logs, and ``benchmarks/tools/gradient_flow.py`` prints them beside the cost volume's
statistics (:func:`volume_statistics`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from depthformer.geometry import scale_intrinsics
from depthformer.geometry.projection import infinity_parallax

# The modules of DepthFormer whose gradients are reported, in the order of the forward pass.
MODULE_GROUPS = ("matching", "transformer", "context_adjustment", "depth_net", "teacher", "pose_net")


def module_groups(model: nn.Module, layers: bool = False) -> dict[str, list[nn.Parameter]]:
    """Trainable parameters of each of :data:`MODULE_GROUPS` present on ``model``.

    Args:
        model: a :class:`~depthformer.models.depthformer.DepthFormer` (unwrapped).
        layers: also one group per transformer layer (``transformer.cross.0`` …,
            ``transformer.candidate_refine.0`` …).

    Returns:
        name → parameters (only those with ``requires_grad``), groups without any left out.
    """
    groups: dict[str, list[nn.Parameter]] = {}
    for name in MODULE_GROUPS:
        module = getattr(model, name, None)
        if isinstance(module, nn.Module):
            groups[name] = [p for p in module.parameters() if p.requires_grad]
    if layers and isinstance(getattr(model, "transformer", None), nn.Module):
        for child_name, child in model.transformer.named_children():
            if isinstance(child, nn.ModuleList):
                for index, layer in enumerate(child):
                    groups[f"transformer.{child_name}.{index}"] = [p for p in layer.parameters() if p.requires_grad]
    return {name: params for name, params in groups.items() if params}


def gradient_rms(groups: dict[str, list[nn.Parameter]]) -> dict[str, float]:
    """RMS of each group's gradient over all its elements (a parameter without one counts as 0).

    Returns:
        name → RMS (0.0 where no parameter of the group has a gradient).
    """
    out = {}
    for name, params in groups.items():
        total = sum(p.numel() for p in params)
        squares = [p.grad.detach().float().pow(2).sum() for p in params if p.grad is not None]
        out[name] = float(torch.stack(squares).sum().div(total).sqrt()) if squares else 0.0
    return out


class StepProbe:
    """Step ratios ``median |Δθ| / lr`` of one optimiser step, per group.

    Usage: ``probe = StepProbe(groups)`` just before ``optimizer.step()`` (it copies the
    parameters, transiently), then ``probe.ratios(lr)`` just after.

    Args:
        groups: from :func:`module_groups`.
    """

    def __init__(self, groups: dict[str, list[nn.Parameter]]) -> None:
        # Only parameters the loss reached: the last cross layer's value and output projections,
        # for one, never get a gradient (only its attention is used), and would read as 0.
        self.groups = {name: [p for p in params if p.grad is not None] for name, params in groups.items()}
        self._before = {name: [p.detach().clone() for p in params] for name, params in self.groups.items()}

    def ratios(self, lr: float) -> dict[str, float]:
        """name → median over the group's elements of ``|θ_after − θ_before| / lr`` (parameters
        with a gradient only; 0 for a group without any)."""
        if not lr > 0:
            raise ValueError(f"lr: expected a positive learning rate, got {lr}")
        out = {}
        for name, params in self.groups.items():
            if not params:
                out[name] = 0.0
                continue
            moved = torch.cat([(p.detach() - b).abs().flatten().float() for p, b in zip(params, self._before[name])])
            out[name] = float(moved.median()) / lr
        self._before = {}
        return out


@dataclass(frozen=True)
class VolumeStatistics:
    """How peaked a batch's cost volume is (pixels with at least one valid candidate).

    Attributes:
        confidence_max: largest ``c_p = max_i A_p[i]``.
        confidence_mean: mean ``c_p``.
        confident_fraction: fraction of pixels with ``c_p ≥ λ_min``.
        uniform_confidence: ``1 / D``, the confidence of a uniform column, for comparison.
        logit_spread: median over pixels of the std over valid bins of the last layer's
            head-summed logits.
    """

    confidence_max: float
    confidence_mean: float
    confident_fraction: float
    uniform_confidence: float
    logit_spread: float


def volume_statistics(attention: torch.Tensor, logits: torch.Tensor, valid: torch.Tensor,
                      threshold: float) -> VolumeStatistics:  # fmt: skip
    """Statistics of a cost volume.

    Args:
        attention: (B, D, h, w) head-averaged attention ``A``.
        logits: (B, D, h, w) head-summed logits of the last layer (0 at invalid bins).
        valid: (B, D, h, w) bool candidate validity.
        threshold: λ_min.
    """
    if attention.dim() != 4 or logits.shape != attention.shape or valid.shape != attention.shape:
        raise ValueError(
            f"attention, logits, valid: expected one shape (B, D, h, w), got {tuple(attention.shape)}, "
            f"{tuple(logits.shape)}, {tuple(valid.shape)}"
        )
    with torch.no_grad():
        D = attention.shape[1]
        any_valid = valid.any(dim=1)  # (B, h, w)
        confidence = attention.max(dim=1).values[any_valid].float()  # (pixels,)
        count = valid.sum(dim=1).clamp(min=1)  # (B, h, w)
        mean = (logits * valid).sum(dim=1) / count
        var = ((logits - mean[:, None]) ** 2 * valid).sum(dim=1) / count
        spread = var.sqrt()[any_valid].float()
        if confidence.numel() == 0:
            return VolumeStatistics(0.0, 0.0, 0.0, 1.0 / D, 0.0)
        return VolumeStatistics(
            confidence_max=float(confidence.max()),
            confidence_mean=float(confidence.mean()),
            confident_fraction=float((confidence >= threshold).float().mean()),
            uniform_confidence=1.0 / D,
            logit_spread=float(spread.median()),
        )


@torch.no_grad()
def matching_parallax(
    teacher_depth: torch.Tensor, K: torch.Tensor, T_match: torch.Tensor, grid_size: tuple[int, int]
) -> float:
    """Median depth-dependent motion of the teacher's depth on the matching grid (grid pixels).

    Args:
        teacher_depth: (B, 1, H, W) single-frame depth in metres, target camera.
        K: (B, 3, 3) intrinsics at H×W.
        T_match: (B, 4, 4) ``T_ctx_tgt`` of the matching context (predicted or true).
        grid_size: (h, w) of the cost volume.
    """
    H, W = teacher_depth.shape[-2:]
    h, w = grid_size
    depth = F.interpolate(teacher_depth.float(), size=(h, w), mode="area")
    K_grid = scale_intrinsics(K.float(), w / W, h / H)
    in_front, parallax = infinity_parallax(depth, K_grid, T_match.float())
    values = parallax[in_front]
    return float(values.median()) if values.numel() else 0.0


MOVING_M = 1e-3  # true translations below this (metres) are a pause of the camera


def motion_errors(T_pred: torch.Tensor, T_true: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """How a predicted camera motion agrees with a true one, pair by pair.

    Args:
        T_pred: (…, 4, 4) predicted ``T_ctx_tgt``.
        T_true: (…, 4, 4) true ``T_ctx_tgt`` (synthetic frames, DDAD, KITTI's OXTS).

    Returns:
        Tensors of shape …: the cosine of the translation directions; the ratio of their lengths
        (predicted / true; the self-supervised scale is arbitrary); the angle of the relative
        rotation ``R_predᵀ R_true`` and the angle between the translation directions, both in
        degrees; and whether the true translation exceeds :data:`MOVING_M`. The direction's angle
        is what moves the epipole: a cosine of 0.9995 is 1.8°, some 10 px of a forward camera's
        epipole at 640 px wide. A negative cosine is a motion guessed backwards.
    """
    t_pred, t_true = T_pred[..., :3, 3], T_true[..., :3, 3]
    moving = t_true.norm(dim=-1) > MOVING_M
    cosine = F.cosine_similarity(t_pred, t_true, dim=-1)
    ratio = t_pred.norm(dim=-1) / t_true.norm(dim=-1).clamp_min(MOVING_M)
    # atan2(sin, cos) in float64: acos of (trace − 1) / 2 cannot tell angles below ~0.02° from 0 in
    # float32 (the order of per-frame errors) and reads a float32 rotation's non-orthogonality as
    # one in float64; the antisymmetric part gives the sine without either problem.
    r = T_pred[..., :3, :3].double().transpose(-1, -2) @ T_true[..., :3, :3].double()
    axis = torch.stack(
        [r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1
    )
    cos = (r.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    angle = torch.rad2deg(torch.atan2(axis.norm(dim=-1) / 2, cos)).float()
    tp, tt = t_pred.double(), t_true.double()  # atan2(|a × b|, a · b): exact near 0°, unlike acos
    direction = torch.rad2deg(torch.atan2(torch.linalg.cross(tp, tt).norm(dim=-1), (tp * tt).sum(-1))).float()
    return cosine, ratio, angle, direction, moving


def motion_agreement(T_pred: torch.Tensor, T_true: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """:func:`motion_errors`' four measures over the moving pairs only (1-D tensors)."""
    *measures, moving = motion_errors(T_pred, T_true)
    return tuple(m[moving] for m in measures)


def motion_statistics(T_pred: torch.Tensor, T_true: torch.Tensor) -> dict[str, float]:
    """What the trainer logs of the predicted motion where the batch carries the true one: the
    mean translation cosine and the median length ratio over the moving pairs (empty: none moves).

    Args:
        T_pred: (B, N, 4, 4) predicted ``T_ctx_tgt`` of every context.
        T_true: (B, N, 4, 4) the batch's ``T_ctx_tgt_gt``.
    """
    cosine, ratio, _, _ = motion_agreement(T_pred.detach().float(), T_true.float())
    if not cosine.numel():
        return {}
    return {"pose_translation_cos": float(cosine.mean()), "pose_translation_ratio": float(ratio.median())}

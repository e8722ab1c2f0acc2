"""The DepthFormer training objective (paper §3.4, eq. 8; ManyDepth teacher–student).

``L = λ_H L_H + λ_C L_C + Σ_{i=1..4} 2^{−i} L_{M_i} + L_teacher``, each ``L_x = L_p + λ_s L_s``
for the depth ``x``:

* ``L_H``: the high-response depth ``D̂_H`` (h×w), its photometric term also masked where the
  cost-volume confidence ``c_p < λ_min``;
* ``L_C``: the context-adjusted depth ``D̂_C`` (h×w);
* ``L_{M_i}``: the multi-frame decoder's scales. We read ``i = 1`` as the **finest** (full
  resolution, weight 1/2) and ``i = 4`` as ``1/8`` resolution (weight 1/16): the paper gives no
  order, and weighting the evaluated full-resolution output highest is the natural reading;
* ``L_teacher = Σ_i 2^{−i} (L_p + λ_s L_s)`` over the single-frame teacher's scales (same order);
  it uses the same predicted poses and is never teacher-masked.

Every depth is bilinearly upsampled to the image size for the photometric term; smoothness is
taken at the depth's own resolution. All photometric terms use the per-pixel minimum over the
contexts, auto-masking and out-of-view masking (:mod:`depthformer.losses.photometric`).

Teacher–student (ManyDepth): at pixels where matching is unreliable
(:func:`~depthformer.losses.teacher.unreliable_matching_mask`) the multi-frame network's decoded
depths drop the photometric term and get ``|D − T.detach()|`` instead. As in ManyDepth, this L1
term is added **once per decoded scale, with that scale's weight**, and each scale is pulled
towards the teacher depth of its own resolution, both upsampled to H×W. ``D̂_H`` and ``D̂_C``
are not teacher-masked (our reading of the paper's "multi-frame outputs"; docs/design.md:
losses): they are the matcher's own supervision, and masking them where ``D̂_H`` disagrees with
the teacher would remove the matcher's training signal exactly where it is still wrong; an L1
term in metres on them would also dwarf the photometric terms (``D̂_H`` spans 0.1–100 m). The L1
term is averaged over all pixels, as ManyDepth does (``consistency_mean="image"``), so an
unreliable pixel weighs what its photometric term would have; averaged over the unreliable
pixels only (``"mask"``), its constant total weight, in metres, dominates the loss when few
pixels are unreliable. ManyDepth drops auto-masking for its multi-frame network; by default we
keep it on every output (standard practice for ``L_p``), and ``automask_multi=False`` is
ManyDepth's choice.

Optional, ours (``volume_hints > 0``; not the paper's): depth hints (Watson et al. 2019) from
the matcher's detached ``D̂_C`` for the decoded depths, ``λ_hint Σ_i 2^{−i} mean(|ln D_i − ln
D̂_C| · m_i)``, ``m_i`` the pixels where ``D̂_C`` warps with a lower photometric error than
``D_i`` and the two project ``hint_min_shift`` pixels apart or more in the matching context, in
the matchable cells (:mod:`depthformer.losses.hints`).

Optional, ours (``volume_teacher > 0``; not the paper's): hints for the matcher from the
single-frame teacher, the other way round. The cost volume's cross-entropy at the detached
teacher depth's two neighbouring bins (:func:`~depthformer.losses.supervised.volume_cross_entropy`,
the teacher's ``ln d`` averaged over each grid cell and clipped to the bins), on the matchable
cells where the teacher warps with a lower photometric error than ``D̂_C`` on at least half the
cell's pixels. No ground truth: the teacher learns from the photometric loss alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F

from depthformer.data.batch import FrameBatch
from depthformer.losses.hints import hint_error_map, hint_loss, hint_mask
from depthformer.losses.photometric import identity_reprojection_error, reprojection_losses, upsample_depth
from depthformer.losses.smoothness import edge_aware_smoothness
from depthformer.losses.supervised import log_depth_on_grid, volume_cross_entropy
from depthformer.losses.teacher import CONSISTENCY_MEANS, l1_to_teacher, unreliable_matching_mask
from depthformer.losses.volume import expected_photometric_error, photometric_volume
from depthformer.models.outputs import DepthFormerOutput


@dataclass(frozen=True)
class LossWeights:
    """Weights and switches of the objective; defaults are the paper's KITTI setting.

    Attributes:
        ssim_alpha: ``α`` of the photometric error.
        smoothness: ``λ_s``.
        high_response: ``λ_H``.
        context: ``λ_C``.
        teacher: weight of ``L_teacher`` (1 in the paper).
        automask: Monodepth2 auto-masking.
        teacher_ratio: disagreement factor between ``D̂_H`` and the teacher above which matching
            is unreliable.
        confidence_threshold: ``λ_min``; ``D̂_H``'s photometric term ignores pixels below it.
        use_teacher_mask: apply the ``teacher_ratio`` test (ManyDepth's motion masking). When
            False, only pixels without candidates and matching-augmented samples fall back to
            the teacher.
        teacher_mask_confident_only: apply the ratio test only where the matcher is confident
            (``c ≥ λ_min``), where a disagreement means matching is confidently wrong (moving
            objects, ManyDepth's intent); unconfident pixels stay photometric. From scratch the
            plain test sends most pixels to the teacher for a long time.
        consistency_mean: how the L1-to-teacher term is averaged
            (:func:`~depthformer.losses.teacher.l1_to_teacher`): ``"image"`` (ManyDepth) over all
            pixels, ``"mask"`` over the unreliable pixels only.
        automask_multi: auto-mask the multi-frame decoded depths as well (True, our reading of
            the paper); ManyDepth auto-masks only its single-frame teacher.
        volume_hints: ``λ_hint`` of the depth hints from ``D̂_C`` (module docstring; 0: off,
            the paper).
        hint_min_shift: image pixels by which ``D̂_C`` and a decoded depth must project apart
            in the matching context for the photometric comparison to pick one.
        volume_photometric: ``λ_V`` of the cost volume's expected photometric error
            (:mod:`depthformer.losses.volume`; ours, on by default; 0: the paper's literal
            objective).
        volume_teacher: ``λ_T`` of the teacher's hints for the cost volume (module docstring;
            ours; 0: off).
    """

    ssim_alpha: float = 0.85
    smoothness: float = 1e-4
    high_response: float = 0.5
    context: float = 0.5
    teacher: float = 1.0
    automask: bool = True
    teacher_ratio: float = 2.0
    confidence_threshold: float = 0.1
    use_teacher_mask: bool = True
    teacher_mask_confident_only: bool = False
    consistency_mean: str = "image"
    automask_multi: bool = True
    volume_hints: float = 0.0
    hint_min_shift: float = 1.0
    volume_photometric: float = 1.0
    volume_teacher: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.ssim_alpha <= 1.0:
            raise ValueError(f"ssim_alpha: expected a value in [0, 1], got {self.ssim_alpha}")
        if self.volume_hints < 0.0 or self.hint_min_shift < 0.0:
            raise ValueError(
                f"volume_hints, hint_min_shift: expected values >= 0, got {self.volume_hints}, {self.hint_min_shift}"
            )
        if self.volume_photometric < 0.0 or self.volume_teacher < 0.0:
            raise ValueError(
                f"volume_photometric, volume_teacher: expected weights >= 0, got {self.volume_photometric}, "
                f"{self.volume_teacher}"
            )
        if self.consistency_mean not in CONSISTENCY_MEANS:
            raise ValueError(f"consistency_mean: expected one of {CONSISTENCY_MEANS}, got {self.consistency_mean!r}")
        if self.teacher_ratio <= 1.0:
            raise ValueError(f"teacher_ratio: expected a factor > 1, got {self.teacher_ratio}")


@dataclass
class LossTerms:
    """Every term of the objective as a scalar tensor (for backward and logging).

    ``total = high_response_weight·high_response + context_weight·context
    + Σ_i 2^{−i} multi_scale[i] + teacher_weight·teacher + consistency`` with the weights of
    :class:`LossWeights`.

    Attributes:
        total: the loss to minimise.
        high_response: ``L_H = L_p + λ_s L_s`` of ``D̂_H`` (unweighted, without its L1 term).
        context: ``L_C`` of ``D̂_C`` (unweighted, without its L1 term).
        multi_scale: ``L_{M_i}`` per decoded scale, finest first (unweighted, without L1 terms).
        teacher: ``L_teacher = Σ_i 2^{−i} (L_p + λ_s L_s)`` over the teacher's scales.
        consistency: the L1-to-teacher terms of all multi-frame outputs, already weighted
            (``λ_H``, ``λ_C``, ``2^{−i}``), added to ``total`` as is.
        smoothness: the weighted contribution of all ``λ_s L_s`` terms to ``total`` (contained in
            the terms above; logged, not added again).
        automasked_fraction: fraction of pixels auto-masked for the finest multi-frame depth
            (0 without ``automask_multi``).
        teacher_automasked_fraction: the same for the finest teacher depth.
        unreliable_fraction: fraction of pixels where matching is unreliable.
        confident_fraction: fraction of h×w pixels with confidence ≥ ``λ_min``.
        volume_hints: ``Σ_i 2^{−i}`` of the hint terms (unweighted by ``λ_hint``; 0 when off).
        hint_fraction: fraction of pixels the finest decoded depth is hinted at (0 when off).
        volume_photometric: the cost volume's expected excess photometric error (unweighted;
            None when its weight is 0).
        volume_teacher: the volume's cross-entropy at the teacher's bins (unweighted; None when
            its weight is 0).
        volume_teacher_fraction: fraction of h×w cells that carry it (None when off).
    """

    total: torch.Tensor
    high_response: torch.Tensor
    context: torch.Tensor
    multi_scale: list[torch.Tensor]
    teacher: torch.Tensor
    consistency: torch.Tensor
    smoothness: torch.Tensor
    automasked_fraction: torch.Tensor
    teacher_automasked_fraction: torch.Tensor
    unreliable_fraction: torch.Tensor
    confident_fraction: torch.Tensor
    volume_hints: torch.Tensor
    hint_fraction: torch.Tensor
    volume_photometric: torch.Tensor | None = None
    volume_teacher: torch.Tensor | None = None
    volume_teacher_fraction: torch.Tensor | None = None

    def as_floats(self) -> dict[str, float]:
        """Every term as a Python float, keyed ``"total"``, ``"multi_scale/0"`` (finest), …"""
        values = {
            "total": self.total,
            "high_response": self.high_response,
            "context": self.context,
            "teacher": self.teacher,
            "consistency": self.consistency,
            "smoothness": self.smoothness,
            "automasked_fraction": self.automasked_fraction,
            "teacher_automasked_fraction": self.teacher_automasked_fraction,
            "unreliable_fraction": self.unreliable_fraction,
            "confident_fraction": self.confident_fraction,
            "volume_hints": self.volume_hints,
            "hint_fraction": self.hint_fraction,
        }
        values.update({f"multi_scale/{i}": term for i, term in enumerate(self.multi_scale)})
        optional = {
            "volume_photometric": self.volume_photometric,
            "volume_teacher": self.volume_teacher,
            "volume_teacher_fraction": self.volume_teacher_fraction,
        }
        values.update({name: value for name, value in optional.items() if value is not None})
        return {name: float(value.detach()) for name, value in values.items()}


def scale_weights(num_scales: int) -> list[float]:
    """``[2^{−1}, …, 2^{−S}]``: the weights of the decoded scales, finest first."""
    return [2.0 ** -(i + 1) for i in range(num_scales)]


@dataclass
class _Views:
    """The images, cameras and poses every depth is warped with (full resolution H×W)."""

    target_photo: torch.Tensor  # (B, 3, H, W)
    contexts_photo: torch.Tensor  # (B, N, 3, H, W)
    K: torch.Tensor  # (B, 3, 3)
    T_ctx_tgt: torch.Tensor  # (B, N, 4, 4)
    identity_error: torch.Tensor | None  # (B, N, H, W), or None without auto-masking


@dataclass
class _DepthTerm:
    photometric: torch.Tensor
    smoothness: torch.Tensor
    consistency: torch.Tensor
    automasked_fraction: torch.Tensor
    # (B, 1, H', W') ReprojectionResult.seen_error at the views' size, kept only for the terms
    # whose error a hint term compares (it reuses the map rather than warp again); None otherwise.
    error_map: torch.Tensor | None = None

    def value(self, smoothness_weight: float) -> torch.Tensor:
        """``L_p + λ_s L_s`` (the L1-to-teacher term is accounted separately)."""
        return self.photometric + smoothness_weight * self.smoothness


def _depth_term(
    depth: torch.Tensor,
    views: _Views,
    weights: LossWeights,
    photo_mask: torch.Tensor | None = None,
    teacher_depth: torch.Tensor | None = None,
    teacher_mask: torch.Tensor | None = None,
    keep_error: bool = False,
) -> _DepthTerm:
    """Photometric, smoothness and (optional) L1-to-teacher terms of one depth map.

    Args:
        depth: (B, 1, h, w) z-depth in metres, target view.
        views: images, intrinsics and poses at H×W.
        weights: loss weights.
        photo_mask: (B, 1, H, W) bool, extra restriction of the photometric term.
        teacher_depth: (B, 1, H, W) detached teacher depth for the L1 term, or None.
        teacher_mask: (B, 1, H, W) bool, pixels that get the L1 term.
        keep_error: keep the per-pixel error map for the hint terms, which compare it.
    """
    result = reprojection_losses(
        views.target_photo, views.contexts_photo, depth, views.K, views.T_ctx_tgt,
        automask=weights.automask, alpha=weights.ssim_alpha, identity_error=views.identity_error,
    )
    photometric = result.masked_mean(photo_mask)
    smoothness = edge_aware_smoothness(depth, views.target_photo)
    if teacher_depth is None or teacher_mask is None:
        consistency = torch.zeros((), dtype=depth.dtype, device=depth.device)
    else:
        consistency = l1_to_teacher(depth, teacher_depth, teacher_mask, weights.consistency_mean)
    error_map = result.seen_error() if keep_error else None
    return _DepthTerm(photometric, smoothness, consistency, result.automasked.float().mean(), error_map)


def _teacher_for(
    depth: torch.Tensor, teacher_depths: list[torch.Tensor], size: tuple[int, int]
) -> torch.Tensor:
    """The detached teacher depth of ``depth``'s resolution (finest if none matches), at ``size``."""
    matches = [t for t in teacher_depths if t.shape[-2:] == depth.shape[-2:]]
    teacher = matches[0] if matches else teacher_depths[0]
    return upsample_depth(teacher.detach(), size)


def _check_output(output: DepthFormerOutput, batch: FrameBatch) -> None:
    if len(output.depths) != len(output.teacher_depths):
        raise ValueError(
            f"output: {len(output.depths)} multi-frame scales but {len(output.teacher_depths)} teacher scales"
        )
    N = batch.contexts_photo.shape[1]
    if output.T_ctx_tgt.shape != (batch.batch_size, N, 4, 4):
        raise ValueError(
            f"output.T_ctx_tgt: expected shape ({batch.batch_size}, {N}, 4, 4) for contexts "
            f"{batch.context_offsets}, got {tuple(output.T_ctx_tgt.shape)}"
        )


def _matching_masks(
    output: DepthFormerOutput, batch: FrameBatch, weights: LossWeights, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Masks, all bool: unreliable (B,1,H,W) for the teacher–student term; matchable (B,1,H,W):
    pixels whose matching means something (a valid candidate, not a matching-augmented
    sample); confident (B,1,H,W) and its h×w original (B,1,h,w)."""
    matching_valid = output.cost_volume.valid.any(dim=1, keepdim=True)  # (B, 1, h, w)
    confident_low = output.confidence.detach() >= weights.confidence_threshold
    ratio = weights.teacher_ratio if weights.use_teacher_mask else math.inf
    unreliable = unreliable_matching_mask(
        output.high_response_depth, upsample_depth(output.teacher_depths[0], size).detach(),
        matching_valid, batch.matching_augmented, ratio,
        tested=confident_low if weights.teacher_mask_confident_only else None,
    )
    augmented = batch.matching_augmented.to(matching_valid.device)[:, None, None, None]
    matchable_low = matching_valid & ~augmented
    matchable = F.interpolate(matchable_low.float(), size=size, mode="nearest") > 0.5
    confident = F.interpolate(confident_low.float(), size=size, mode="nearest") > 0.5
    return unreliable, matchable, confident & matchable, confident_low


def compute_objective(
    output: DepthFormerOutput,
    batch: FrameBatch,
    weights: LossWeights = LossWeights(),
    generator: torch.Generator | None = None,
) -> LossTerms:
    """The full training loss of one batch.

    Args:
        output: the network outputs (depths in metres, ``T_ctx_tgt`` (B, N, 4, 4) per context).
        batch: the batch; the loss uses ``target_photo`` (B, 3, H, W), ``contexts_photo``
            (B, N, 3, H, W), ``K`` (B, 3, 3) at H×W and ``matching_augmented`` (B,).
        weights: loss weights and switches.
        generator: random generator of the auto-masking tie-break noise (torch's default if None).

    Returns:
        :class:`LossTerms`.
    """
    _check_output(output, batch)
    size = tuple(batch.target_photo.shape[-2:])
    identity = None
    if weights.automask:
        identity = identity_reprojection_error(
            batch.target_photo, batch.contexts_photo, weights.ssim_alpha, generator=generator
        )
    views = _Views(batch.target_photo, batch.contexts_photo, batch.K, output.T_ctx_tgt, identity)

    unreliable, matchable, confident, confident_low = _matching_masks(output, batch, weights, size)
    reliable = ~unreliable

    student_weights = weights if weights.automask_multi else replace(weights, automask=False)

    def student(depth: torch.Tensor) -> _DepthTerm:
        teacher = _teacher_for(depth, output.teacher_depths, size)
        return _depth_term(depth, views, student_weights, reliable, teacher, unreliable, weights.volume_hints > 0)

    # D̂_H and D̂_C are the matcher's own outputs: they learn from the photometric loss wherever
    # matching is confident (D̂_H) or possible at all (D̂_C: a valid candidate, and not a
    # matching-augmented sample, whose cost volume is meaningless by construction). Teacher-masking them would starve the
    # matcher, since at initialisation D̂_H disagrees with the teacher nearly everywhere.
    high = _depth_term(output.high_response_depth, views, weights, confident)
    hinted = weights.volume_hints > 0 or weights.volume_teacher > 0
    ctx = _depth_term(output.context_depth, views, weights, matchable, keep_error=hinted)
    multi = [student(depth) for depth in output.depths]
    teach = [
        _depth_term(depth, views, weights, keep_error=i == 0 and weights.volume_teacher > 0)
        for i, depth in enumerate(output.teacher_depths)
    ]
    terms = _combine(high, ctx, multi, teach, weights, unreliable.float().mean(), confident_low.float().mean())
    if weights.volume_photometric > 0:
        volume = _volume_photometric_term(output, batch, weights, identity)
        terms = replace(terms, total=terms.total + weights.volume_photometric * volume, volume_photometric=volume)
    if weights.volume_teacher > 0:
        volume, fraction = _volume_teacher_term(output, batch, weights, ctx, teach[0])
        terms = replace(terms, total=terms.total + weights.volume_teacher * volume, volume_teacher=volume,
                        volume_teacher_fraction=fraction)  # fmt: skip
    if weights.volume_hints > 0:
        hints, fraction = _hint_terms(output, batch, weights, matchable, ctx, multi)
        terms = replace(terms, total=terms.total + weights.volume_hints * hints, volume_hints=hints,
                        hint_fraction=fraction)  # fmt: skip
    return terms


def _kept_error_map(term: _DepthTerm | None, size: tuple[int, int]) -> torch.Tensor | None:
    """``term``'s error map if it kept one at the image size ``size``, else None."""
    usable = term is not None and term.error_map is not None and tuple(term.error_map.shape[-2:]) == size
    return term.error_map if usable else None


def _error_map(
    term: _DepthTerm | None, depth: torch.Tensor, output: DepthFormerOutput, batch: FrameBatch, alpha: float
) -> torch.Tensor:
    """(B, 1, H, W) detached per-pixel reprojection error of ``depth``: ``term``'s kept map, else
    warped here (:func:`~depthformer.losses.hints.hint_error_map`)."""
    size = tuple(batch.target_photo.shape[-2:])
    kept = _kept_error_map(term, size)
    if kept is not None:
        return kept
    full = upsample_depth(depth.detach(), size)
    return hint_error_map(batch.target_photo, batch.contexts_photo, full, batch.K, output.T_ctx_tgt, alpha)


def _hint_terms(
    output: DepthFormerOutput,
    batch: FrameBatch,
    weights: LossWeights,
    matchable: torch.Tensor,
    ctx: _DepthTerm | None = None,
    multi: list[_DepthTerm] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``Σ_i 2^{−i}`` hint loss of the decoded scales towards the detached ``D̂_C`` at H×W, and
    the fraction of pixels the finest scale is hinted at (:mod:`depthformer.losses.hints`).

    ``ctx`` and ``multi``, the photometric terms of ``D̂_C`` and of the decoded depths, lend their
    per-pixel error maps at H×W, so the comparison warps nothing again; without them the maps are
    computed here.
    """
    size = tuple(batch.target_photo.shape[-2:])
    hint = upsample_depth(output.context_depth.detach(), size)
    args = (batch.target_photo, batch.contexts_photo)
    error = _error_map(ctx, output.context_depth, output, batch, weights.ssim_alpha)
    match_index = batch.context_index(output.matching_offset)
    total = torch.zeros((), dtype=hint.dtype, device=hint.device)
    fraction = torch.zeros_like(total)
    for i, (w, depth) in enumerate(zip(scale_weights(len(output.depths)), output.depths)):
        mask = matchable & hint_mask(
            *args, depth, hint, batch.K, output.T_ctx_tgt, match_index, weights.hint_min_shift,
            weights.ssim_alpha, hint_error=error, own_error=_kept_error_map(multi[i], size) if multi else None,
        )  # fmt: skip
        total = total + w * hint_loss(depth, hint, mask)
        if i == 0:
            fraction = mask.float().mean()
    return total, fraction


def _volume_teacher_term(
    output: DepthFormerOutput, batch: FrameBatch, weights: LossWeights, ctx: _DepthTerm, teacher_term: _DepthTerm
) -> tuple[torch.Tensor, torch.Tensor]:
    """The cost volume's cross-entropy at the detached teacher depth's bins, on the matchable
    cells where the teacher warps better than ``D̂_C`` (module docstring), and the fraction of
    h×w cells that carry it. The error maps of ``ctx`` (``D̂_C``) and ``teacher_term`` (the
    finest teacher depth) are reused when they have them."""
    attention, valid = output.cost_volume.attention, output.cost_volume.valid  # (B, D, h, w)
    h, w = attention.shape[-2:]
    size = tuple(batch.target_photo.shape[-2:])
    teacher = upsample_depth(output.teacher_depths[0].detach(), size)  # (B, 1, H, W)
    log_bins = output.depth_bins.detach().float().log()  # (B, D)
    target, _ = log_depth_on_grid(teacher.float(), (h, w))  # every teacher depth is positive
    target = torch.maximum(torch.minimum(target, log_bins[:, -1:, None, None]), log_bins[:, :1, None, None])
    ctx_error = _error_map(ctx, output.context_depth, output, batch, weights.ssim_alpha)
    teacher_error = _error_map(teacher_term, teacher, output, batch, weights.ssim_alpha)
    better = F.avg_pool2d((teacher_error < ctx_error).float(), (size[0] // h, size[1] // w)) >= 0.5
    augmented = batch.matching_augmented.to(valid.device)[:, None, None, None]
    keep = better & valid.any(dim=1, keepdim=True) & ~augmented  # (B, 1, h, w)
    loss = volume_cross_entropy(attention.float(), valid, log_bins, target, keep)
    return loss, keep.float().mean()


def _volume_photometric_term(
    output: DepthFormerOutput, batch: FrameBatch, weights: LossWeights, identity: torch.Tensor | None
) -> torch.Tensor:
    """:func:`~depthformer.losses.volume.expected_photometric_error` of the cost volume on the
    cells that are not matching-augmented, auto-masked with ``identity`` ((B, N, H, W), or None
    without auto-masking)."""
    attention, valid = output.cost_volume.attention, output.cost_volume.valid  # (B, D, h, w)
    grid = tuple(attention.shape[-2:])
    error = photometric_volume(
        batch.target_photo, batch.contexts_photo, batch.K, output.T_ctx_tgt.detach(), output.depth_bins.detach(),
        grid, weights.ssim_alpha,
    )  # fmt: skip
    keep = ~batch.matching_augmented.to(valid.device)[:, None, None, None]
    still = None
    if identity is not None and weights.automask:
        still = F.adaptive_avg_pool2d(identity.min(dim=1, keepdim=True).values, grid)  # (B, 1, h, w)
    return expected_photometric_error(attention, error, valid, keep, still)


def _combine(
    high: _DepthTerm,
    ctx: _DepthTerm,
    multi: list[_DepthTerm],
    teach: list[_DepthTerm],
    weights: LossWeights,
    unreliable_fraction: torch.Tensor,
    confident_fraction: torch.Tensor,
) -> LossTerms:
    """Weighted sum ``λ_H L_H + λ_C L_C + Σ 2^{−i} L_{M_i} + L_teacher`` (+ the L1 terms)."""
    lam_s = weights.smoothness
    w_scale = scale_weights(len(multi))
    teacher = sum(w * t.value(lam_s) for w, t in zip(w_scale, teach))
    consistency = (
        weights.high_response * high.consistency
        + weights.context * ctx.consistency
        + sum(w * m.consistency for w, m in zip(w_scale, multi))
    )
    total = (
        weights.high_response * high.value(lam_s)
        + weights.context * ctx.value(lam_s)
        + sum(w * m.value(lam_s) for w, m in zip(w_scale, multi))
        + weights.teacher * teacher
        + consistency
    )
    smoothness = lam_s * (
        weights.high_response * high.smoothness
        + weights.context * ctx.smoothness
        + sum(w * m.smoothness for w, m in zip(w_scale, multi))
        + weights.teacher * sum(w * t.smoothness for w, t in zip(w_scale, teach))
    )
    return LossTerms(
        total=total,
        high_response=high.value(lam_s),
        context=ctx.value(lam_s),
        multi_scale=[m.value(lam_s) for m in multi],
        teacher=teacher,
        consistency=consistency,
        smoothness=smoothness,
        automasked_fraction=multi[0].automasked_fraction,
        teacher_automasked_fraction=teach[0].automasked_fraction,
        unreliable_fraction=unreliable_fraction,
        confident_fraction=confident_fraction,
        volume_hints=torch.zeros_like(total),
        hint_fraction=torch.zeros_like(total),
    )

"""Tests of the full training objective (paper §3.4, eq. 8) on a fabricated network output."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
import torch.nn.functional as F

from depthformer.data.batch import FrameBatch
from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.losses.objective import LossTerms, LossWeights, compute_objective, scale_weights
from depthformer.losses.photometric import identity_reprojection_error, reprojection_losses
from depthformer.losses.smoothness import edge_aware_smoothness
from depthformer.models.outputs import CostVolumeOutput, DepthFormerOutput

B, H, W, D = 2, 64, 192, 8
h, w = H // 4, W // 4


@pytest.fixture(scope="module")
def batch() -> FrameBatch:
    """Targets 2 and 3 of a synthetic drive with contexts t−1, t+1 and their exact poses."""
    seq = generate_sequence(1, SyntheticSceneSpec(height=H, width=W, num_frames=5, static_frames=0))
    images = torch.from_numpy(seq.images).permute(0, 3, 1, 2).float() / 255.0
    targets = (2, 3)
    return FrameBatch(
        target=images[list(targets)],
        contexts=torch.stack([images[[t - 1, t + 1]] for t in targets]),
        target_photo=images[list(targets)],
        contexts_photo=torch.stack([images[[t - 1, t + 1]] for t in targets]),
        K=torch.from_numpy(seq.K).float().expand(B, 3, 3).contiguous(),
        context_offsets=(-1, 1),
        matching_augmented=torch.zeros(B, dtype=torch.bool),
        T_ctx_tgt_gt=torch.stack(
            [torch.stack([torch.from_numpy(seq.T_ctx_tgt(t + o, t)).float() for o in (-1, 1)])
             for t in targets]
        ),
    )


def _leaf_depth(g: torch.Generator, size: tuple[int, int]) -> torch.Tensor:
    return (4.0 + 8.0 * torch.rand(B, 1, *size, generator=g)).requires_grad_()


def _output(batch: FrameBatch, seed: int = 0) -> DepthFormerOutput:
    """Random depths (leaves with requires_grad) and noisy ground-truth poses."""
    g = torch.Generator().manual_seed(seed)
    sizes = [(H >> s, W >> s) for s in range(4)]
    teacher = [_leaf_depth(g, size) for size in sizes]
    # D̂_H agrees with the teacher (within ×2) on the left half and disagrees on the right.
    high = teacher[2].detach() * (0.8 + 0.4 * torch.rand(B, 1, h, w, generator=g))
    high[..., w // 2:] *= 3.0
    valid = torch.rand(B, D, h, w, generator=g) > 0.2
    valid[:, :, :2] = False  # top rows: no valid candidate
    poses = batch.T_ctx_tgt_gt.clone()
    poses[..., :3, 3] += 0.02 * torch.randn(B, 2, 3, generator=g)
    return DepthFormerOutput(
        depths=[_leaf_depth(g, size) for size in sizes],
        teacher_depths=teacher,
        high_response_depth=high.requires_grad_(),
        context_depth=_leaf_depth(g, (h, w)),
        confidence=torch.rand(B, 1, h, w, generator=g),
        cost_volume=CostVolumeOutput(
            attention=torch.rand(B, D, h, w, generator=g),
            logits=torch.randn(B, D, h, w, generator=g),
            valid=valid,
            tokens=torch.randn(B, 16, h, w, generator=g),
        ),
        depth_bins=torch.linspace(1.0, 50.0, D).expand(B, D),
        T_ctx_tgt=poses.requires_grad_(),
    )


def _all_terms(terms: LossTerms) -> list[torch.Tensor]:
    return [terms.total, terms.high_response, terms.context, *terms.multi_scale, terms.teacher,
            terms.consistency, terms.smoothness]


def test_terms_are_finite_and_total_is_the_weighted_sum(batch: FrameBatch) -> None:
    weights = LossWeights()
    terms = compute_objective(_output(batch), batch, weights)
    assert all(t.dim() == 0 and torch.isfinite(t) for t in _all_terms(terms))
    assert len(terms.multi_scale) == 4
    assert terms.consistency > 0  # the right half and the top rows are unreliable
    assert 0.3 < terms.unreliable_fraction < 0.9
    expected = (
        0.5 * terms.high_response
        + 0.5 * terms.context
        + sum(2.0 ** -(i + 1) * term for i, term in enumerate(terms.multi_scale))
        + 1.0 * terms.teacher
        + terms.consistency
        + 1.0 * terms.volume_photometric  # ours, on by default (losses.volume)
    )
    assert torch.allclose(terms.total, expected)
    assert scale_weights(4) == [0.5, 0.25, 0.125, 0.0625]
    paper = compute_objective(_output(batch), batch, LossWeights(volume_photometric=0.0))
    assert paper.volume_photometric is None and "volume_photometric" not in paper.as_floats()


def test_teacher_term_recomputed_from_the_parts(batch: FrameBatch) -> None:
    output = _output(batch)
    terms = compute_objective(output, batch, LossWeights(), generator=torch.Generator().manual_seed(5))
    identity = identity_reprojection_error(
        batch.target_photo, batch.contexts_photo, generator=torch.Generator().manual_seed(5)
    )
    expected = 0.0
    for i, depth in enumerate(output.teacher_depths):
        result = reprojection_losses(
            batch.target_photo, batch.contexts_photo, depth, batch.K, output.T_ctx_tgt,
            identity_error=identity,
        )
        expected = expected + 2.0 ** -(i + 1) * (
            result.masked_mean() + 1e-4 * edge_aware_smoothness(depth, batch.target_photo)
        )
    assert torch.allclose(terms.teacher, expected)


def test_gradients_reach_every_depth_and_the_poses(batch: FrameBatch) -> None:
    output = _output(batch)
    compute_objective(output, batch).total.backward()
    tensors = {
        **{f"depths[{i}]": d for i, d in enumerate(output.depths)},
        **{f"teacher_depths[{i}]": d for i, d in enumerate(output.teacher_depths)},
        "high_response_depth": output.high_response_depth,
        "context_depth": output.context_depth,
        "T_ctx_tgt": output.T_ctx_tgt,
    }
    for name, tensor in tensors.items():
        assert tensor.grad is not None, name
        assert torch.isfinite(tensor.grad).all() and tensor.grad.abs().sum() > 0, name
    assert output.T_ctx_tgt.grad[:, 1].abs().sum() > 0  # every context's pose


def test_matching_augmented_samples_train_only_towards_the_teacher(batch: FrameBatch) -> None:
    augmented = replace(batch, matching_augmented=torch.ones(B, dtype=torch.bool))
    output = _output(batch)
    terms = compute_objective(output, augmented)
    assert terms.unreliable_fraction == 1
    for depth, term in zip(output.depths, terms.multi_scale):
        # no photometric term left: only the smoothness part
        assert torch.allclose(term, 1e-4 * edge_aware_smoothness(depth, batch.target_photo))
    assert terms.consistency > 0
    # the teacher itself is still trained photometrically
    assert terms.teacher > 1e-2


def test_low_confidence_removes_the_high_response_photometric_term(batch: FrameBatch) -> None:
    output = replace(_output(batch), confidence=torch.zeros(B, 1, h, w))
    terms = compute_objective(output, batch)
    smooth = 1e-4 * edge_aware_smoothness(output.high_response_depth, batch.target_photo)
    assert terms.confident_fraction == 0
    assert torch.allclose(terms.high_response, smooth)
    assert terms.context > 10 * smooth  # D̂_C is not confidence-masked


def test_switches_change_the_masks(batch: FrameBatch) -> None:
    output = _output(batch)
    default = compute_objective(output, batch)
    no_ratio = compute_objective(output, batch, LossWeights(use_teacher_mask=False))
    assert no_ratio.unreliable_fraction < default.unreliable_fraction  # only the top rows remain
    assert math.isclose(no_ratio.unreliable_fraction.item(), 2 / h, rel_tol=1e-6)
    only_confident = LossWeights(teacher_mask_confident_only=True)
    none_confident = replace(output, confidence=torch.zeros(B, 1, h, w))
    all_confident = replace(output, confidence=torch.ones(B, 1, h, w))
    assert compute_objective(none_confident, batch, only_confident).unreliable_fraction == pytest.approx(2 / h)
    assert compute_objective(all_confident, batch, only_confident).unreliable_fraction == pytest.approx(
        default.unreliable_fraction.item())
    no_automask = compute_objective(output, batch, LossWeights(automask=False))
    assert no_automask.automasked_fraction == 0 and default.automasked_fraction > 0
    assert no_automask.teacher_automasked_fraction == 0 < default.teacher_automasked_fraction
    seeded = {"generator": torch.Generator().manual_seed(3)}  # the same tie-break noise twice
    both = compute_objective(output, batch, **seeded)
    seeded = {"generator": torch.Generator().manual_seed(3)}
    teacher_only = compute_objective(output, batch, LossWeights(automask_multi=False), **seeded)  # ManyDepth's
    assert teacher_only.automasked_fraction == 0 < both.automasked_fraction
    assert teacher_only.teacher_automasked_fraction == both.teacher_automasked_fraction
    assert torch.equal(teacher_only.teacher, both.teacher)
    assert teacher_only.multi_scale[0] != both.multi_scale[0]


def test_consistency_mean_scales_the_teacher_term_by_the_unreliable_fraction(batch: FrameBatch) -> None:
    output = _output(batch)
    image = compute_objective(output, batch, generator=torch.Generator().manual_seed(3))  # the default: ManyDepth's
    masked = compute_objective(output, batch, LossWeights(consistency_mean="mask"), generator=torch.Generator().manual_seed(3))
    assert torch.allclose(image.consistency, masked.consistency * image.unreliable_fraction, rtol=1e-5)
    assert torch.equal(image.teacher, masked.teacher)
    with pytest.raises(ValueError, match="consistency_mean"):
        LossWeights(consistency_mean="pixels")


def test_as_floats_and_shape_errors(batch: FrameBatch) -> None:
    output = _output(batch)
    logged = compute_objective(output, batch).as_floats()
    expected_keys = {"total", "teacher", "consistency", "multi_scale/0", "multi_scale/3",
                     "unreliable_fraction"}
    assert expected_keys <= set(logged)
    assert all(isinstance(v, float) and math.isfinite(v) for v in logged.values())
    with pytest.raises(ValueError, match="T_ctx_tgt"):
        compute_objective(replace(output, T_ctx_tgt=output.T_ctx_tgt[:, :1]), batch)
    with pytest.raises(ValueError, match="ssim_alpha"):
        LossWeights(ssim_alpha=1.5)




def test_hints_reuse_the_photometric_error_maps_at_full_resolution(batch: FrameBatch, monkeypatch) -> None:
    """The hints take D̂_C's and the decoded depths' per-pixel errors from their photometric
    terms (no warp again) and get what a fresh warp gives."""
    from depthformer.losses import hints, objective

    output = _output(batch)
    fresh_calls = []
    real_map = hints.hint_error_map

    def counted(*args, **kwargs):
        fresh_calls.append(1)
        return real_map(*args, **kwargs)

    monkeypatch.setattr(hints, "hint_error_map", counted)
    monkeypatch.setattr(objective, "hint_error_map", counted)
    weights = LossWeights(volume_hints=1.0, hint_min_shift=0.5)
    reused = compute_objective(output, batch, weights, torch.Generator().manual_seed(0))
    assert fresh_calls == []
    matchable = torch.ones_like(batch.target_photo[:, :1], dtype=torch.bool)
    fresh = objective._hint_terms(output, batch, weights, matchable)  # no terms given: all warped here
    assert len(fresh_calls) == 1 + len(output.depths)
    fresh_calls.clear()
    lent = objective._hint_terms(
        output, batch, weights, matchable,
        objective._depth_term(output.context_depth, _views(batch, output), weights, keep_error=True),
        [objective._depth_term(d, _views(batch, output), weights, keep_error=True) for d in output.depths],
    )  # fmt: skip
    assert fresh_calls == []
    assert torch.allclose(lent[0], fresh[0]) and torch.equal(lent[1], fresh[1])
    # A term keeps a map only when asked (nothing extra on the training path without hints).
    assert objective._depth_term(output.context_depth, _views(batch, output), weights).error_map is None
    assert reused.volume_hints.item() > 0
    # The teacher's hints for the volume reuse D̂_C's and the finest teacher depth's maps too.
    teacher_hints = compute_objective(output, batch, LossWeights(volume_teacher=1.0), torch.Generator().manual_seed(0))
    assert fresh_calls == [] and teacher_hints.volume_teacher.item() > 0
    views, teacher_weights = _views(batch, output), LossWeights(volume_teacher=1.0)
    bare = [objective._depth_term(d, views, teacher_weights) for d in (output.context_depth, output.teacher_depths[0])]
    kept = [objective._depth_term(d, views, teacher_weights, keep_error=True)
            for d in (output.context_depth, output.teacher_depths[0])]  # fmt: skip
    fresh_teacher = objective._volume_teacher_term(output, batch, teacher_weights, *bare)
    assert len(fresh_calls) == 2  # D̂_C and the teacher warped here
    lent_teacher = objective._volume_teacher_term(output, batch, teacher_weights, *kept)
    assert len(fresh_calls) == 2
    assert torch.allclose(fresh_teacher[0], lent_teacher[0]) and torch.equal(fresh_teacher[1], lent_teacher[1])


def _views(batch: FrameBatch, output: DepthFormerOutput):
    from depthformer.losses import objective

    identity = identity_reprojection_error(batch.target_photo, batch.contexts_photo, 0.85, generator=torch.Generator().manual_seed(0))
    return objective._Views(batch.target_photo, batch.contexts_photo, batch.K, output.T_ctx_tgt, identity)


def test_objective_adds_the_weighted_hints_on_matchable_pixels_only(batch: FrameBatch) -> None:
    output = _output(batch)
    def seeded() -> torch.Generator:  # the same auto-masking noise in both
        return torch.Generator().manual_seed(0)

    off = compute_objective(output, batch, LossWeights(), seeded())
    assert off.volume_hints.item() == 0.0 and off.hint_fraction.item() == 0.0
    on = compute_objective(output, batch, LossWeights(volume_hints=0.5, hint_min_shift=0.5), seeded())
    assert torch.allclose(on.total, off.total + 0.5 * on.volume_hints)
    assert on.volume_hints.item() > 0 and 0.0 < on.hint_fraction.item() < 1.0
    assert set(on.as_floats()) >= {"volume_hints", "hint_fraction"}
    # Only the decoded depths learn from it: D̂_C, the hint, is detached.
    (grad_decoded, grad_context) = torch.autograd.grad(
        on.volume_hints, [output.depths[0], output.context_depth], allow_unused=True
    )
    assert grad_decoded.abs().sum() > 0 and grad_context is None
    # A matching-augmented sample's volume says nothing: no hints there.
    augmented = replace(batch, matching_augmented=torch.ones(B, dtype=torch.bool))
    assert compute_objective(output, augmented, LossWeights(volume_hints=1.0)).hint_fraction.item() == 0.0
    with pytest.raises(ValueError, match="volume_hints"):
        LossWeights(volume_hints=-1.0)


def test_volume_photometric_term_reaches_every_valid_bin(batch: FrameBatch) -> None:
    """The cost volume's photometric term (losses.volume, on by default) sends a gradient to
    every valid bin of a kept cell, where D̂_H's loss reaches the 2s + 1 bins of its window;
    none flows into the pose (the plane sweep is detached)."""
    output = _output(batch)
    attention = output.cost_volume.attention.requires_grad_()
    terms = compute_objective(output, batch, LossWeights(high_response=0.0, context=0.0))
    (grad,) = torch.autograd.grad(terms.volume_photometric, attention, retain_graph=True)
    valid = output.cost_volume.valid
    reached = (grad != 0) & valid
    # a cell's best bin has zero excess error; every other valid bin of a kept cell moves
    kept = reached.any(dim=1)
    assert kept.float().mean() > 0.2
    assert (reached.sum(dim=1)[kept] >= valid.sum(dim=1)[kept] - 1).all()
    assert (grad[~valid] == 0).all()
    (pose_grad,) = torch.autograd.grad(terms.volume_photometric, output.T_ctx_tgt, allow_unused=True)
    assert pose_grad is None or (pose_grad == 0).all()


def test_teacher_hints_for_the_volume_reach_the_attention_only(batch: FrameBatch) -> None:
    """``volume_teacher`` adds the volume's cross-entropy at the teacher's bins, weighted; its
    gradient reaches the attention and nothing else (the teacher, ``D̂_C`` and the pose are
    detached)."""
    output = _output(batch)
    attention = output.cost_volume.attention.requires_grad_()

    def seeded() -> torch.Generator:
        return torch.Generator().manual_seed(0)

    off = compute_objective(output, batch, LossWeights(), seeded())
    assert off.volume_teacher is None and "volume_teacher" not in off.as_floats()
    on = compute_objective(output, batch, LossWeights(volume_teacher=0.5), seeded())
    assert torch.allclose(on.total, off.total + 0.5 * on.volume_teacher)
    assert on.volume_teacher.item() > 0 and 0.0 < on.volume_teacher_fraction.item() < 1.0
    assert set(on.as_floats()) >= {"volume_teacher", "volume_teacher_fraction"}
    grads = torch.autograd.grad(
        on.volume_teacher, [attention, output.teacher_depths[0], output.context_depth, output.T_ctx_tgt],
        allow_unused=True,
    )  # fmt: skip
    assert grads[0].abs().sum() > 0
    assert all(g is None or (g == 0).all() for g in grads[1:])
    augmented = replace(batch, matching_augmented=torch.ones(B, dtype=torch.bool))
    assert compute_objective(output, augmented, LossWeights(volume_teacher=1.0)).volume_teacher_fraction.item() == 0.0
    with pytest.raises(ValueError, match="volume_teacher"):
        LossWeights(volume_teacher=-1.0)


def test_teacher_hints_for_the_volume_go_where_the_teacher_warps_better(batch: FrameBatch) -> None:
    """The cells taught are those where the teacher's depth reprojects better than ``D̂_C``: with
    the true depth as the teacher most cells are taught, with it as ``D̂_C`` few; and the loss is
    lower for a volume peaked at the teacher's bin than for one peaked elsewhere."""
    seq = generate_sequence(1, SyntheticSceneSpec(height=H, width=W, num_frames=5, static_frames=0))
    truth = torch.from_numpy(seq.depths[[2, 3]]).float()[:, None]  # (B, 1, H, W)
    output = replace(_output(batch), T_ctx_tgt=batch.T_ctx_tgt_gt.clone())
    wrong = 20.0 * torch.ones(B, 1, h, w)
    weights = LossWeights(volume_teacher=1.0)
    taught = compute_objective(
        replace(output, teacher_depths=[truth, *output.teacher_depths[1:]], context_depth=wrong), batch, weights
    ).volume_teacher_fraction.item()
    untaught = compute_objective(
        replace(output, teacher_depths=[torch.full_like(truth, 20.0), *output.teacher_depths[1:]],
                context_depth=F.avg_pool2d(truth, 4)), batch, weights,
    ).volume_teacher_fraction.item()  # fmt: skip
    assert taught > 0.5 and untaught < 0.2
    bins = output.depth_bins
    at = torch.zeros(B, D, h, w)
    teacher_bin = (torch.tensor(10.0) - bins[0]).abs().argmin()
    at[:, teacher_bin] = 1.0
    far = torch.zeros(B, D, h, w)
    far[:, -1] = 1.0
    flat = torch.full((B, 1, H, W), 10.0)
    teach = [flat, *output.teacher_depths[1:]]
    valid = torch.ones(B, D, h, w, dtype=torch.bool)

    def loss(attention: torch.Tensor) -> float:
        volume = replace(output.cost_volume, attention=(0.9 * attention + 0.1 / D), valid=valid)
        out = replace(output, teacher_depths=teach, context_depth=wrong, cost_volume=volume)
        return compute_objective(out, batch, weights).volume_teacher.item()

    assert loss(at) < loss(far)

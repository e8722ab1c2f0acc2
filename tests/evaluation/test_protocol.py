"""Evaluation presets and flip post-processing against hand-computed values."""

from __future__ import annotations

import pytest
import torch

from depthformer.config import EvalConfig
from depthformer.data.batch import FrameBatch
from depthformer.data.transforms import flip_frames
from depthformer.errors import InputError
from depthformer.evaluation.evaluate import predict_all_outputs
from depthformer.evaluation.protocol import EVAL_PRESETS, blend_flipped, edge_masks, eval_preset
from depthformer.models.outputs import DepthFormerOutput


def test_presets_follow_design_section_4():
    kitti = EvalConfig(min_depth=1e-3, max_depth=80.0, garg_crop=True, median_scaling=True)
    assert EVAL_PRESETS["eigen"] == kitti and EVAL_PRESETS["eigen_benchmark"] == kitti
    assert EVAL_PRESETS["ddad"] == EvalConfig(max_depth=200.0, garg_crop=False)
    assert EVAL_PRESETS["synthetic"] == EvalConfig(max_depth=80.0, garg_crop=False)
    assert eval_preset("ddad", post_process=True).post_process
    with pytest.raises(InputError, match="--split"):
        eval_preset("nyu")


def test_edge_masks_by_hand():
    m_l, m_r = edge_masks(41)  # l = k/40; m_l = 1 − clip(20 (l − 0.05), 0, 1) = 1 − clip(k/2 − 1, 0, 1)
    assert m_l[:5].tolist() == [1.0, 1.0, 1.0, 0.5, 0.0]
    assert float(m_l[4:].abs().sum()) == 0.0
    assert torch.equal(m_r, m_l.flip(0))


def test_blend_by_hand():
    depth = torch.ones(1, 1, 2, 41)  # disparity 1
    flipped = torch.full((1, 1, 2, 41), 1.0 / 3.0)  # disparity 3
    out = 1.0 / blend_flipped(depth, flipped)[0, 0, 0]  # back to disparity
    # columns 0–2: the flipped prediction; 3: ½·3 + ½·2; interior: the mean 2; 37: ½·1 + ½·2; 38–40: the plain one.
    expected = [3.0] * 3 + [2.5] + [2.0] * 33 + [1.5] + [1.0] * 3
    torch.testing.assert_close(out, torch.tensor(expected), rtol=1e-5, atol=1e-5)


def test_blend_flips_the_flipped_prediction_back():
    depth = torch.ones(1, 1, 1, 41)
    ramp = torch.arange(1.0, 42.0).view(1, 1, 1, 41)  # prediction for the mirrored input, still mirrored
    out = blend_flipped(depth, ramp)[0, 0, 0]
    k = 20  # interior: mean of the disparities, the mirrored one read at column W − 1 − k
    assert float(out[k]) == pytest.approx(1.0 / (0.5 * (1.0 + 1.0 / float(ramp[0, 0, 0, 40 - k]))))


def _batch(W: int = 41, cx: float = 12.0) -> FrameBatch:
    image = torch.rand(1, 3, 8, W)
    K = torch.tensor([[[30.0, 0.0, cx], [0.0, 30.0, 4.0], [0.0, 0.0, 1.0]]])
    return FrameBatch(target=image, contexts=image[:, None], target_photo=image, contexts_photo=image[:, None],
                      K=K, context_offsets=(-1,), matching_augmented=torch.zeros(1, dtype=torch.bool))


def test_flip_batch_mirrors_images_and_intrinsics():
    batch = _batch()
    flipped = flip_frames(batch)
    assert torch.equal(flipped.target, batch.target.flip(-1))
    assert torch.equal(flipped.contexts, batch.contexts.flip(-1))
    assert float(flipped.K[0, 0, 2]) == 40.0 - 12.0


class _StubModel(torch.nn.Module):
    """Every output has disparity 1 for the plain input and 3 for the mirrored one (told by K's cx)."""

    def forward(self, batch: FrameBatch, backend=None, compute_baselines=False) -> DepthFormerOutput:
        mirrored = float(batch.K[0, 0, 2]) != 12.0
        W = batch.target.shape[-1]
        d = lambda h: torch.full((1, 1, h, W), 1.0 / 3.0 if mirrored else 1.0)  # noqa: E731
        return DepthFormerOutput(
            depths=[d(8), d(4)], teacher_depths=[d(8)], high_response_depth=d(2), context_depth=d(2),
            confidence=d(2), cost_volume=None, depth_bins=torch.ones(1, 4), T_ctx_tgt=torch.eye(4)[None, None],
            sad_depth=d(2), ssim_depth=d(2),
        )


def test_post_processing_applies_to_every_output():
    depths = predict_all_outputs(_StubModel(), _batch(), post_process=True)
    assert set(depths) == {"decoded_s0", "decoded_s1", "high_response", "context", "sad_argmin", "ssim_argmin", "teacher"}
    for name, depth in depths.items():
        disparity = 1.0 / depth[0, 0]
        torch.testing.assert_close(disparity[:, 0], torch.full_like(disparity[:, 0], 3.0), msg=name)
        torch.testing.assert_close(disparity[:, 20], torch.full_like(disparity[:, 0], 2.0), msg=name)
        torch.testing.assert_close(disparity[:, 40], torch.full_like(disparity[:, 0], 1.0), msg=name)
    plain = predict_all_outputs(_StubModel(), _batch(), post_process=False)
    assert all(float(d.max()) == 1.0 for d in plain.values())

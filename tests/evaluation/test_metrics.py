"""Metrics against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from depthformer.evaluation.metrics import (
    DepthMetrics,
    compute_metrics,
    evaluate_image,
    evaluation_mask,
    protocol_pixels,
)


def test_metrics_hand_computed():
    gt = np.array([2.0, 4.0, 10.0])
    pred = np.array([1.0, 5.0, 10.0])
    m = compute_metrics(gt, pred)
    assert m.abs_rel == pytest.approx((0.5 + 0.25 + 0.0) / 3)
    assert m.sq_rel == pytest.approx((1 / 2 + 1 / 4 + 0) / 3)
    assert m.rmse == pytest.approx(math.sqrt((1 + 1 + 0) / 3))
    assert m.rmse_log == pytest.approx(math.sqrt((math.log(2) ** 2 + math.log(1.25) ** 2) / 3))
    # max ratios: 2, 1.25, 1 → δ<1.25: only the last; δ<1.5625 and δ<1.953: the last two.
    assert (m.a1, m.a2, m.a3) == pytest.approx((1 / 3, 2 / 3, 2 / 3))


def test_perfect_prediction():
    gt = np.random.default_rng(0).uniform(1, 70, size=100)
    m = compute_metrics(gt, gt.copy())
    assert m.abs_rel == 0 and m.rmse == 0 and m.a1 == 1


def test_median_scaling_and_clamp():
    gt = np.full((10, 20), 10.0)
    gt[0, 0] = 0.0  # invalid
    pred = np.full((5, 10), 2.0, dtype=np.float32)  # half resolution, wrong scale
    metrics, scale = evaluate_image(gt, pred, garg_crop=False)
    assert scale == pytest.approx(5.0)
    assert metrics.abs_rel == pytest.approx(0.0, abs=1e-6)
    unscaled, s = evaluate_image(gt, pred, garg_crop=False, median_scaling=False)
    assert s == 1.0 and unscaled.abs_rel == pytest.approx(0.8)
    # Predictions beyond the cap are clamped before the metrics.
    far = np.full((10, 20), 500.0, dtype=np.float32)
    capped, _ = evaluate_image(gt, far, garg_crop=False, median_scaling=False, max_depth=80.0)
    assert capped.abs_rel == pytest.approx(7.0)


def test_garg_crop_and_empty():
    mask = evaluation_mask(np.full((375, 1242), 5.0), 1e-3, 80.0, True)
    rows, cols = np.nonzero(mask)
    assert rows.min() == int(0.40810811 * 375) and rows.max() == int(0.99189189 * 375) - 1
    assert cols.min() == int(0.03594771 * 1242) and cols.max() == int(0.96405229 * 1242) - 1
    assert evaluate_image(np.zeros((4, 4)), np.ones((4, 4))) is None
    with pytest.raises(ValueError):
        DepthMetrics.mean([])


def test_protocol_pixels_are_the_scaled_clamped_prediction_at_the_valid_truth() -> None:
    gt = np.full((4, 6), 10.0)
    gt[0, 0] = 0.0  # no truth there
    pred = np.full((2, 3), 5.0, dtype=np.float32)  # half the truth, at half the resolution
    pred[0, 0] = 500.0
    mask, g, p, scale = protocol_pixels(gt, pred, garg_crop=False, max_depth=80.0)
    assert mask.sum() == 23 and not mask[0, 0] and g.shape == p.shape == (23,)
    assert scale == pytest.approx(2.0)
    assert p.max() == pytest.approx(80.0) and np.median(p) == pytest.approx(10.0)  # × 2, capped
    _mask, _g, raw, one = protocol_pixels(gt, pred, garg_crop=False, median_scaling=False)
    assert one == 1.0 and np.median(raw) == pytest.approx(5.0)
    assert protocol_pixels(np.zeros((4, 4)), np.ones((4, 4))) is None

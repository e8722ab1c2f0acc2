"""Depth-supervised matcher loss: the grid's log depth, the error in bins, exclusions, gradients."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from depthformer.geometry import depth_bins
from depthformer.losses.supervised import (
    log_depth_on_grid,
    still_camera,
    supervised_matching_loss,
    volume_cross_entropy,
)
from depthformer.models.outputs import CostVolumeOutput, MatchingOutput

D, h, w = 8, 3, 5


def _matched(depth_hr, depth_ctx=None, valid=None, bins=None):
    B = depth_hr.shape[0]
    bins = depth_bins(D, 0.5, 50.0).expand(B, D) if bins is None else bins
    valid = torch.ones(B, D, h, w, dtype=torch.bool) if valid is None else valid
    zeros = torch.zeros(B, D, h, w)
    cost = CostVolumeOutput(zeros, zeros, valid, torch.zeros(B, 4, h, w))
    return MatchingOutput(depth_hr, depth_hr if depth_ctx is None else depth_ctx, zeros[:, :1], cost, bins)


def test_log_depth_on_grid_averages_valid_pixels_only():
    gt = torch.full((1, 1, 2 * h, 2 * w), 4.0)
    gt[0, 0, 0, 0] = 0.0  # one invalid pixel of the first block: the other three decide
    gt[0, 0, 1, 1] = 16.0
    gt[0, 0, 2:4, 2:4] = 0.0  # a block with no valid pixel
    gt[0, 0, 4, 4:6] = 0.0  # half a block valid: still counted
    log_depth, valid = log_depth_on_grid(gt, (h, w))
    assert log_depth.shape == valid.shape == (1, 1, h, w)
    assert log_depth[0, 0, 0, 0].item() == pytest.approx((2 * math.log(4.0) + math.log(16.0)) / 3)
    assert not valid[0, 0, 1, 1] and valid[0, 0, 2, 2] and valid[0, 0, 0, 0]
    assert log_depth[0, 0, 2, 2].item() == pytest.approx(math.log(4.0))
    with pytest.raises(ValueError, match="multiple"):
        log_depth_on_grid(gt[..., :5, :], (h, w))


def test_error_is_measured_in_bins():
    bins = depth_bins(D, 0.5, 50.0)
    step = math.log(bins[1] / bins[0])
    gt = torch.full((2, 1, h, w), 5.0)
    exact = supervised_matching_loss(_matched(gt.clone()), gt, torch.zeros(2, dtype=torch.bool))
    assert exact.total.item() == pytest.approx(0.0, abs=1e-6) and exact.within_one_bin.item() == 1.0
    for k in (0.5, 3.0):  # quadratic inside one bin, linear beyond (smooth L1, β = 1)
        off = supervised_matching_loss(_matched(gt * math.exp(k * step)), gt, torch.zeros(2, dtype=torch.bool))
        expected = 0.5 * k * k if k < 1 else k - 0.5
        assert off.high_response.item() == pytest.approx(expected, rel=1e-4)
        assert off.total.item() == pytest.approx(expected, rel=1e-4)  # λ_H + λ_C = 1, same depth
        assert off.within_one_bin.item() == float(k <= 1)


def test_truth_outside_the_bins_is_clipped_to_their_range():
    gt = torch.full((1, 1, h, w), 500.0)  # beyond the last bin (50 m)
    at_end = supervised_matching_loss(_matched(torch.full_like(gt, 50.0)), gt, torch.zeros(1, dtype=torch.bool))
    assert at_end.total.item() == pytest.approx(0.0, abs=1e-5)


def test_excluded_samples_and_pixels_without_candidates_carry_no_loss():
    gt = torch.full((2, 1, h, w), 5.0)
    depth = gt.clone()
    depth[1] = 40.0  # wrong, but excluded
    valid = torch.ones(2, D, h, w, dtype=torch.bool)
    valid[0, :, 0, 0] = False  # no candidate: left out
    depth[0, 0, 0, 0] = 40.0
    terms = supervised_matching_loss(_matched(depth, valid=valid), gt, torch.tensor([False, True]))
    assert terms.total.item() == pytest.approx(0.0, abs=1e-6)
    assert terms.supervised_fraction.item() == pytest.approx((h * w - 1) / (2 * h * w))
    wrong = supervised_matching_loss(_matched(depth, valid=valid), gt, torch.tensor([False, False]))
    assert wrong.total.item() > 1.0  # the loss can fail


def test_gradients_reach_both_depths_and_point_to_the_truth():
    gt = torch.full((1, 1, h, w), 5.0)
    depth_hr = torch.full((1, 1, h, w), 10.0, requires_grad=True)
    depth_ctx = torch.full((1, 1, h, w), 2.0, requires_grad=True)
    terms = supervised_matching_loss(_matched(depth_hr, depth_ctx), gt, torch.zeros(1, dtype=torch.bool))
    terms.total.backward()
    assert (depth_hr.grad > 0).all() and (depth_ctx.grad < 0).all()


def test_a_bad_ground_truth_shape_says_so():
    depth = torch.ones(1, 1, h, w)
    with pytest.raises(ValueError, match="depth_gt"):
        supervised_matching_loss(_matched(depth), torch.ones(1, h, w), torch.zeros(1, dtype=torch.bool))



def test_a_still_camera_is_told_from_a_moving_one():
    T = torch.eye(4).repeat(3, 1, 1)
    T[1, 2, 3] = 1e-4  # a tenth of a millimetre: still
    T[2, 0, 3] = 0.5
    assert still_camera(T).tolist() == [True, True, False]
    with pytest.raises(ValueError, match="two bins"):
        depth = torch.ones(1, 1, h, w)
        supervised_matching_loss(_matched(depth, bins=torch.ones(1, 1)), depth, torch.zeros(1, dtype=torch.bool))


def _volume(gt: torch.Tensor, attention: torch.Tensor, valid: torch.Tensor | None = None):
    """A MatchingOutput whose volume is ``attention`` (B, D, h, w) and whose depths equal ``gt``."""
    matched = _matched(gt.clone(), valid=valid)
    return replace(matched, cost_volume=replace(matched.cost_volume, attention=attention))


def test_volume_cross_entropy_splits_the_truth_between_its_two_bins():
    bins = depth_bins(D, 0.5, 50.0)
    k, f = 3, 0.25  # the truth a quarter of the way (in ln d) from bin 3 to bin 4
    truth = math.exp((1 - f) * math.log(bins[k]) + f * math.log(bins[k + 1]))
    gt = torch.full((1, 1, h, w), truth)
    attention = torch.softmax(torch.randn(1, D, h, w, generator=torch.Generator().manual_seed(0)), dim=1)
    attention.requires_grad_(True)
    matched = _volume(gt, attention)
    terms = supervised_matching_loss(matched, gt, torch.zeros(1, dtype=torch.bool), 0.5, 0.5, volume_weight=2.0)
    expected = -((1 - f) * attention[:, k].log() + f * attention[:, k + 1].log()).mean()
    assert terms.volume.item() == pytest.approx(expected.item(), rel=1e-5)
    assert terms.high_response.item() == pytest.approx(0.0, abs=1e-6)  # the depths are exact
    assert terms.total.item() == pytest.approx(2.0 * expected.item(), rel=1e-4)
    terms.total.backward()
    # A is a leaf here: only the truth's two bins get a gradient, both pulling up (negative).
    grad = attention.grad[0, :, 0, 0]
    assert (grad[[k, k + 1]] < 0).all() and (grad[[i for i in range(D) if i not in (k, k + 1)]] == 0).all()
    a = attention.detach()[0, :, 0, 0]
    assert (grad[k] * a[k] / (grad[k + 1] * a[k + 1])).item() == pytest.approx((1 - f) / f, rel=1e-4)  # the nearer bin weighs more
    off = supervised_matching_loss(matched, gt, torch.zeros(1, dtype=torch.bool))
    assert off.volume.item() == 0.0 and off.total.item() == pytest.approx(0.0, abs=1e-6)


def test_volume_cross_entropy_is_low_at_the_truth_and_skips_invalid_bins():
    bins = depth_bins(D, 0.5, 50.0)
    gt = torch.full((1, 1, h, w), float(bins[5]))
    peaked = torch.full((1, D, h, w), 1e-3)
    peaked[:, 5] = 1.0 - 1e-3 * (D - 1)
    wrong = peaked.roll(3, dims=1)
    none = torch.zeros(1, dtype=torch.bool)
    right_ce = supervised_matching_loss(_volume(gt, peaked), gt, none, volume_weight=1.0).volume.item()
    wrong_ce = supervised_matching_loss(_volume(gt, wrong), gt, none, volume_weight=1.0).volume.item()
    assert right_ce < 0.01 and wrong_ce > 5.0  # the term can fail
    valid = torch.ones(1, D, h, w, dtype=torch.bool)
    valid[:, 5:7] = False  # the truth's bins are not candidates anywhere: nothing to score
    skipped = supervised_matching_loss(_volume(gt, wrong, valid), gt, none, volume_weight=1.0)
    assert skipped.volume.item() == 0.0
    with pytest.raises(ValueError, match="matching_volume"):
        supervised_matching_loss(_volume(gt, wrong), gt, none, volume_weight=-1.0)


def test_volume_cross_entropy_counts_a_truth_beyond_the_bins_at_the_end_bin():
    bins = depth_bins(D, 0.5, 50.0)
    log_bins = bins.log().expand(1, D)
    attention = torch.softmax(torch.randn(1, D, h, w, generator=torch.Generator().manual_seed(2)), dim=1)
    valid = torch.ones(1, D, h, w, dtype=torch.bool)
    keep = torch.ones(1, 1, h, w, dtype=torch.bool)
    for beyond, end in ((500.0, D - 1), (0.01, 0)):
        target = torch.full((1, 1, h, w), math.log(beyond))
        got = volume_cross_entropy(attention, valid, log_bins, target, keep)
        assert got.item() == pytest.approx(-attention[:, end].log().mean().item(), rel=1e-5)

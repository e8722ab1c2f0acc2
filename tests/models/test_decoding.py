"""Tests of high-response depth, confidence masking and context adjustment (paper §3.3.1–3.3.2)."""

from __future__ import annotations

import pytest
import torch

from depthformer.models.decoding import (
    ContextAdjustment,
    high_response_depth,
    mask_cost_volume,
    mask_low_confidence,
)

TOL = {
    "exact": {"atol": 1e-12, "rtol": 1e-12},  # hand-computed float64 answers
}
F64 = torch.float64




def column_volume(columns: list[list[float]]) -> torch.Tensor:
    """(1, D, 1, N) volume from N columns of D values."""
    return torch.tensor(columns, dtype=F64).T[None, :, None, :]


def test_high_response_known_answers():
    bins = torch.tensor([1.0, 2.0, 4.0, 8.0, 16.0], dtype=F64)
    attention = column_volume(
        [
            [0.1, 0.2, 0.5, 0.15, 0.05],  # peak in the middle: window 1..3
            [0.6, 0.3, 0.05, 0.05, 0.0],  # peak at bin 0: window clipped to 0..1
            [0.0, 0.0, 0.1, 0.2, 0.7],  # peak at the last bin: window 3..4
            [0.0, 0.0, 0.0, 0.0, 0.0],  # no attention at all
        ]
    )
    depth, confidence = high_response_depth(attention, bins[None], radius=1)
    assert depth.shape == confidence.shape == (1, 1, 1, 4)
    expected = [
        (0.2 * 2 + 0.5 * 4 + 0.15 * 8) / 0.85,
        (0.6 * 1 + 0.3 * 2) / 0.9,
        (0.2 * 8 + 0.7 * 16) / 0.9,
        (1.0 + 2.0) / 2,  # documented fallback: uniform over the clipped window at bin 0
    ]
    torch.testing.assert_close(depth[0, 0, 0], torch.tensor(expected, dtype=F64), **TOL["exact"])
    torch.testing.assert_close(confidence[0, 0, 0], torch.tensor([0.5, 0.6, 0.7, 0.0], dtype=F64), **TOL["exact"])
    # radius 0 is the arg-max bin; a wide radius covers everything.
    depth0, _ = high_response_depth(attention, bins, radius=0)
    torch.testing.assert_close(depth0[0, 0, 0, :3], torch.tensor([4.0, 1.0, 16.0], dtype=F64), **TOL["exact"])
    depth_all, _ = high_response_depth(attention[..., :1], bins, radius=10)
    torch.testing.assert_close(depth_all[0, 0, 0, 0], (attention[0, :, 0, 0] * bins).sum(), **TOL["exact"])


def test_high_response_per_sample_bins_and_checks():
    g = torch.Generator().manual_seed(0)
    attention = torch.rand(2, 6, 3, 4, generator=g, dtype=F64)
    bins = torch.stack([torch.linspace(1, 6, 6, dtype=F64), torch.linspace(10, 60, 6, dtype=F64)])
    depth, _ = high_response_depth(attention, bins)
    torch.testing.assert_close(depth[1:], high_response_depth(attention[1:], bins[1])[0], **TOL["exact"])
    assert bool((depth[1] >= 10).all()) and bool((depth[0] <= 6).all())
    with pytest.raises(ValueError, match="depth_bins"):
        high_response_depth(attention, bins[:, :5])
    with pytest.raises(ValueError, match="attention"):
        high_response_depth(attention[0], bins)


def test_high_response_gradcheck():
    g = torch.Generator().manual_seed(1)
    B, D, h, w = 2, 7, 3, 4
    # Distinct values well apart, so the finite differences never flip the arg-max.
    attention = torch.randperm(B * D * h * w, generator=g).to(F64).reshape(B, D, h, w) / (B * D * h * w)
    bins = torch.linspace(1.0, 20.0, D, dtype=F64).expand(B, D)
    assert torch.autograd.gradcheck(lambda a: high_response_depth(a, bins), (attention.requires_grad_(),))


def test_mask_low_confidence():
    attention = torch.rand(2, 5, 3, 4, dtype=F64)
    confidence = torch.full((2, 1, 3, 4), 0.5, dtype=F64)
    confidence[0, 0, 1, 2] = 0.05
    confidence[1, 0, 0, 0] = 0.1  # at the threshold: kept
    masked, mask = mask_low_confidence(attention, confidence, threshold=0.1)
    assert mask.dtype == torch.bool and mask.shape == (2, 1, 3, 4)
    assert int((~mask).sum()) == 1 and not bool(mask[0, 0, 1, 2])
    assert bool((masked[0, :, 1, 2] == 0).all())
    keep = mask.expand_as(attention)
    assert torch.equal(masked[keep], attention[keep])


def test_mask_cost_volume_modes():
    attention = torch.rand(2, 5, 3, 4, dtype=F64, requires_grad=True)
    confidence = torch.zeros(2, 1, 3, 4, dtype=F64)  # nothing confident, as from scratch
    valid = torch.ones(2, 5, 3, 4, dtype=torch.bool)
    valid[1, 3, 2, 1] = False  # one candidate out of view
    masked, mask = mask_cost_volume(attention, confidence, valid, "confidence", 0.1)
    assert not bool(mask.any()) and bool((masked == 0).all())
    masked, mask = mask_cost_volume(attention, confidence, valid, "valid", 0.1)
    assert int((~mask).sum()) == 1 and not bool(mask[1, 0, 2, 1])
    assert bool((masked[1, :, 2, 1] == 0).all())
    masked.sum().backward()  # the decoder's gradient reaches every kept column of A
    assert int((attention.grad == 0).sum()) == 5
    masked, mask = mask_cost_volume(attention, confidence, valid, "none")
    assert bool(mask.all()) and torch.equal(masked, attention)
    masked, mask = mask_cost_volume(attention, confidence, valid, "all")
    assert not bool(mask.any()) and bool((masked == 0).all()) and masked.shape == attention.shape
    with pytest.raises(ValueError, match="volume mask"):
        mask_cost_volume(attention, confidence, valid, "soft")
    with pytest.raises(ValueError, match="valid"):
        mask_cost_volume(attention, confidence, valid[:, :4], "valid")


def test_context_adjustment_shapes_and_positivity():
    torch.manual_seed(0)
    module = ContextAdjustment(num_blocks=2, channels=8, groups=2, min_depth=0.05)
    depth = torch.rand(2, 1, 6, 10) * 20 + 0.5
    image = torch.rand(2, 3, 24, 40)
    out = module(depth, image)
    assert out.shape == (2, 1, 6, 10)
    assert bool(torch.isfinite(out).all()) and bool((out >= 0.05).all())
    out.sum().backward()
    assert all(torch.isfinite(p.grad).all() for p in module.parameters())
    # A constant depth map (std 0) stays finite.
    assert bool(torch.isfinite(module(torch.full((1, 1, 6, 10), 3.0), image[:1])).all())
    # A strongly negative residual is clamped at min_depth.
    with torch.no_grad():
        module.head.bias.fill_(-1e3)
    assert bool((module(depth, image) == 0.05).all())


def test_context_adjustment_default_architecture():
    module = ContextAdjustment()
    assert len(module.blocks) == 8
    assert module.stem[0].in_channels == 4 and module.stem[0].out_channels == 16
    assert module.blocks[0].conv1.in_channels == 17 and module.blocks[0].conv1.out_channels == 48
    assert module.head.out_channels == 1
    with pytest.raises(ValueError, match="image"):
        module(torch.rand(1, 1, 4, 4), torch.rand(1, 1, 8, 8))


def test_context_adjustment_keeps_heavy_tailed_depth_positive_and_invertible():
    """With a zero residual D̂_C equals D̂_H, also for a 0.1–100 m spread (no pixel on the floor)."""
    from depthformer.models.decoding import ContextAdjustment

    torch.manual_seed(0)
    module = ContextAdjustment(num_blocks=2)
    torch.nn.init.zeros_(module.head.weight)
    torch.nn.init.zeros_(module.head.bias)
    depth = torch.full((2, 1, 6, 8), 0.4)
    depth[:, :, :2] = 80.0  # a few far pixels, as D̂_H has early in training
    out = module(depth, torch.rand(2, 3, 24, 32))
    torch.testing.assert_close(out, depth, rtol=1e-4, atol=1e-5)
    assert (out > 0.1).all()


def test_context_adjustment_residual_is_relative():
    """A uniform residual scales every depth by the same factor instead of pushing near pixels
    through zero onto the clamp (what a residual in metres did)."""
    from depthformer.models.decoding import ContextAdjustment

    module = ContextAdjustment(num_blocks=2)
    torch.nn.init.zeros_(module.head.weight)
    torch.nn.init.constant_(module.head.bias, -1.0)
    depth = torch.full((1, 1, 6, 8), 0.4)
    depth[:, :, :2] = 80.0
    out = module(depth, torch.rand(1, 3, 24, 32))
    ratio = out / depth
    assert (out > 1e-2).all()
    torch.testing.assert_close(ratio, ratio.flatten()[0].expand_as(ratio), rtol=1e-4, atol=0.0)

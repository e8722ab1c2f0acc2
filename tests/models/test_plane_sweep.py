"""Tests of the SAD / SSIM plane-sweep baselines (depthformer.models.plane_sweep, paper Table 2)."""

from __future__ import annotations

import pytest
import torch

from depthformer.models.plane_sweep import sad_argmin_depth, ssim_argmin_depth
from depthformer.ops import EpipolarSource

TOL = {
    "recovered_fraction": 0.99,  # share of interior pixels that must get the true bin
}
F64 = torch.float64
FX, TRUE_DEPTH = 8.0, 4.0
BINS = [1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0]  # contains TRUE_DEPTH


def shifted_pair(disparities: list[int], C: int = 8, h: int = 6, w: int = 24, dtype=F64):
    """Random-textured context features and a target that is the context shifted right by an
    integer disparity ``fx·b/Z`` per sample: a pure sideways baseline, every pixel at TRUE_DEPTH.

    With ``T_ctx_tgt`` translation ``(−b, 0, 0)`` a target point at depth Z lands at
    ``u' = u − fx·b/Z`` in the context, so ``target(u) = context(u − disparity)``.
    """
    g = torch.Generator().manual_seed(0)
    B = len(disparities)
    context = torch.rand(B, C, h, w, generator=g, dtype=dtype)
    target = torch.rand(B, C, h, w, generator=g, dtype=dtype)  # left border: unmatched noise
    T = torch.eye(4, dtype=dtype).repeat(B, 1, 1)
    for b, disparity in enumerate(disparities):
        target[b, :, :, disparity:] = context[b, :, :, : w - disparity]
        T[b, 0, 3] = -disparity * TRUE_DEPTH / FX  # baseline in metres
    K = torch.tensor([[FX, 0.0, (w - 1) / 2], [0.0, FX, (h - 1) / 2], [0.0, 0.0, 1.0]], dtype=dtype)
    bins = torch.tensor(BINS, dtype=dtype).expand(B, -1)
    return target, EpipolarSource(context, K.expand(B, 3, 3), T, bins)


@pytest.mark.parametrize("method, margin", [(sad_argmin_depth, 0), (ssim_argmin_depth, 1)])
def test_recovers_known_depth(method, margin):
    disparities = [2, 3]
    target, source = shifted_pair(disparities)
    depth = method(target, source)
    assert depth.shape == (2, 1, 6, 24)
    for b, disparity in enumerate(disparities):
        interior = depth[b, 0, :, disparity + margin :]  # pixels whose (window) match exists
        fraction = (interior == TRUE_DEPTH).to(F64).mean()
        assert fraction >= TOL["recovered_fraction"], (method.__name__, b, float(fraction))
    # The unmatched left border does not get the right answer everywhere (the test can fail).
    assert not bool((depth == TRUE_DEPTH).all())


@pytest.mark.parametrize("method", [sad_argmin_depth, ssim_argmin_depth])
def test_no_gradient_and_all_invalid_pixels(method):
    target, source = shifted_pair([2])
    target.requires_grad_()
    depth = method(target, source)
    assert not depth.requires_grad
    # A 100 m baseline: nothing is in view, every pixel gets the documented largest bin.
    T = source.T_ctx_tgt.clone()
    T[:, 0, 3] = -100.0
    far = EpipolarSource(source.context, source.K, T, source.depth_bins)
    assert bool((method(target, far) == BINS[-1]).all())


def test_float32_and_shape_check():
    target, source = shifted_pair([2], dtype=torch.float32)
    depth = sad_argmin_depth(target, source)
    assert depth.dtype == torch.float32
    assert float((depth[0, 0, :, 2:] == TRUE_DEPTH).float().mean()) >= TOL["recovered_fraction"]
    with pytest.raises(ValueError, match="target_features"):
        sad_argmin_depth(target[:, :4], source)

"""Tests of the epipolar transformer (depthformer.models.attention, paper §3.2)."""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call

from depthformer.geometry import depth_bins
from depthformer.models.attention import CandidateSelfAttention, EpipolarCrossAttention, EpipolarTransformer
from depthformer.models.outputs import CostVolumeOutput
from depthformer.ops import EpipolarSource, epipolar_coordinates

TOL = {
    "sum": {"atol": 1e-12, "rtol": 0.0},  # attention sums, float64
    "batch": {"atol": 1e-10, "rtol": 1e-10},  # B=1 vs B=3, float64
    "chunk": {"atol": 1e-10, "rtol": 1e-10},  # chunked vs unchunked, float64, forward and grads
}
F64 = torch.float64
MODES = ["candidates", "target", "none"]




def make_source(B: int, C: int, h: int, w: int, D: int, seed: int = 0, requires_grad: bool = False) -> EpipolarSource:
    """Random context features; a different sideways/forward pose per sample, the last one with a
    baseline so large that the left column has no valid candidate."""
    g = torch.Generator().manual_seed(seed)
    context = torch.randn(B, C, h, w, generator=g, dtype=F64).requires_grad_(requires_grad)
    K = torch.tensor([[0.6 * w, 0.0, (w - 1) / 2], [0.0, 0.6 * w, (h - 1) / 2], [0.0, 0.0, 1.0]], dtype=F64)
    T = torch.eye(4, dtype=F64).repeat(B, 1, 1)
    for b in range(B):
        T[b, :3, 3] = torch.tensor([-0.4 - 0.3 * b, 0.05 * b, 0.1 * b], dtype=F64)
    T[-1, 0, 3] = -3.0
    bins = depth_bins(D, 0.5, 10.0, dtype=F64).expand(B, D)
    return EpipolarSource(context, K.expand(B, 3, 3), T, bins)


def select(source: EpipolarSource, index: int) -> EpipolarSource:
    s = slice(index, index + 1)
    return EpipolarSource(source.context[s], source.K[s], source.T_ctx_tgt[s], source.depth_bins[s])


def test_cross_layer_gradcheck():
    torch.manual_seed(0)
    B, C, H, D, h, w = 2, 8, 2, 5, 3, 4
    layer = EpipolarCrossAttention(C, H).double()
    source = make_source(B, C, h, w, D)
    valid = epipolar_coordinates(source)[1]
    assert bool(valid.any()) and not bool(valid.all())  # some invalid candidates
    t = torch.randn(B, h * w, C, dtype=F64, requires_grad=True)
    context = source.context.detach().clone().requires_grad_()
    w_k = layer.k.weight.detach().clone().requires_grad_()
    g_x = layer.norm_candidates.weight.detach().clone().requires_grad_()

    def fn(t, context, w_k, g_x):
        src = EpipolarSource(context, source.K, source.T_ctx_tgt, source.depth_bins)
        overrides = {"k.weight": w_k, "norm_candidates.weight": g_x}
        return functional_call(layer, overrides, (t, src), {"return_logits": True})

    assert torch.autograd.gradcheck(fn, (t, context, w_k, g_x))


def test_cross_layer_returns_pair_or_triple():
    layer = EpipolarCrossAttention(8, 2).double()
    source = make_source(1, 8, 3, 4, 5)
    t = torch.randn(1, 12, 8, dtype=F64)
    assert len(layer(t, source)) == 2
    t_out, attn, logits = layer(t, source, return_logits=True)
    assert t_out.shape == (1, 12, 8) and attn.shape == logits.shape == (1, 12, 5)


def test_heads_must_divide_channels():
    with pytest.raises(ValueError, match="divisible"):
        EpipolarCrossAttention(10, 4)
    with pytest.raises(ValueError, match="divisible"):
        EpipolarTransformer(channels=12, heads=8)
    with pytest.raises(ValueError, match="divisible"):
        EpipolarTransformer(channels=12, heads=4, candidate_heads=8)
    with pytest.raises(ValueError, match="self_attention"):
        EpipolarTransformer(channels=16, heads=4, self_attention="pixels")


def test_candidate_self_attention_keeps_invalid_and_empty():
    torch.manual_seed(0)
    block = CandidateSelfAttention(8, heads=2, chunk_size=None).double()
    x = torch.randn(2, 5, 4, 8, dtype=F64)
    valid = torch.rand(2, 5, 4) > 0.5
    valid[0, 2] = False
    valid[1, 3] = True
    out = block(x, valid)
    assert torch.equal(out[~valid], x[~valid])  # invalid candidates, incl. empty pixels, untouched
    assert bool((out[valid] != x[valid]).all())
    assert bool(torch.isfinite(out).all())


def small_transformer(mode: str, chunk_size: int | None = 7) -> EpipolarTransformer:
    torch.manual_seed(1)
    model = EpipolarTransformer(
        channels=16, heads=4, layers=3, self_attention=mode, candidate_heads=4, chunk_size=chunk_size
    )
    return model.double()


@pytest.mark.parametrize("mode", MODES)
def test_transformer_shapes_sums_and_gradients(mode):
    B, C, h, w, D = 3, 16, 4, 5, 6
    model = small_transformer(mode)
    source = make_source(B, C, h, w, D, requires_grad=True)
    target = torch.randn(B, C, h, w, dtype=F64, requires_grad=True)
    out = model(target, source)
    assert isinstance(out, CostVolumeOutput)
    assert out.attention.shape == out.logits.shape == out.valid.shape == (B, D, h, w)
    assert out.tokens.shape == (B, C, h, w) and out.valid.dtype == torch.bool

    has_valid = out.valid.any(dim=1)  # (B, h, w)
    assert bool((~has_valid).any()) and bool(has_valid.any())
    sums = out.attention.sum(dim=1)
    torch.testing.assert_close(sums[has_valid], torch.ones_like(sums[has_valid]), **TOL["sum"])
    assert bool((sums[~has_valid] == 0).all()) and bool((out.attention[~out.valid] == 0).all())
    assert bool((out.logits[~out.valid] == 0).all())

    g = torch.Generator().manual_seed(2)
    outputs = (out.attention, out.logits, out.tokens)
    loss = sum((y * torch.randn(y.shape, generator=g, dtype=F64)).sum() for y in outputs)
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert bool(torch.isfinite(p.grad).all()), name
        assert p.grad.abs().sum() > 0, name
    for x in (target, source.context):
        assert bool(torch.isfinite(x.grad).all()) and x.grad.abs().sum() > 0


@pytest.mark.parametrize("mode", MODES)
def test_transformer_batch_independence(mode):
    B, C, h, w, D = 3, 16, 4, 5, 6
    model = small_transformer(mode).eval()
    source = make_source(B, C, h, w, D, seed=3)
    target = torch.randn(B, C, h, w, dtype=F64)
    with torch.no_grad():
        batched = model(target, source)
        for b in range(B):
            single = model(target[b : b + 1], select(source, b))
            for field in ("attention", "logits", "tokens"):
                torch.testing.assert_close(getattr(single, field)[0], getattr(batched, field)[b], **TOL["batch"])
            assert torch.equal(single.valid[0], batched.valid[b])


def test_chunked_candidate_attention_matches_unchunked():
    B, C, h, w, D = 2, 16, 4, 5, 6
    results = []
    for chunk in (None, 7):  # 40 pixels: 5 full chunks and one of 5
        model = small_transformer("candidates", chunk_size=chunk)
        source = make_source(B, C, h, w, D, seed=4, requires_grad=True)
        target = torch.randn(B, C, h, w, dtype=F64, generator=torch.Generator().manual_seed(5), requires_grad=True)
        out = model(target, source)
        (out.attention.square().sum() + out.tokens.sin().sum()).backward()
        grads = {n: p.grad for n, p in model.named_parameters()}
        results.append((out, grads, target.grad, source.context.grad))
    (out_a, grads_a, gt_a, gc_a), (out_b, grads_b, gt_b, gc_b) = results
    torch.testing.assert_close(out_a.attention, out_b.attention, **TOL["chunk"])
    torch.testing.assert_close(out_a.tokens, out_b.tokens, **TOL["chunk"])
    torch.testing.assert_close(gt_a, gt_b, **TOL["chunk"])
    torch.testing.assert_close(gc_a, gc_b, **TOL["chunk"])
    for name in grads_a:
        torch.testing.assert_close(grads_a[name], grads_b[name], **TOL["chunk"], msg=name)


def test_transformer_checks_target_shape():
    model = small_transformer("none")
    source = make_source(1, 16, 4, 5, 6)
    with pytest.raises(ValueError, match="target_features"):
        model(torch.zeros(1, 16, 4, 6, dtype=F64), source)

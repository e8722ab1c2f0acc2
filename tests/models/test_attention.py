"""Tests of the epipolar transformer (depthformer.models.attention, paper §3.2)."""

from __future__ import annotations

import pytest
import torch
from torch.func import functional_call
from torch.utils import _pytree as pytree
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.checkpoint import checkpoint

from depthformer.geometry import depth_bins
from depthformer.models.attention import (
    CandidateSelfAttention,
    EpipolarCrossAttention,
    EpipolarTransformer,
    chunk_pixels,
    stack_bytes_per_pixel,
)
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
    block = CandidateSelfAttention(8, heads=2).double()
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


def run_stack(chunk: int | None, B: int = 2, C: int = 12, heads: int = 3, h: int = 3, w: int = 5, D: int = 5):
    """Forward and backward of a 3-layer candidate stack in float64: outputs, parameter, target
    and context gradients."""
    torch.manual_seed(1)
    model = EpipolarTransformer(C, heads, layers=3, candidate_heads=heads, chunk_size=chunk).double()
    source = make_source(B, C, h, w, D, seed=4, requires_grad=True)
    g = torch.Generator().manual_seed(5)
    target = torch.randn(B, C, h, w, dtype=F64, generator=g, requires_grad=True)
    out = model(target, source)
    (out.attention.square().sum() + out.logits.cos().sum() + out.tokens.sin().sum()).backward()
    grads = {n: p.grad for n, p in model.named_parameters() if p.grad is not None}
    return out, grads, target.grad, source.context.grad


# 2 × 15 pixels: chunks of 1, chunks that straddle the two samples (7, 13), one sample's exact
# size (15), one chunk of everything (30) and one larger than everything
@pytest.mark.parametrize("chunk", [1, 7, 13, 15, 30, 1000])
def test_chunked_stack_matches_unchunked(chunk):
    """The whole candidate stack per chunk of pixels equals all layers on all pixels (the first
    sampling on the fly), forward and every gradient."""
    want, got = run_stack(None), run_stack(chunk)
    for name in ("attention", "logits", "tokens"):
        torch.testing.assert_close(getattr(got[0], name), getattr(want[0], name), **TOL["chunk"], msg=name)
    assert torch.equal(got[0].valid, want[0].valid)
    assert got[1].keys() == want[1].keys()
    for name in want[1]:
        torch.testing.assert_close(got[1][name], want[1][name], **TOL["chunk"], msg=name)
    torch.testing.assert_close(got[2], want[2], **TOL["chunk"])
    torch.testing.assert_close(got[3], want[3], **TOL["chunk"])


class LargestTensor(TorchDispatchMode):
    """Records the largest number of elements of any tensor an op makes."""

    def __init__(self) -> None:
        super().__init__()
        self.numel = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for value in pytree.tree_leaves(out):
            if isinstance(value, torch.Tensor):
                self.numel = max(self.numel, value.numel())
        return out


@pytest.mark.parametrize("chunk", [None, 4])
def test_chunked_stack_never_makes_a_whole_volume(chunk):
    """In the forward and the backward, no tensor of the stack exceeds its chunk's: the largest is
    the chunk's (N, D, 3C) projections, far below the B·P·D·C of the whole volume; unchunked,
    the whole volume exists (the test can fail)."""
    B, C, h, w, D = 2, 12, 3, 5, 5
    with LargestTensor() as largest:
        run_stack(chunk, B=B, C=C, h=h, w=w, D=D)
    volume = B * h * w * D * C
    if chunk is None:
        assert largest.numel >= volume
    else:
        assert largest.numel <= 3 * chunk * D * C < volume


def cpu_peak_bytes(fn) -> int:
    """The peak of the CPU memory that ``fn`` allocates, from the profiler's allocation records."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    live = peak = 0
    for event in sorted(prof.events(), key=lambda event: event.time_range.start):
        live += event.self_cpu_memory_usage
        peak = max(peak, live)
    return peak


def chunk_peaks(C: int, D: int, heads: int, layers: int, h: int = 4, w: int = 6) -> dict[str, int]:
    """CPU peaks (fp32) of one chunk of h·w pixels: ``train`` as the chunked stack runs it (under
    the chunk's checkpoint, each layer recomputed in its backward), ``plain`` the chunk's forward
    and backward without the per-layer recomputation, ``infer`` without gradients."""
    torch.manual_seed(0)
    model = EpipolarTransformer(C, heads, layers=layers, candidate_heads=heads)
    source = make_source(1, C, h, w, D)
    context = source.context.float().requires_grad_()
    source = EpipolarSource(context, source.K.float(), source.T_ctx_tgt.float(), source.depth_bins.float())
    target = torch.randn(1, h * w, C, requires_grad=True)
    uv, valid = epipolar_coordinates(source)
    args = (target, context, uv, valid, 0, h * w, "torch")

    def train():
        outputs = checkpoint(model._stack_chunk, *args, True, use_reentrant=False, preserve_rng_state=False)
        sum(y.sum() for y in outputs).backward()

    def plain():
        sum(y.sum() for y in model._stack_chunk(*args)).backward()

    def infer():
        with torch.no_grad():
            model._stack_chunk(*args)

    return {"train": cpu_peak_bytes(train), "plain": cpu_peak_bytes(plain), "infer": cpu_peak_bytes(infer)}


@pytest.mark.parametrize("C, D, heads, layers", [(32, 16, 4, 3), (16, 24, 2, 4), (64, 8, 8, 2), (32, 16, 4, 6)])
def test_stack_bytes_per_pixel_bounds_a_chunks_peak(C, D, heads, layers):
    """The peak of one chunk, as training runs it or forward alone without gradients, stays below
    the estimate of each (fp32, CPU) and not far below it."""
    peaks = chunk_peaks(C, D, heads, layers)
    pixels = 4 * 6
    train_estimate = stack_bytes_per_pixel(D, C, layers, heads) * pixels
    infer_estimate = stack_bytes_per_pixel(D, C, layers, heads, training=False) * pixels
    assert 0.3 * train_estimate < peaks["train"] <= 0.9 * train_estimate
    assert 0.3 * infer_estimate < peaks["infer"] <= infer_estimate


def test_layer_recomputation_keeps_one_layer_at_a_time():
    """Recomputing each layer in its backward is what keeps a deep chunk within the estimate:
    without it the chunk's backward holds every layer's working set (the test can fail)."""
    C, D, heads, layers = 32, 16, 4, 6
    peaks = chunk_peaks(C, D, heads, layers)
    estimate = stack_bytes_per_pixel(D, C, layers, heads) * 4 * 6
    assert peaks["train"] <= 0.9 * estimate < peaks["plain"]
    shallow = chunk_peaks(C, D, heads, 2)
    volume = 4 * 4 * 6 * D * C  # one fp32 (N, D, C) volume of the chunk
    assert peaks["train"] - shallow["train"] < 2.5 * (layers - 2) * volume  # ~ an input per layer
    assert peaks["plain"] - shallow["plain"] > 5 * (layers - 2) * volume  # a working set per layer


def test_chunk_pixels_follow_the_budget():
    per_pixel = stack_bytes_per_pixel(128, 128, 6, 8)
    assert chunk_pixels(1.0, 128, 128, 6, 8) == 2**30 // per_pixel
    assert chunk_pixels(2.0, 128, 128, 6, 8) >= 2 * chunk_pixels(1.0, 128, 128, 6, 8)
    assert chunk_pixels(1e-9, 128, 128, 6, 8) == 1
    model = EpipolarTransformer(16, 4, layers=3, memory_budget_gb=1e-4)
    assert model.chunk_for(1000, 8) == chunk_pixels(1e-4, 8, 16, 3, 8) < 1000  # candidate_heads: 8
    assert model.chunk_for(1000, 8, training=False) == chunk_pixels(1e-4, 8, 16, 3, 8, training=False)
    assert chunk_pixels(1.0, 128, 128, 6, 8, training=False) > chunk_pixels(1.0, 128, 128, 6, 8)
    assert EpipolarTransformer(16, 4, layers=3, memory_budget_gb=1e-4, chunk_size=9).chunk_for(1000, 8) == 9
    target_mode = EpipolarTransformer(16, 4, layers=3, self_attention="target", memory_budget_gb=1e-4)
    assert target_mode.chunk_for(1000, 8) is None
    assert EpipolarTransformer(16, 4, layers=3).chunk_for(1000, 8) is None
    for bad in ({"chunk_size": 0}, {"memory_budget_gb": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            EpipolarTransformer(16, 4, **bad)


def test_chunked_stack_runs_under_no_grad_and_reports_its_chunk(caplog):
    model = small_transformer("candidates", chunk_size=None)
    model.memory_budget_gb = 1e-5  # a few pixels per chunk at this size
    source = make_source(2, 16, 4, 5, 6, seed=6)
    target = torch.randn(2, 16, 4, 5, dtype=F64)
    with torch.no_grad(), caplog.at_level("INFO", logger="depthformer.models.attention"):
        chunked = model(target, source)
    assert model.last_chunk_pixels == chunk_pixels(1e-5, 6, 16, 3, 4, training=False) < 40
    assert "candidate stack without gradients: 40 pixels in" in caplog.text
    model.memory_budget_gb = None
    with torch.no_grad():
        whole = model(target, source)
    assert model.last_chunk_pixels is None
    torch.testing.assert_close(chunked.attention, whole.attention, **TOL["chunk"])
    torch.testing.assert_close(chunked.tokens, whole.tokens, **TOL["chunk"])


def test_transformer_checks_target_shape():
    model = small_transformer("none")
    source = make_source(1, 16, 4, 5, 6)
    with pytest.raises(ValueError, match="target_features"):
        model(torch.zeros(1, 16, 4, 6, dtype=F64), source)


@pytest.mark.parametrize("width", [6, 4, 8, 13])
def test_aligned_sdpa_padding_changes_nothing(width: int) -> None:
    """Zero-padding the head width (what CUDA's fused SDPA kernels need) gives the same output
    and gradients as plain SDPA, masked keys included."""
    from depthformer.models.attention import SDPA_ALIGNMENT, aligned_sdpa

    torch.manual_seed(0)
    q, k, v = (torch.randn(5, 2, 7, width, dtype=torch.float64, requires_grad=True) for _ in range(3))
    mask = torch.rand(5, 1, 1, 7) > 0.3
    mask[..., 0] = True
    plain = aligned_sdpa(q, k, v, mask, pad=False)
    padded = aligned_sdpa(q, k, v, mask, pad=True)
    assert padded.shape == plain.shape == (5, 2, 7, width)
    torch.testing.assert_close(padded, plain)
    grads = torch.autograd.grad(plain.square().sum(), (q, k, v))
    for a, b in zip(torch.autograd.grad(padded.square().sum(), (q, k, v)), grads):
        torch.testing.assert_close(a, b)
    if width % SDPA_ALIGNMENT:  # the padded call really is wider: a wrong scale would show
        wrong = torch.nn.functional.scaled_dot_product_attention(
            *(torch.nn.functional.pad(t, (0, -width % SDPA_ALIGNMENT)) for t in (q, k, v)), attn_mask=mask)
        assert not torch.allclose(wrong[..., :width], plain)

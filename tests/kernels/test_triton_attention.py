"""The Triton backend of the epipolar cross-attention against the reference.

See docs/design.md: backends.

Runs on the CPU interpreter (``TRITON_INTERPRET=1``, set by ``tests/conftest.py``) at tiny odd
shapes (and on a GPU when there is one); ``test_triton_gpu.py`` covers the full default shape
on a GPU. The interpreter costs tens of milliseconds per program (one program per target
pixel), so the CPU shapes stay tiny.
"""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten

from depthformer import testing
from depthformer.ops import (
    AttentionParams,
    BackendUnavailableError,
    CandidateVolume,
    EpipolarSource,
    _dispatch,
    epipolar_coordinates,
    epipolar_cross_attention,
    epipolar_sample,
)
from depthformer.ops.epipolar_attention import PARAM_TENSOR_NAMES
from depthformer.testing import rel_err

triton = pytest.importorskip("triton")
launch = pytest.importorskip("depthformer.kernels.launch")

# Relative error = max |got − want| / max |want| over the tensor (elementwise relative error is
# meaningless near zero).
TOL = {
    "fp32": 1e-4,  # fp32 kernels vs the fp32 reference, outputs and every gradient
    "bf16": 5e-3,  # bf16 storage vs the fp32 reference on the same bf16-rounded inputs: outputs, dt, dx
    # Parameter gradients sum bf16-rounded cotangents over all pixels (the gradient reaching a
    # bf16 output is itself bf16): 1e-2.
    "bf16_param": 1e-2,
    "bf16_cpu": 2e-2,  # the tiny CPU case (C=16, 15 pixels): checks the bf16 plumbing, all tensors
    "fd": 2e-2,  # central finite difference in fp32 vs the analytic directional derivative
}
F32 = torch.float32
CUDA = torch.cuda.is_available()
DEVICE = "cuda" if CUDA else "cpu"
PARAM_NAMES = PARAM_TENSOR_NAMES


def random_params(C: int, heads: int, g: torch.Generator, dtype=F32, device=DEVICE) -> AttentionParams:
    return testing.random_params(C, heads, g, device, dtype)


def make_source(B: int, C: int, h: int, w: int, D: int, g: torch.Generator, all_invalid: int | None = None):
    """Context features and a different pose per sample.

    Sample 0 moves sideways and forward with a small rotation (near bins leave the image); sample
    1 has the context camera 2 m ahead (bins nearer than that are behind it); sample
    ``all_invalid`` is turned by 180° (every candidate behind the camera).
    """
    context = torch.randn(B, C, h, w, generator=g)
    K = torch.tensor([[0.8 * w, 0.0, (w - 1) / 2], [0.0, 0.8 * w, (h - 1) / 2], [0.0, 0.0, 1.0]])
    T = torch.eye(4).repeat(B, 1, 1)
    c, s = math.cos(0.05), math.sin(0.05)
    for b in range(B):
        if b % 2 == 0:
            T[b, :3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
            T[b, :3, 3] = torch.tensor([-0.6 - 0.2 * b, 0.1, 0.3])
        else:
            T[b, :3, 3] = torch.tensor([0.2, -0.1, -2.0])
    if all_invalid is not None:
        T[all_invalid, :3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))
    bins = torch.exp(torch.linspace(math.log(0.5), math.log(20.0), D)).expand(B, D)
    to = {"device": DEVICE}
    return EpipolarSource(context.to(**to), K.expand(B, 3, 3).to(**to), T.to(**to), bins.to(**to))


def projected_depth(source: EpipolarSource) -> torch.Tensor:
    """(B, P, D) depth of each candidate in the context camera, ``(R d K⁻¹[u, v, 1] + t)_z``."""
    _, _, h, w = source.context.shape
    v, u = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    pix = torch.stack([u.flatten(), v.flatten(), torch.ones(h * w, dtype=torch.long)]).float().to(DEVICE)
    rays = torch.linalg.inv(source.K) @ pix  # (B, 3, P)
    points = rays[:, :, :, None] * source.depth_bins[:, None, None, :]  # (B, 3, P, D)
    R, t = source.T_ctx_tgt[:, :3, :3], source.T_ctx_tgt[:, :3, 3]
    return torch.einsum("bk,bkpd->bpd", R[:, 2], points) + t[:, 2, None, None]


def leaves(t: torch.Tensor, features: torch.Tensor, params: AttentionParams, dtype=F32):
    """Fresh leaf copies (gradients) of the token, the candidate features and every parameter."""
    t_leaf = t.detach().to(dtype).requires_grad_()
    f_leaf = features.detach().to(dtype).requires_grad_()
    p_leaf = replace(
        params, **{n: getattr(params, n).detach().to(dtype).requires_grad_() for n in PARAM_NAMES}
    )
    return t_leaf, f_leaf, p_leaf


def run_layer(backend, t, source, params, weights, dtype=F32, noncontiguous=False):
    """Outputs and gradients of ``Σ weights·(t_out, attn, logits)`` w.r.t. t, features, params."""
    features = source.context if isinstance(source, EpipolarSource) else source.x
    t_leaf, f_leaf, p_leaf = leaves(t, features, params, dtype)
    t_in, f_in = t_leaf, f_leaf
    if noncontiguous:  # same values, other strides
        t_in = t_leaf.transpose(1, 2).contiguous().transpose(1, 2)
        f_in = f_leaf.contiguous(memory_format=torch.channels_last) if f_leaf.dim() == 4 else f_leaf
        if isinstance(source, CandidateVolume):
            f_in = f_leaf.transpose(1, 2).contiguous().transpose(1, 2)  # (B, D, P, C) storage
        assert not t_in.is_contiguous() and not f_in.is_contiguous()
    if isinstance(source, EpipolarSource):
        src = EpipolarSource(f_in, source.K, source.T_ctx_tgt, source.depth_bins)
    else:
        src = CandidateVolume(f_in, source.valid)
    outs = epipolar_cross_attention(t_in, src, p_leaf, backend=backend, return_logits=True)
    loss = sum((o.float() * wt).sum() for o, wt in zip(outs, weights))
    loss.backward()
    grads = {"t": t_leaf.grad, "features": f_leaf.grad}
    grads.update({n: getattr(p_leaf, n).grad for n in PARAM_NAMES})
    return outs, grads


def upstream(B: int, P: int, C: int, D: int, g: torch.Generator):
    return [torch.randn(*s, generator=g).to(DEVICE) for s in ((B, P, C), (B, P, D), (B, P, D))]


def assert_matches(got, want, tol: float, what: str = "", param_tol: float | None = None) -> None:
    (go, gg), (wo, wg) = got, want
    errors = {name: rel_err(a, b) for name, a, b in zip(("t_out", "attn", "logits"), go, wo)}
    errors.update({f"d{name}": rel_err(gg[name], wg[name]) for name in wg})
    limits = {k: (param_tol if param_tol is not None and k[1:] in PARAM_NAMES else tol) for k in errors}
    bad = {k: (v, limits[k]) for k, v in errors.items() if not v <= limits[k]}
    assert not bad, f"{what}: relative errors (error, limit) above the limits: {bad}"


# --- EpipolarSource: forward and backward ---------------------------------------------------


@pytest.mark.parametrize(
    "C,heads,h,w,D,tiles",
    [
        (16, 2, 5, 9, 7, None),  # the brief's shape, one bin tile
        (24, 3, 3, 5, 37, (16, 32)),  # C and H padded in the kernel; 3 / 2 bin tiles (online softmax)
        (16, 4, 3, 5, 40, (32, 16)),
    ],
)
def test_source_matches_reference(C, heads, h, w, D, tiles, monkeypatch):
    if tiles is not None:  # force several bin tiles per pixel in the forward and backward kernels
        monkeypatch.setitem(launch.OVERRIDES, "block_d_fwd", tiles[0])
        monkeypatch.setitem(launch.OVERRIDES, "block_d_bwd", tiles[1])
    g = torch.Generator().manual_seed(heads)
    B = 2
    source = make_source(B, C, h, w, D, g)
    _, valid = epipolar_coordinates(source)
    assert 0.2 < float(valid.float().mean()) < 0.9  # a real mix of valid and invalid candidates
    behind = projected_depth(source) <= 1e-3
    assert bool(behind.any())  # behind the context camera (sample 1, near bins)
    assert bool((~behind & ~valid).any())  # in front of it but out of view
    t = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    params = random_params(C, heads, g)
    weights = upstream(B, h * w, C, D, g)
    got = run_layer("triton", t, source, params, weights, noncontiguous=True)
    want = run_layer("torch", t, source, params, weights)
    assert_matches(got, want, TOL["fp32"], "EpipolarSource fp32")

def record_need_attention(monkeypatch) -> list[bool]:
    """Wrap the forward kernel: the returned list gets its ``NEED_ATTN`` at every launch."""
    flags = []
    kernel = launch.epipolar_attention_fwd_kernel

    class Recorder:
        def __getitem__(self, grid):
            def run(*args, **kwargs):
                flags.append(kwargs["NEED_ATTN"])
                return kernel[grid](*args, **kwargs)

            return run

    monkeypatch.setattr(launch, "epipolar_attention_fwd_kernel", Recorder())
    return flags


@pytest.mark.parametrize("kind", ["source", "volume"])
def test_layer_without_attention_output(kind, monkeypatch):
    """``need_attention=False`` (a stack's inner layers): attn and logits are None, t_out and every
    gradient as with them, on both backends; the forward kernel gets ``NEED_ATTN=False``."""
    g = torch.Generator().manual_seed(21)
    B, C, heads, D, h, w = 2, 16, 2, 19, 3, 5
    source = make_source(B, C, h, w, D, g)
    if kind == "volume":
        x, valid = epipolar_sample(source)
        source = CandidateVolume(x, valid)
    t = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    params = random_params(C, heads, g)
    cotangent = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    flags = record_need_attention(monkeypatch)
    results = {}
    for backend in ("triton", "torch"):
        features = source.context if kind == "source" else source.x
        t_leaf, f_leaf, p_leaf = leaves(t, features, params)
        if kind == "source":
            src = EpipolarSource(f_leaf, source.K, source.T_ctx_tgt, source.depth_bins)
        else:
            src = CandidateVolume(f_leaf, source.valid)
        t_out, attn, logits = epipolar_cross_attention(
            t_leaf, src, p_leaf, backend=backend, return_logits=True, need_attention=False
        )
        assert attn is None and logits is None
        (t_out * cotangent).sum().backward()
        results[backend] = (t_out, t_leaf.grad, f_leaf.grad, p_leaf.w_q.grad, p_leaf.w_k.grad)
    assert flags == [False]
    for got, want, name in zip(results["triton"], results["torch"], ("t_out", "dt", "dfeatures", "dW_q", "dW_k")):
        assert rel_err(got, want) <= TOL["fp32"], name



def test_merged_scatter_matches_reference(monkeypatch):
    """The backward with the atomics of consecutive same-corner bins merged (``merge_taps``)."""
    monkeypatch.setitem(launch.OVERRIDES, "merge_taps", 1)
    monkeypatch.setitem(launch.OVERRIDES, "block_d_bwd", 16)  # runs that cross a tile edge
    g = torch.Generator().manual_seed(11)
    B, C, heads, D, h, w = 2, 16, 2, 37, 4, 6
    source = make_source(B, C, h, w, D, g)
    uv, valid = epipolar_coordinates(source)  # (B, P, D, 2), (B, P, D)
    corner = torch.floor(uv[..., 1]) * w + torch.floor(uv[..., 0])
    repeats = valid[..., 1:] & valid[..., :-1] & (corner[..., 1:] == corner[..., :-1])
    assert int(repeats.sum()) > 50  # many consecutive bins share a corner: the merge is exercised
    t = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    params = random_params(C, heads, g)
    weights = upstream(B, h * w, C, D, g)
    got = run_layer("triton", t, source, params, weights)
    want = run_layer("torch", t, source, params, weights)
    assert_matches(got, want, TOL["fp32"], "merged scatter fp32")


@pytest.mark.parametrize("fuse", [1, 0], ids=["fused", "unfused"])
@pytest.mark.parametrize("kind", ["source", "volume"])
def test_fused_dots_match_reference(kind, fuse, monkeypatch):
    """The backward with its paired products fused (``fuse_dots``, the fp32 default) and not (the
    bf16 default, run here in fp32): odd sizes, C and H padded, several bin tiles, gradients of
    all three outputs (so the ``dattn`` terms run too)."""
    monkeypatch.setitem(launch.OVERRIDES, "fuse_dots", fuse)
    monkeypatch.setitem(launch.OVERRIDES, "block_d_bwd", 16)
    _layer_matches_reference(kind, 12, (2, 24, 3, 37, 3, 5), f"fuse_dots={fuse}, {kind}, fp32")


def _layer_matches_reference(kind: str, seed: int, sizes: tuple[int, ...], what: str) -> None:
    """One fp32 layer, triton vs torch, outputs and every gradient: a sampled source or a given
    volume (40 % invalid) of ``sizes = (B, C, heads, D, h, w)``."""
    g = torch.Generator().manual_seed(seed)
    B, C, heads, D, h, w = sizes
    if kind == "source":
        source = make_source(B, C, h, w, D, g)
    else:
        x = torch.randn(B, h * w, D, C, generator=g).to(DEVICE)
        source = CandidateVolume(x, (torch.rand(B, h * w, D, generator=g) > 0.4).to(DEVICE))
    t = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    params = random_params(C, heads, g)
    weights = upstream(B, h * w, C, D, g)
    got = run_layer("triton", t, source, params, weights)
    want = run_layer("torch", t, source, params, weights)
    assert_matches(got, want, TOL["fp32"], what)


@pytest.mark.parametrize("pixels", [4, 7])
@pytest.mark.parametrize("kind", ["source", "volume"])
def test_pixels_per_program_match_reference(kind, pixels, monkeypatch):
    """Several target pixels per program (``pixels_fwd``, ``pixels_bwd``), forward and backward:
    B·P = 30 is no multiple of either count, so the last program has a partial tail, and one
    program's rows cross from sample 0 into sample 1 (P = 15)."""
    monkeypatch.setitem(launch.OVERRIDES, "pixels_fwd", pixels)
    monkeypatch.setitem(launch.OVERRIDES, "pixels_bwd", pixels)
    _layer_matches_reference(kind, 13, (2, 16, 2, 19, 3, 5), f"pixels={pixels}, {kind}, fp32")


@pytest.mark.parametrize("prefetch", [0, 1])
def test_tap_prefetch_matches_reference(prefetch, monkeypatch):
    """The tap table's rows read one tile ahead or at each tile (``prefetch_taps_*``), forward and
    backward with 16-bin tiles over D = 37 bins: three tiles, the last one partial."""
    monkeypatch.setitem(launch.OVERRIDES, "prefetch_taps_fwd", prefetch)
    monkeypatch.setitem(launch.OVERRIDES, "prefetch_taps_bwd", prefetch)
    monkeypatch.setitem(launch.OVERRIDES, "block_d_fwd", 16)
    monkeypatch.setitem(launch.OVERRIDES, "block_d_bwd", 16)
    assert launch.launch_config("fwd", 37, 16, 2).prefetch_taps == bool(prefetch)
    _layer_matches_reference("source", 14, (2, 16, 2, 37, 3, 5), f"prefetch_taps={prefetch}, fp32")


@pytest.mark.parametrize("pixels", [1, 3])
def test_deterministic_context_gradient_matches_reference(pixels, monkeypatch):
    """Under ``torch.use_deterministic_algorithms`` the context gradient is summed in int64 fixed
    point (two backward passes): still the reference's gradients, through the fixed-point path."""
    calls = []
    real_scale = launch.fixed_point_scale

    def spy(dmax, terms):
        calls.append((float(dmax), terms))
        return real_scale(dmax, terms)

    monkeypatch.setattr(launch, "fixed_point_scale", spy)
    monkeypatch.setitem(launch.OVERRIDES, "pixels_bwd", pixels)
    before = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        _layer_matches_reference("source", 14, (2, 24, 3, 37, 3, 5), f"deterministic, pixels={pixels}, fp32")
    finally:
        torch.use_deterministic_algorithms(before[0], warn_only=before[1])
    assert calls and all(dmax > 0 and terms == 15 * 37 for dmax, terms in calls)


def test_fixed_point_scale_keeps_sums_in_range():
    for dmax, terms in ((1.0, 983040), (3.7e-9, 1000), (2.5e4, 7)):
        scale = float(launch.fixed_point_scale(torch.tensor([dmax]), terms))
        assert math.log2(scale).is_integer()  # a power of two: scaling is exact
        assert terms * dmax * scale <= 2.0**62 < 2 * terms * dmax * scale
    assert float(launch.fixed_point_scale(torch.zeros(1), 10)) == 1.0


def test_parse_override_checks_key_and_value():
    assert launch.parse_override("pixels_bwd=3") == ("pixels_bwd", 3)
    assert launch.parse_override("precision=ieee") == ("precision", "ieee")
    for bad, message in (("pixels=2", "KEY=VALUE"), ("fuse_dots", "KEY=VALUE"), ("fuse_dots=on", "integer")):
        with pytest.raises(ValueError, match=message):
            launch.parse_override(bad)


def test_register_cap_matches_reference_and_reaches_the_launch(monkeypatch):
    """A register cap (``maxnreg_fwd`` / ``maxnreg_bwd``) changes only the compiled code: the
    layer still matches the reference, and the launches receive the cap as a compiler option."""
    monkeypatch.setitem(launch.OVERRIDES, "maxnreg_fwd", 168)
    monkeypatch.setitem(launch.OVERRIDES, "maxnreg_bwd", 128)
    assert launch.launch_options(launch.launch_config("fwd", 128, 128, 8))["maxnreg"] == 168
    assert launch.launch_options(launch.launch_config("bwd_dattn", 128, 128, 8))["maxnreg"] == 128
    _layer_matches_reference("source", 15, (2, 16, 2, 19, 3, 5), "maxnreg, fp32")
    monkeypatch.setitem(launch.OVERRIDES, "maxnreg_fwd", 0)  # 0: no cap, not even the default
    assert "maxnreg" not in launch.launch_options(launch.launch_config("fwd", 128, 128, 8, torch.bfloat16))
    monkeypatch.setitem(launch.OVERRIDES, "maxnreg_fwd", 300)
    with pytest.raises(ValueError, match="maxnreg_fwd"):
        launch.launch_config("fwd", 128, 128, 8)


def test_register_cap_default_only_where_timed():
    """168 registers for the bf16 kernels at the timed channel widths; none in fp32 or beyond."""
    for kernel in ("fwd", "bwd", "bwd_dattn"):
        assert launch.launch_config(kernel, 128, 128, 8, torch.bfloat16).maxnreg == 168
        assert launch.launch_config(kernel, 64, 64, 8, torch.bfloat16).maxnreg == 168
        assert launch.launch_config(kernel, 128, 128, 8, torch.float32).maxnreg is None
        assert launch.launch_config(kernel, 128, 256, 8, torch.bfloat16).maxnreg is None


def test_pixels_per_program_default_and_bad_value(monkeypatch):
    assert launch.launch_config("fwd", 128, 128, 8).pixels == launch.PIXELS_DEFAULT == 1
    monkeypatch.setitem(launch.OVERRIDES, "pixels_bwd", 2)
    assert launch.launch_config("bwd_dattn", 128, 128, 8).pixels == 2
    assert launch.launch_config("fwd", 128, 128, 8).pixels == 1
    monkeypatch.setitem(launch.OVERRIDES, "pixels_fwd", -1)
    with pytest.raises(ValueError, match="pixels_fwd"):
        launch.launch_config("fwd", 128, 128, 8)


def test_fused_dots_default_only_for_the_fp32_backward_at_small_tiles(monkeypatch):
    """``fuse_dots`` is a default only where it was timed faster (``launch.FUSE_DOTS_DEFAULT``:
    the fp32 backward at 16 × 128 tiles), not at the larger tiles where it spills; an override
    still decides."""
    on = {(k, dt) for k in ("fwd", "bwd", "bwd_dattn") for dt in (torch.float32, torch.bfloat16)
          if launch.launch_config(k, 128, 128, 8, dt).fuse_dots}  # fmt: skip
    assert on == {("bwd", torch.float32), ("bwd_dattn", torch.float32)}
    assert launch.launch_config("bwd", 128, 64, 8).fuse_dots  # 32 × 64: the same tile size
    assert not launch.launch_config("bwd", 128, 512, 8).fuse_dots  # 16 × 512: four times larger
    monkeypatch.setitem(launch.OVERRIDES, "block_d_bwd", 32)
    assert not launch.launch_config("bwd", 128, 128, 8).fuse_dots
    monkeypatch.setitem(launch.OVERRIDES, "fuse_dots", 0)
    monkeypatch.delitem(launch.OVERRIDES, "block_d_bwd")
    assert not launch.launch_config("bwd_dattn", 128, 128, 8, torch.float32).fuse_dots


def test_tap_table_reproduces_the_bilinear_samples_at_the_map_edges():
    """The tap table (clamped corner + four weights) gives ``epipolar_sample``'s candidates,
    also where a candidate lies within the validity tolerance outside the map, so its corner
    (x0 = −1 or x0 = w − 1, likewise in y) is clamped; invalid candidates get corner −1."""
    from depthformer.ops.triton_backend import _source_operands, channels_last_context, geometry_rows

    def operands(context):
        return _source_operands(
            channels_last_context(context), geometry_rows(source.K, source.T_ctx_tgt), source.depth_bins
        )

    B, C, h, w = 2, 3, 3, 4
    shifts = torch.tensor([0.0005, 0.3, 1.0, 1.7, 2.5, 4.0])  # pixels moved along x and y
    # K = I and T = translation (±1, ±1, 0): u' = u ± 1 / d, so d = 1 / shift.
    K = torch.eye(3).expand(B, 3, 3)
    T = torch.eye(4).repeat(B, 1, 1)
    T[0, :2, 3], T[1, :2, 3] = 1.0, -1.0
    g = torch.Generator().manual_seed(5)
    source = EpipolarSource(
        torch.randn(B, C, h, w, generator=g).to(DEVICE), K.to(DEVICE), T.to(DEVICE), (1.0 / shifts).expand(B, -1).to(DEVICE)
    )
    uv, valid = epipolar_coordinates(source)
    corner_x = uv[..., 0].floor()
    assert ((corner_x == -1) & valid).any() and ((corner_x == w - 1) & valid).any()  # both clamps happen
    want, _ = epipolar_sample(source)  # (B, P, D, C)
    ops = operands(source.context)
    corner, weights = launch.tap_table(ops)  # (B, P, D), (B, P, 4, D)
    assert torch.equal(corner >= 0, valid)
    flat = ops.context.reshape(B, -1)  # (B, h·w·C)
    start = corner.clamp_min(0).long()[..., None] * C + torch.arange(C, device=corner.device)  # (B, P, D, C)
    got = sum(
        weights[:, :, k, :, None] * torch.gather(flat, 1, (start + offset).reshape(B, -1)).reshape(start.shape)
        for k, offset in enumerate((0, C, w * C, (w + 1) * C))
    )
    torch.testing.assert_close(got[valid], want[valid], rtol=1e-6, atol=1e-6)
    assert not weights.permute(0, 1, 3, 2)[~valid].any()
    with pytest.raises(ValueError, match="at least 2x2"):
        launch.tap_table(operands(source.context[:, :, :1]))


def test_all_invalid_sample_keeps_tokens():
    g = torch.Generator().manual_seed(3)
    B, C, H, D, h, w = 2, 16, 2, 5, 3, 4
    source = make_source(B, C, h, w, D, g, all_invalid=1)
    assert not bool(epipolar_coordinates(source)[1][1].any())
    t = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    params = random_params(C, H, g)
    weights = upstream(B, h * w, C, D, g)
    got = run_layer("triton", t, source, params, weights)
    want = run_layer("torch", t, source, params, weights)
    assert_matches(got, want, TOL["fp32"], "all-invalid sample")
    (t_out, attn, logits), grads = got
    assert torch.equal(t_out[1], t[1])  # exactly, not approximately
    assert bool((attn[1] == 0).all()) and bool((logits[1] == 0).all())
    assert bool((grads["features"][1] == 0).all())
    some = epipolar_coordinates(source)[1].any(-1)  # (B, P)
    assert bool(some[0].any())
    torch.testing.assert_close(attn.sum(-1)[some], torch.ones_like(attn.sum(-1)[some]), atol=1e-5, rtol=0)


def test_source_directional_finite_difference():
    """The kernels' gradient against the op itself (no reference autograd involved)."""
    g = torch.Generator().manual_seed(4)
    B, C, H, D, h, w = 1, 16, 2, 6, 3, 4
    source = make_source(B, C, h, w, D, g)
    t = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    params = random_params(C, H, g)
    weights = upstream(B, h * w, C, D, g)
    context = source.context.detach().clone().requires_grad_()
    t_leaf = t.clone().requires_grad_()
    w_k = params.w_k.detach().clone().requires_grad_()
    dirs = [torch.randn(x.shape, generator=g).to(DEVICE) for x in (t, context, w_k)]

    def f(t_, context_, w_k_):
        src = EpipolarSource(context_, source.K, source.T_ctx_tgt, source.depth_bins)
        outs = epipolar_cross_attention(
            t_, src, replace(params, w_k=w_k_), backend="triton", return_logits=True
        )
        return sum((o.double() * wt.double()).sum() for o, wt in zip(outs, weights))

    f(t_leaf, context, w_k).backward()
    analytic = sum(float((x.grad.double() * v.double()).sum()) for x, v in zip((t_leaf, context, w_k), dirs))
    eps = 1e-2
    with torch.no_grad():
        plus = f(*(x + eps * v for x, v in zip((t, source.context, params.w_k), dirs)))
        minus = f(*(x - eps * v for x, v in zip((t, source.context, params.w_k), dirs)))
    numeric = float(plus - minus) / (2 * eps)
    assert abs(numeric - analytic) <= TOL["fd"] * abs(analytic), (numeric, analytic)


def test_source_bfloat16():
    g = torch.Generator().manual_seed(5)
    B, C, H, D, h, w = 2, 16, 2, 7, 3, 5
    source = make_source(B, C, h, w, D, g)
    t = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    params = random_params(C, H, g)
    weights = upstream(B, h * w, C, D, g)
    bf = torch.bfloat16
    # The reference runs in fp32 on the bf16-rounded inputs: the error left is the backend's own.
    rounded = EpipolarSource(source.context.to(bf).float(), source.K, source.T_ctx_tgt, source.depth_bins)
    params_bf = replace(params, **{n: getattr(params, n).to(bf) for n in PARAM_NAMES})
    params_rounded = replace(params, **{n: getattr(params_bf, n).float() for n in PARAM_NAMES})
    bf_source = EpipolarSource(source.context.to(bf), source.K, source.T_ctx_tgt, source.depth_bins)
    got = run_layer("triton", t.to(bf), bf_source, params_bf, weights, dtype=bf)
    want = run_layer("torch", t.to(bf).float(), rounded, params_rounded, weights)
    assert got[0][1].dtype == bf and got[1]["features"].dtype == bf
    if CUDA:
        assert_matches(got, want, TOL["bf16"], "EpipolarSource bf16", param_tol=TOL["bf16_param"])
    else:
        assert_matches(got, want, TOL["bf16_cpu"], "EpipolarSource bf16 (CPU interpreter)")


# --- CandidateVolume ------------------------------------------------------------------------


def test_volume_matches_reference(monkeypatch):
    monkeypatch.setitem(launch.OVERRIDES, "block_d_fwd", 16)  # 3 and 2 bin tiles
    monkeypatch.setitem(launch.OVERRIDES, "block_d_bwd", 32)
    g = torch.Generator().manual_seed(6)
    B, P, D, C, H = 2, 10, 37, 16, 2
    x = torch.randn(B, P, D, C, generator=g).to(DEVICE)
    valid = (torch.rand(B, P, D, generator=g) > 0.4).to(DEVICE)
    valid[0, 3] = False  # a pixel without any valid candidate
    valid[1, 0] = True
    volume = CandidateVolume(x, valid)
    t = torch.randn(B, P, C, generator=g).to(DEVICE)
    params = random_params(C, H, g)
    weights = upstream(B, P, C, D, g)
    got = run_layer("triton", t, volume, params, weights, noncontiguous=True)
    want = run_layer("torch", t, volume, params, weights)
    assert_matches(got, want, TOL["fp32"], "CandidateVolume fp32")
    assert torch.equal(got[0][0][0, 3], t[0, 3])
    assert bool((got[1]["features"][~valid] == 0).all())


def test_source_and_volume_paths_agree():
    g = torch.Generator().manual_seed(7)
    B, C, H, D, h, w = 1, 16, 2, 5, 3, 4
    source = make_source(B, C, h, w, D, g)
    t = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    params = random_params(C, H, g)
    a = epipolar_cross_attention(t, source, params, backend="triton", return_logits=True)
    b = epipolar_cross_attention(
        t, CandidateVolume(*epipolar_sample(source)), params, backend="triton", return_logits=True
    )
    for x, y in zip(a, b):
        assert rel_err(x, y) <= TOL["fp32"]


# --- the memory claim -----------------------------------------------------------------------


class AllocationRecorder(TorchDispatchMode):
    """Records every tensor an op allocates (an output not aliasing an input), in elements.

    A dispatch mode sees a custom op as one call; for the ``depthformer`` ops it runs their
    Python body (``triton_backend.IMPLEMENTATIONS``) under the mode instead, so the tensors they
    allocate internally are recorded as well. Sizes are of the whole storage, in elements of
    the output's dtype.
    """

    def __init__(self, implementations: dict) -> None:
        super().__init__()
        self.implementations = implementations
        self.records: list[tuple[str, int]] = []
        self.ops_seen: set[str] = set()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func._schema.name
        self.ops_seen.add(name)
        if name in self.implementations:
            with self:
                out = self.implementations[name](*args, **kwargs)
        else:
            out = func(*args, **kwargs)
        inputs = tree_flatten((args, kwargs))[0]
        seen = {x.untyped_storage().data_ptr() for x in inputs if isinstance(x, torch.Tensor)}
        for value in tree_flatten(out)[0]:
            if isinstance(value, torch.Tensor) and value.untyped_storage().data_ptr() not in seen:
                self.records.append((name, value.untyped_storage().nbytes() // value.element_size()))
        return out


@pytest.mark.parametrize("backend", ["torch", "triton"])
def test_no_candidate_volume_is_allocated(backend):
    """Forward and backward of the EpipolarSource path allocate nothing with B·P·D·C elements.

    The reference run is the positive control: the same recorder sees its (B, P, D, C) tensors.
    """
    from depthformer.ops.triton_backend import IMPLEMENTATIONS

    g = torch.Generator().manual_seed(8)
    B, C, H, D, h, w = 1, 16, 2, 9, 3, 4  # D > H, so P·D·C exceeds the legitimate P·H·C tensors
    source = make_source(B, C, h, w, D, g)
    t = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    params = random_params(C, H, g)
    weights = upstream(B, h * w, C, D, g)
    recorder = AllocationRecorder(IMPLEMENTATIONS)
    with recorder:
        run_layer(backend, t, source, params, weights)
    volume = B * h * w * D * C
    largest = max(recorder.records, key=lambda r: r[1])
    if backend == "torch":
        assert largest[1] >= volume
        return
    assert {
        "depthformer::epipolar_source_attention_fwd",
        "depthformer::epipolar_source_attention_bwd",
    } <= set(recorder.ops_seen)
    assert any(name == "aten::empty" for name, _ in recorder.records)  # internals seen
    assert largest[1] < volume, f"{largest[0]} allocated {largest[1]} >= B·P·D·C = {volume} elements"
    # The largest tensors are per head (B, P, H, C), the tap table's weights (B, P, 4, D) or a
    # block-diagonal per-head weight (C, H·C), which does not grow with P.
    assert largest[1] <= max(B * h * w * H * C, B * h * w * 4 * D, H * C * C)


# --- registration and dispatch --------------------------------------------------------------


def test_ops_refuse_operands_of_the_wrong_layout():
    """The kernels index their operands' memory by shape: a (B, C, h, w) context, a (C, C) key
    weight or a volume of another pixel count must raise, not read out of bounds."""
    from depthformer.ops import triton_backend as tb

    g = torch.Generator().manual_seed(19)
    B, C, H, D, h, w = 1, 16, 2, 3, 3, 4
    source = make_source(B, C, h, w, D, g)
    q = torch.randn(B, h * w, C, generator=g).to(DEVICE)
    c = torch.randn(B, h * w, H, generator=g).to(DEVICE)
    w_key = torch.randn(C, C, generator=g).to(DEVICE)
    geometry = tb.geometry_rows(source.K, source.T_ctx_tgt)
    context = tb.channels_last_context(source.context)
    with pytest.raises(ValueError, match="channels_last_context"):
        tb.source_attention_fwd(source.context, geometry, source.depth_bins, q, tb.key_blocks(w_key, H), c, 1e-5)
    with pytest.raises(ValueError, match="key_blocks"):
        tb.source_attention_fwd(context, geometry, source.depth_bins, q, w_key, c, 1e-5)
    x, valid = epipolar_sample(source)
    with pytest.raises(ValueError, match=r"x \(B, P, D, C\)"):
        tb.volume_attention_fwd(x[:, 1:], valid[:, 1:], q, tb.key_blocks(w_key, H), c, 1e-5)


def test_opcheck():
    from depthformer.ops import triton_backend as tb

    g = torch.Generator().manual_seed(9)
    B, C, H, D, h, w = 1, 16, 2, 3, 2, 3
    source = make_source(B, C, h, w, D, g)
    P = h * w
    q = torch.randn(B, P, C, generator=g).to(DEVICE).requires_grad_()
    w_blocks = tb.key_blocks(torch.randn(C, C, generator=g) * 0.3, H).to(DEVICE).requires_grad_()
    c = torch.randn(B, P, H, generator=g).to(DEVICE).requires_grad_()
    context = tb.channels_last_context(source.context).detach().requires_grad_()
    geometry = tb.geometry_rows(source.K, source.T_ctx_tgt)
    args = (context, geometry, source.depth_bins, q, w_blocks, c, 1e-5)
    torch.library.opcheck(tb.source_attention_fwd, args)
    torch.library.opcheck(tb.source_attention_fwd, (*args, False))  # without the attention output
    x, valid = epipolar_sample(source)
    vargs = (x.detach().requires_grad_(), valid, q, w_blocks, c, 1e-5)
    torch.library.opcheck(tb.volume_attention_fwd, vargs)
    torch.library.opcheck(tb.volume_attention_fwd, (*vargs, False))
    s, attn, _, lse, alpha = tb.source_attention_fwd(*args)
    ds = torch.randn(s.shape, generator=g).to(DEVICE)
    detached = [a.detach() if isinstance(a, torch.Tensor) else a for a in args[:6]]
    bwd_args = (*detached, s.detach(), lse, alpha.detach(), ds)
    torch.library.opcheck(tb.source_attention_bwd, (*bwd_args, attn.detach(), None, 1e-5, True))


def test_dispatcher_picks_triton_and_names_its_implementation(monkeypatch):
    from depthformer.ops.triton_backend import epipolar_cross_attention_triton

    monkeypatch.setenv("TRITON_INTERPRET", "1")
    g = torch.Generator().manual_seed(10)
    source = make_source(1, 16, 2, 3, 3, g)
    t = torch.randn(1, 6, 16, generator=g).to(DEVICE)
    params = random_params(16, 2, g)
    chosen = _dispatch.select_backend(t, source, params, "triton")
    assert chosen.name == "triton" and chosen.load() is epipolar_cross_attention_triton
    monkeypatch.setenv(_dispatch.ENV_VAR, "triton")
    assert _dispatch.select_backend(t, source, params).name == "triton"
    if not CUDA:  # auto never picks the interpreter
        assert _dispatch.select_backend(t, source, params, "auto").name == "torch"


def test_triton_refuses_with_reasons(monkeypatch):
    g = torch.Generator().manual_seed(11)
    source = make_source(1, 16, 2, 3, 3, g)
    t = torch.randn(1, 6, 16, generator=g).to(DEVICE)
    params = random_params(16, 2, g)

    def reasons(t_, source_, params_) -> list[str]:
        with pytest.raises(BackendUnavailableError) as info:
            epipolar_cross_attention(t_, source_, params_, backend="triton")
        assert info.value.backend == "triton"
        return info.value.reasons

    f64 = replace(params, **{n: getattr(params, n).double() for n in PARAM_NAMES})
    double_source = EpipolarSource(source.context.double(), source.K, source.T_ctx_tgt, source.depth_bins)
    assert any("float32 and bfloat16" in r for r in reasons(t.double(), double_source, f64))
    assert any("candidate features have dtype" in r for r in reasons(t, double_source, params))
    assert any(
        "AttentionParams" in r and "w_q" in r
        for r in reasons(t, source, replace(params, w_q=params.w_q.double()))
    )
    one_row = EpipolarSource(source.context[:, :, :1], source.K, source.T_ctx_tgt, source.depth_bins)
    assert any("at least 2x2" in r for r in reasons(t[:, :3], one_row, params))
    if not CUDA:
        monkeypatch.delenv("TRITON_INTERPRET")
        assert any("CUDA device" in r for r in reasons(t, source, params))
    monkeypatch.setattr(_dispatch, "triton_import_problem", lambda: "the triton package is not installed")
    assert "the triton package is not installed" in reasons(t, source, params)
    with pytest.raises(BackendUnavailableError, match="not installed"):
        epipolar_cross_attention(t, source, params, backend="triton")


def test_import_problem_names_a_missing_package(monkeypatch):
    import importlib.util

    _dispatch.forget_triton_probe()
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a, **k: None)
    try:
        assert _dispatch.triton_import_problem() == "the triton package is not installed"
    finally:
        monkeypatch.undo()
        _dispatch.forget_triton_probe()
    assert _dispatch.triton_import_problem() is None


# --- the model end to end -------------------------------------------------------------------


def poison_new_buffers(monkeypatch) -> None:
    """``torch.empty``, ``empty_like`` and ``Tensor.new_empty`` return NaN (floats) or -2³⁰
    (integers) instead of whatever memory held: a kernel that reads a buffer before writing it
    then shows. On the CPU fresh memory is often zeros, so such a read could pass here and fail on
    a GPU."""

    def poisoned(make):
        def wrapper(*args, **kwargs):
            out = make(*args, **kwargs)
            return out.fill_(float("nan") if out.is_floating_point() else -(2**30)) if out.numel() else out

        return wrapper

    monkeypatch.setattr(torch, "empty", poisoned(torch.empty))
    monkeypatch.setattr(torch, "empty_like", poisoned(torch.empty_like))
    monkeypatch.setattr(torch.Tensor, "new_empty", poisoned(torch.Tensor.new_empty))


@pytest.mark.parametrize("poison", [False, True], ids=["", "poisoned_buffers"])
@pytest.mark.parametrize("mode", ["target", "none", "candidates"])
def test_transformer_end_to_end(mode, poison, monkeypatch):
    """Three layers against the reference; only the last one asks its kernel for the attention.
    ``poisoned_buffers``: with every new buffer NaN, no kernel reads one it has not written."""
    from depthformer.models.attention import EpipolarTransformer

    if poison:
        poison_new_buffers(monkeypatch)

    g = torch.Generator().manual_seed(12)
    B, C, H, D, h, w = 2, 16, 2, 5, 3, 4
    source = make_source(B, C, h, w, D, g)
    target = torch.randn(B, C, h, w, generator=g).to(DEVICE)
    torch.manual_seed(0)
    model = EpipolarTransformer(C, H, layers=3, self_attention=mode, candidate_heads=2, chunk_size=5).to(
        DEVICE
    )
    flags = record_need_attention(monkeypatch)

    def run(backend):
        model.zero_grad()
        context = source.context.clone().requires_grad_()
        src = EpipolarSource(context, source.K, source.T_ctx_tgt, source.depth_bins)
        out = model(target, src, backend=backend)
        (out.attention * out.attention.detach().roll(1, 1)).sum().add(out.tokens.square().mean()).backward()
        grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
        return out, context.grad, grads

    got, want = run("triton"), run("torch")
    if mode == "candidates":
        # per chunk of 5 of the 24 pixels: the forward, then in the backward the chunk's
        # recomputation, whose last layer is differentiated at once, and the other layers' own
        chunks = math.ceil(B * h * w / 5)
        assert flags[: 3 * chunks] == [False, False, True] * chunks
        assert flags[3 * chunks :] == [False, False, True, False, False] * chunks
    else:
        assert flags == [False, False, True]
    for name in ("attention", "logits", "tokens"):
        assert rel_err(getattr(got[0], name), getattr(want[0], name)) <= TOL["fp32"], name
    assert torch.equal(got[0].valid, want[0].valid)
    assert rel_err(got[1], want[1]) <= TOL["fp32"]
    assert got[2].keys() == want[2].keys()
    # Some gradients vanish in exact arithmetic (k.bias only shifts each head's logits); they are
    # compared on the scale of the largest gradient instead of their own.
    floor = 1e-2 * max(float(grad.abs().max()) for grad in want[2].values())
    for name, grad in want[2].items():
        scale = max(float(grad.abs().max()), floor)
        assert float((got[2][name] - grad).abs().max()) <= TOL["fp32"] * scale, name


@pytest.mark.parametrize("chunk", [4, 11])
def test_chunked_candidate_stack_matches_unchunked(chunk):
    """The candidate stack per chunk of pixels on the triton backend (every cross layer on the
    chunk's volume, recomputed in backward) against all layers on all pixels, forward and every
    gradient."""
    from depthformer.models.attention import EpipolarTransformer

    g = torch.Generator().manual_seed(13)
    B, C, H, D, h, w = 2, 12, 3, 7, 3, 5
    source = make_source(B, C, h, w, D, g)
    target = torch.randn(B, C, h, w, generator=g).to(DEVICE)

    def run(chunk_size):
        torch.manual_seed(0)
        model = EpipolarTransformer(C, H, layers=3, candidate_heads=H, chunk_size=chunk_size).to(DEVICE)
        context = source.context.clone().requires_grad_()
        src = EpipolarSource(context, source.K, source.T_ctx_tgt, source.depth_bins)
        out = model(target, src, backend="triton")
        (out.attention * out.attention.detach().roll(1, 1)).sum().add(out.tokens.square().mean()).backward()
        return out, context.grad, {n: p.grad for n, p in model.named_parameters() if p.grad is not None}

    got, want = run(chunk), run(None)
    for name in ("attention", "logits", "tokens"):
        assert rel_err(getattr(got[0], name), getattr(want[0], name)) <= TOL["fp32"], name
    assert rel_err(got[1], want[1]) <= TOL["fp32"]
    assert got[2].keys() == want[2].keys()
    floor = 1e-2 * max(float(grad.abs().max()) for grad in want[2].values())
    for name, grad in want[2].items():
        scale = max(float(grad.abs().max()), floor)
        assert float((got[2][name] - grad).abs().max()) <= TOL["fp32"] * scale, name


@pytest.mark.parametrize("mode", ["target", "candidates"])
@pytest.mark.parametrize("backend", ["triton", "torch"])
def test_transformer_on_an_empty_batch(backend, mode):
    """B = 0 (e.g. the last, empty shard of a split): empty outputs of the right shapes and a
    backward that runs, on both backends (the reference's point transforms once reshaped to -1)."""
    from depthformer.models.attention import EpipolarTransformer

    B, C, h, w, D = 0, 16, 3, 4, 5
    context = torch.randn(B, C, h, w, device=DEVICE, requires_grad=True)
    source = EpipolarSource(
        context, torch.eye(3, device=DEVICE).expand(B, 3, 3), torch.eye(4, device=DEVICE).expand(B, 4, 4),
        torch.linspace(1.0, 10.0, D, device=DEVICE).expand(B, D),
    )  # fmt: skip
    target = torch.randn(B, C, h, w, device=DEVICE, requires_grad=True)
    model = EpipolarTransformer(C, 2, layers=2, self_attention=mode, candidate_heads=2).to(DEVICE)
    out = model(target, source, backend=backend)
    assert out.attention.shape == out.logits.shape == out.valid.shape == (0, D, h, w)
    assert out.tokens.shape == (0, C, h, w)
    (out.tokens.sum() + out.attention.sum()).backward()
    assert context.grad.shape == context.shape and target.grad.shape == target.shape


def test_transformer_under_autocast_matches_reference():
    """Mixed-precision training runs the layer under ``torch.autocast``: its inputs are cast to
    bf16 like an autocast op's, and the triton wrapper's dense parts stay fp32 (autocast once
    turned its effective queries into bf16, which the kernels' ``tl.dot`` refused)."""
    from depthformer.models.attention import EpipolarTransformer

    g = torch.Generator().manual_seed(13)
    B, C, H, D, h, w = 2, 16, 2, 5, 3, 4
    source = make_source(B, C, h, w, D, g)
    target = torch.randn(B, C, h, w, generator=g).to(DEVICE)
    torch.manual_seed(0)
    model = EpipolarTransformer(C, H, layers=2, self_attention="target").to(DEVICE)
    with torch.no_grad():
        want = model(target, source, backend="torch")
    with torch.autocast(DEVICE, dtype=torch.bfloat16):
        # bf16 tokens beside fp32 parameters, as a conv under autocast hands them over (the
        # dispatcher once refused this mix instead of casting like an autocast op).
        got = model(target.to(torch.bfloat16), source, backend="triton")
        (got.tokens.float().square().mean() + got.attention.float().sum()).backward()
    assert rel_err(got.attention.float(), want.attention) <= 5e-2
    assert rel_err(got.tokens.float(), want.tokens) <= 5e-2


def test_transformer_under_torch_compile_matches_eager():
    """``torch.compile`` traces the stack around the opaque custom ops (their fake kernels give
    the shapes) without a graph break, and the compiled forward and backward equal eager ones.
    ``bench_attention.py --compile`` times this path on the GPU."""
    import torch._dynamo

    from depthformer.models.attention import EpipolarTransformer

    g = torch.Generator().manual_seed(14)
    B, C, H, D, h, w = 1, 16, 2, 5, 3, 4
    source = make_source(B, C, h, w, D, g)
    target = torch.randn(B, C, h, w, generator=g).to(DEVICE).requires_grad_()
    torch.manual_seed(0)
    model = EpipolarTransformer(C, H, layers=2, self_attention="target").to(DEVICE)

    def run(t, context):
        src = EpipolarSource(context, source.K, source.T_ctx_tgt, source.depth_bins)
        return model(t, src, backend="triton").attention

    def grads(fn):
        model.zero_grad()
        target.grad = None
        context = source.context.clone().requires_grad_()
        out = fn(target, context)
        (out * out.detach().roll(1, 1)).sum().backward()
        return out.detach(), target.grad.clone(), context.grad.clone(), model.cross[0].q.weight.grad.clone()

    want = grads(run)
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    got = grads(torch.compile(run))
    breaks = torch._dynamo.utils.counters["graph_break"]
    assert not breaks, "graph breaks:\n" + "\n\n".join(f"{count}x {reason}" for reason, count in breaks.items())
    for a, b in zip(got, want, strict=True):
        assert rel_err(a, b) <= TOL["fp32"]


def test_import_probe_is_a_constant_under_torch_compile():
    """The probe's ``importlib`` calls are ones dynamo will not trace (torch 2.11 broke every
    layer's graph there): the compiled dispatch must take its answer as a constant, even when the
    first probe of the process happens while tracing. The CPU's torch 2.13 traces the probe either
    way, so this test fails only on a torch like the GPU machine's (device_attention_check.sh runs it there)."""
    _dispatch.forget_triton_probe()
    try:
        compiled = torch.compile(lambda x: x + float(_dispatch.triton_import_problem() is None), fullgraph=True)
        assert torch.equal(compiled(torch.zeros(3)), torch.ones(3))
    finally:
        _dispatch.forget_triton_probe()


@pytest.mark.parametrize("dtype", [None, torch.bfloat16], ids=["fp32", "bf16_autocast"])
def test_folded_weights_change_nothing(dtype):
    """A layer given its weights folded once (what the chunked stack does) computes exactly what it
    computes folding them itself, in fp32 and under bf16 autocast, outputs and gradients."""
    from depthformer.models.attention import EpipolarCrossAttention

    g = torch.Generator().manual_seed(21)
    B, C, H, D, P = 1, 16, 2, 5, 7
    torch.manual_seed(0)
    layer = EpipolarCrossAttention(C, H).to(DEVICE)
    x = torch.randn(B, P, D, C, generator=g).to(DEVICE)
    valid = torch.rand(B, P, D, generator=g).to(DEVICE) > 0.2
    t = torch.randn(B, P, C, generator=g).to(DEVICE)

    def run(folded: bool):
        layer.zero_grad()
        with torch.autocast(DEVICE, dtype=dtype or torch.bfloat16, enabled=dtype is not None):
            params = layer.folded_params(DEVICE) if folded else None
            out, attn, logits = layer(t, CandidateVolume(x, valid), "triton", return_logits=True, params=params)
        (out.float().square().sum() + (attn.float() * logits.float()).sum()).backward()
        return [out, attn, logits] + [p.grad.clone() for p in layer.parameters()]

    for got, want in zip(run(True), run(False), strict=True):
        assert torch.equal(got, want)

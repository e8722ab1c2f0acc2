"""The ``cuda`` backend (the compiled extension, ``csrc/``) against the reference (docs/design.md: backends).

The cases, the comparison and the tolerances are those of the Triton backend's GPU tests, defined
once in :mod:`depthformer.testing`: the full default shape (B=1, C=128, 8 heads, D=128, 48×160),
odd shapes over several batches and poses, out-of-view and behind-camera candidates, a sample with
no valid candidate, non-contiguous inputs, a ``CandidateVolume``, layers without the attention
output; forward and every gradient in fp32 (TF32 off) and bf16; ``torch.library.opcheck`` on the
four operators; ``torch.compile`` of a layer with ``fullgraph=True`` (no graph break).

The GPU tests skip, with the reason, without a CUDA device or without the extension (a CPU build
of torch, or no ``depthformer._C`` and no ``DEPTHFORMER_JIT=1``). The refusals run everywhere.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from depthformer import testing as cases
from depthformer.ops import _dispatch, epipolar_cross_attention
from depthformer.ops._extension import extension_status


def _skip_reason() -> str | None:
    if not torch.cuda.is_available():
        return "needs a CUDA GPU (torch.cuda.is_available() is False)"
    status = extension_status()  # JIT-builds here with DEPTHFORMER_JIT=1
    if status.module is None:
        return f"the CUDA extension is {status.state}: {status.detail}"
    return None


_SKIP = _skip_reason()
requires_extension = pytest.mark.skipif(_SKIP is not None, reason=_SKIP or "")


@pytest.fixture
def exact_fp32():
    """TF32 off for the test (the fp32 reference must be true fp32), restored afterwards."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


# --- refusals (any machine) --------------------------------------------------------------------


def _cpu_inputs(C=16, heads=2, dtype=torch.float32):
    case = replace(cases.CASES_BY_NAME["small_heads2"], C=C, heads=heads)
    t, source, params, _ = cases.make_inputs(case, "cpu")
    cast = {n: getattr(params, n).to(dtype) for n in cases.PARAM_NAMES}
    return t.to(dtype), replace(source, context=source.context.to(dtype)), replace(params, **cast)


def test_cuda_refusals_name_every_reason():
    t, source, params = _cpu_inputs()
    reasons = _dispatch._cuda_check(t, source, params)
    assert any("not on a CUDA device" in r for r in reasons)
    if torch.version.cuda is None:
        assert any("torch is a CPU build" in r for r in reasons), reasons
    t5, source5, params5 = _cpu_inputs(C=18, heads=2)
    assert any("four channels at a time" in r for r in _dispatch._cuda_check(t5, source5, params5))
    t17, source17, params17 = _cpu_inputs(C=68, heads=17)
    assert any("heads=17 > 16" in r for r in _dispatch._cuda_check(t17, source17, params17))
    t64, source64, params64 = _cpu_inputs(dtype=torch.float64)
    assert any("float32 and bfloat16" in r for r in _dispatch._cuda_check(t64, source64, params64))


def test_cuda_refuses_a_context_gradient_under_deterministic_algorithms():
    """Its context gradient is a sum of fp32 atomics: under deterministic algorithms it refuses
    (``auto`` then picks the Triton backend, whose fixed-point sum is reproducible)."""
    t, source, params = _cpu_inputs()
    source = replace(source, context=source.context.requires_grad_())
    saved = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        reasons = _dispatch._cuda_check(t, source, params)
    finally:
        torch.use_deterministic_algorithms(saved)
    assert any("deterministic" in r for r in reasons)
    assert not any("deterministic" in r for r in _dispatch._cuda_check(t, source, params))


def test_shared_memory_bound_refuses_oversized_states():
    assert _dispatch.cuda_shared_bytes(128, 128, 8) < 48 * 1024
    assert _dispatch.cuda_shared_bytes(1024, 512, 16) > _dispatch.CUDA_MAX_SHARED_BYTES


# --- on a GPU with the extension ---------------------------------------------------------------


@pytest.mark.gpu
@requires_extension
@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
@pytest.mark.parametrize("case", cases.CASES, ids=lambda c: c.name)
def test_cuda_matches_reference(case, dtype, exact_fp32):
    """Every tensor within TOL, except the measured bf16 misses of ``KNOWN_BF16_MISSES``, held to
    the error of the reference itself run in bf16 on the same inputs."""
    result = cases.parity(case, dtype, "cuda", reference_in_dtype=True, backend="cuda")
    bad = {k: (f"{error:.2e}", limit) for k, (error, limit) in cases.over_limits(result).items()}
    assert not bad, f"{case.name} {dtype}: relative errors (error, limit) above the limits: {bad}"
    if case.all_invalid is not None:
        checks = result["stats"]["all_invalid_sample"]
        assert checks["reference_valid_fraction"] == 0.0, checks
        assert checks["t_out_equals_t"], "the all-invalid sample's tokens must pass through exactly"
        assert checks["attn_zero"] and checks["logits_zero"], checks
        assert checks["d_features_zero"], checks


# Shapes at the kernels' limits, on odd_batch2's grid and poses: the most heads (16), channel
# counts that are not a multiple of the vector width per lane or reach the 512 bound, one and
# three bins (fewer valid bins than lanes in a group), features far from zero mean.
_ODD = cases.CASES_BY_NAME["odd_batch2"]
LIMIT_CASES = [
    replace(_ODD, name="heads16", C=64, heads=16),
    *[replace(_ODD, name=f"C{C}", C=C, heads=4) for C in (20, 36, 500, 512)],
    *[replace(_ODD, name=f"D{D}", D=D) for D in (1, 3)],
    replace(_ODD, name="volume_D3", D=3, volume=True),
    replace(_ODD, name="volume_heads16", C=64, heads=16, volume=True),
    # features far from zero mean: the kernels' LayerNorm moments must keep their precision
    replace(_ODD, name="offset100", offset=100.0),
    replace(_ODD, name="offset30_C512", C=512, heads=16, offset=30.0),
    replace(_ODD, name="volume_offset100", volume=True, offset=100.0),
]


@pytest.mark.gpu
@requires_extension
@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
@pytest.mark.parametrize("case", LIMIT_CASES, ids=lambda c: c.name)
def test_cuda_matches_reference_at_the_limits(case, dtype, exact_fp32):
    result = cases.parity(case, dtype, "cuda", backend="cuda")
    bad = {k: (f"{error:.2e}", limit) for k, (error, limit) in cases.over_limits(result).items()}
    assert not bad, f"{case.name} {dtype}: relative errors (error, limit) above the limits: {bad}"


@pytest.mark.gpu
@requires_extension
@pytest.mark.parametrize("name", ["default", "volume"])
def test_cuda_bf16_is_reproducible_but_for_the_context_atomics(name):
    """The warps' partial sums are added in a fixed order: two bf16 runs agree bitwise in every
    output and gradient, except a source's context gradient (a sum of fp32 atomics)."""
    case = cases.CASES_BY_NAME[name]
    t, source, params, weights = cases.make_inputs(case, "cuda")
    first = cases.run_layer("cuda", t, source, params, weights, torch.bfloat16)
    second = cases.run_layer("cuda", t, source, params, weights, torch.bfloat16)
    atomics = set() if case.volume else {"features"}
    differ = [
        k for part in (0, 1) for k in first[part]
        if k not in atomics and not torch.equal(first[part][k], second[part][k])
    ]  # fmt: skip
    assert not differ, f"{name}: not bitwise reproducible in bf16: {differ}"


@pytest.mark.gpu
@requires_extension
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16], ids=["fp32", "bf16"])
def test_cuda_reads_a_context_that_starts_off_alignment(dtype, exact_fp32):
    """A channels-last context that is a view one element into its storage (so its start is not
    aligned for the kernels' vector loads) gives the same outputs and gradients as an aligned one."""
    case = cases.CASES_BY_NAME["small_heads2"]
    t, source, params, weights = cases.make_inputs(case, "cuda")
    context = source.context.to(dtype)
    B, C, h, w = context.shape
    storage = torch.empty(B * C * h * w + 1, dtype=dtype, device=context.device)
    shifted = storage[1:].view(B, h, w, C)
    shifted.copy_(context.permute(0, 2, 3, 1))
    offset = replace(source, context=shifted.permute(0, 3, 1, 2))
    assert offset.context.data_ptr() % 8 != 0
    want = cases.run_layer("cuda", t, replace(source, context=context), params, weights, dtype)
    got = cases.run_layer("cuda", t, offset, params, weights, dtype)
    for part in (0, 1):
        for k in want[part]:
            if part == 1 and k == "features":  # a sum of fp32 atomics: equal up to their order
                limit = 1e-2 if dtype == torch.bfloat16 else 1e-5
                assert cases.rel_err(got[1][k], want[1][k]) < limit, k
            else:
                assert torch.equal(got[part][k], want[part][k]), k


@pytest.mark.gpu
@requires_extension
def test_cuda_volume_gradient_is_reproducible(exact_fp32):
    """A volume's gradient is stored per candidate (no atomics): two backward passes agree bitwise."""
    case = cases.CASES_BY_NAME["volume"]
    t, source, params, weights = cases.make_inputs(case, "cuda")
    first = cases.run_layer("cuda", t, source, params, weights, torch.float32)[1]
    second = cases.run_layer("cuda", t, source, params, weights, torch.float32)[1]
    assert all(torch.equal(first[k], second[k]) for k in ("features", "t"))


@pytest.mark.gpu
@requires_extension
def test_cuda_layer_allocates_no_candidate_volume(exact_fp32):
    """Peak memory of a forward and backward at the default shape is in the per-pixel-state class:
    a few (B, P, H, C) fp32 tensors (s, its gradient, q̃ and dq̃ rebuilt in the backward), far
    below one P·D·C fp32 tensor (the reference's candidate volume)."""
    case = cases.CASES_BY_NAME["default"]
    t, source, params, weights = cases.make_inputs(case, "cuda")
    cases.run_layer("cuda", t, source, params, weights, torch.float32)  # warm-up (cuBLAS workspaces)
    torch.cuda.synchronize()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    cases.run_layer("cuda", t, source, params, weights, torch.float32)
    torch.cuda.synchronize()
    peak = torch.cuda.max_memory_allocated() - base
    volume_bytes = case.B * case.h * case.w * case.D * case.C * 4
    state_bytes = case.B * case.h * case.w * case.heads * case.C * 4
    assert peak < 8 * state_bytes and peak < volume_bytes / 2, (peak, state_bytes, volume_bytes)


@pytest.fixture(scope="module")
def opcheck_inputs():
    return cases.cuda_opcheck_inputs("cuda")


_OPCHECK_UTILS = [
    *cases.OPCHECK_UTILS,
    *(pytest.param(u, marks=pytest.mark.slow) for u in cases.OPCHECK_SLOW_UTILS),
]
_OPS = [
    "cuda_source_attention_fwd",
    "cuda_volume_attention_fwd",
    "cuda_source_attention_bwd",
    "cuda_volume_attention_bwd",
]


@pytest.mark.gpu
@requires_extension
@pytest.mark.parametrize("util", _OPCHECK_UTILS)
@pytest.mark.parametrize("op_name", _OPS)
def test_cuda_opcheck(op_name, util, opcheck_inputs):
    assert set(opcheck_inputs) == set(_OPS)
    op, args = opcheck_inputs[op_name]
    torch.library.opcheck(op, args, test_utils=(util,))


@pytest.mark.gpu
@requires_extension
@pytest.mark.parametrize("volume", [False, True], ids=["source", "volume"])
def test_cuda_layer_compiles_without_graph_breaks(volume, exact_fp32):
    """``torch.compile(fullgraph=True)`` of a layer's forward and backward: any graph break is an
    error; the compiled outputs and gradients equal the eager ones to fp32 rounding."""
    case = replace(cases.CASES_BY_NAME["small_heads2"], volume=volume)
    t, source, params, weights = cases.make_inputs(case, "cuda")
    features = source.x if volume else source.context
    leaves = [t.detach().requires_grad_(), features.detach().requires_grad_()]

    def layer(t_in, f_in):
        src = replace(source, x=f_in) if volume else replace(source, context=f_in)
        t_out, attn = epipolar_cross_attention(t_in, src, params, backend="cuda")
        return (t_out * weights[0]).sum() + (attn * weights[1]).sum()

    torch._dynamo.reset()
    compiled = torch.compile(layer, fullgraph=True)
    got = compiled(*leaves)
    got_grads = torch.autograd.grad(got, leaves)
    want = layer(*leaves)
    want_grads = torch.autograd.grad(want, leaves)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    for g, w in zip(got_grads, want_grads):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-5)

"""The Triton backend against the reference on a CUDA GPU (docs/design.md: backends).

The cases, the comparison and the tolerances are those of the GPU acceptance benchmark, defined
once in :mod:`depthformer.testing`: the full default shape (B=1, C=128, 8 heads, D=128,
48×160), batch 2 and 3 with a different pose per sample, out-of-view and behind-camera
candidates, a sample with no valid candidate (its tokens must pass through exactly),
non-contiguous inputs, a ``CandidateVolume``; forward and every gradient, fp32 (TF32 off, 1e-4)
and bf16 (against the fp32 reference on the same bf16-rounded inputs, 5e-3; parameter
gradients 1e-2); and ``torch.library.opcheck`` on the four custom ops at a small shape.

Skipped without a CUDA GPU, and under ``TRITON_INTERPRET`` (the CPU interpreter would take
hours at these shapes; ``test_triton_attention.py`` covers it at tiny ones). The tests of the
cases' geometry and of the comparison's bookkeeping run everywhere.
"""

from __future__ import annotations

import importlib.util
import os

import pytest
import torch

from depthformer import testing as cases

INTERPRETED = os.environ.get("TRITON_INTERPRET", "0") not in ("", "0")
_SKIP = (
    "needs a CUDA GPU" if not torch.cuda.is_available()
    else "TRITON_INTERPRET is set (the interpreter is tested at tiny shapes elsewhere)" if INTERPRETED
    else "the triton package is not installed" if importlib.util.find_spec("triton") is None
    else None
)  # fmt: skip
requires_gpu = pytest.mark.skipif(_SKIP is not None, reason=_SKIP or "")


@pytest.fixture
def exact_fp32():
    """TF32 off for the test (the fp32 reference must be true fp32), restored afterwards."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


def test_cases_cover_the_edge_cases():
    """The cases' geometry (no kernel, runs on CPU): each exercises what its name says."""
    by_name = cases.CASES_BY_NAME
    default = by_name["default"]
    assert (default.B, default.C, default.heads, default.D, default.h, default.w) == (1, 128, 8, 128, 48, 160)
    for case in cases.CASES:
        if case.volume:
            continue
        g = torch.Generator().manual_seed(0)
        source = cases.make_source(case, "cpu", g)
        stats = cases.candidate_stats(source)
        if case.B > 1:  # a different pose per sample
            T = source.T_ctx_tgt
            assert all(not torch.equal(T[0], T[b]) for b in range(1, case.B)), case.name
        if not case.name.startswith("default"):  # behind the camera and in front but out of view, both present
            assert stats["behind_camera_fraction"] > 0 and stats["out_of_view_fraction"] > 0, case.name
        for b, fraction in enumerate(stats["per_sample_valid_fraction"]):
            if b == case.all_invalid:
                assert fraction == 0.0, f"{case.name}: sample {b} should have no valid candidate"
            else:
                assert fraction > 0.2, f"{case.name}: sample {b} valid fraction {fraction}"
    assert any(c.all_invalid is not None for c in cases.CASES)
    assert any(c.noncontiguous for c in cases.CASES) and any(c.volume for c in cases.CASES)
    assert any(c.B == 3 and c.all_invalid is None for c in cases.CASES)
    assert any(not c.need_attention and c.volume for c in cases.CASES) and any(not c.need_attention for c in cases.CASES if not c.volume)



@pytest.mark.parametrize("volume", [False, True], ids=["source", "volume"])
def test_parity_record_of_a_layer_without_attention(volume):
    """The parity record of ``need_attention=False`` cases (a stack's every layer but the last):
    only ``t_out`` and the gradients, compared on the device at hand (the interpreter on a CPU)."""
    from dataclasses import replace

    case = replace(cases.CASES_BY_NAME["small_heads2"], name="small_t_out_only", volume=volume, need_attention=False)
    result = cases.parity(case, "fp32", "cuda" if torch.cuda.is_available() else "cpu")
    assert result["ok"], result["max_rel_err"]
    assert "attn" not in result["max_rel_err"] and "t_out" in result["max_rel_err"] and "d_features" in result["max_rel_err"]

def test_over_limits_holds_a_known_miss_to_the_bf16_reference():
    """A known bf16 miss passes below the bf16 reference's error and fails above it; any other
    tensor, and the same tensor of another case or dtype, is held to TOL."""
    (name, tensor), _ = next(iter(cases.KNOWN_BF16_MISSES.items()))
    limits = cases.limits_for("bf16", ["t_out", tensor])

    def record(case, dtype, error, reference):
        return {"case": {"name": case}, "dtype": dtype, "max_rel_err": {"t_out": 1e-3, tensor: error},
                "limits": limits, "stats": {"reference_bf16_max_rel_err": {tensor: reference}}}

    bar = limits[tensor]
    assert cases.over_limits(record(name, "bf16", 1.1 * bar, 1.3 * bar)) == {}
    assert set(cases.over_limits(record(name, "bf16", 1.4 * bar, 1.3 * bar))) == {tensor}
    assert set(cases.over_limits(record("odd_batch2", "bf16", 1.1 * bar, 1.3 * bar))) == {tensor}
    assert set(cases.over_limits(record(name, "fp32", 1.1 * bar, 1.3 * bar))) == {tensor}
    worse = record(name, "bf16", 1.1 * bar, 1.3 * bar)
    worse["max_rel_err"]["t_out"] = 2 * limits["t_out"]
    assert set(cases.over_limits(worse)) == {"t_out"}


def test_b_k_gradient_without_attention_is_judged_on_the_parameter_scale():
    """Without the attention outputs the key bias's gradient vanishes: noise of 1e-6 against
    parameter gradients of order 1 is no error, while a real gradient of 1e-2 is one."""
    want = {n: torch.zeros(4) for n in cases.PARAM_NAMES}
    want["w_q"] = torch.ones(4)
    want["b_k"] = torch.full((4,), 1e-9)
    noise = dict(want, b_k=torch.full((4,), 1e-6))
    wrong = dict(want, b_k=torch.full((4,), 1e-2))
    assert cases._b_k_error(noise, want, need_attention=False) < 1e-5
    assert cases._b_k_error(wrong, want, need_attention=False) > cases.TOL["fp32"]
    assert cases._b_k_error(noise, want, need_attention=True) > 1e-5  # with logits: 1 % floor


@pytest.mark.gpu
@requires_gpu
@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
@pytest.mark.parametrize("case", cases.CASES, ids=lambda c: c.name)
def test_triton_matches_reference(case, dtype, exact_fp32):
    """Every tensor within TOL, except the measured bf16 misses of ``KNOWN_BF16_MISSES``, which
    must stay below the error of the reference itself run in bf16 on the same inputs."""
    result = cases.parity(case, dtype, "cuda", reference_in_dtype=True)
    bad = {k: (f"{error:.2e}", limit) for k, (error, limit) in cases.over_limits(result).items()}
    assert not bad, f"{case.name} {dtype}: relative errors (error, limit) above the limits: {bad}"
    if case.all_invalid is not None:
        checks = result["stats"]["all_invalid_sample"]
        # First that the sample really has no valid candidate in the reference, then exactness.
        assert checks["reference_valid_fraction"] == 0.0, checks
        assert checks["t_out_equals_t"], "the all-invalid sample's tokens must pass through exactly"
        assert checks["attn_zero"] and checks["logits_zero"], checks
        assert checks["d_features_zero"], checks


@pytest.mark.gpu
@requires_gpu
@pytest.mark.parametrize("dtype", ["fp32", "bf16"])
@pytest.mark.parametrize("name", ["default", "volume"])
def test_fused_dots_backward_matches_reference(name, dtype, exact_fp32, monkeypatch):
    """The backward's ``fuse_dots`` launch option at the full default shape and on a volume."""
    from depthformer.kernels import launch

    monkeypatch.setitem(launch.OVERRIDES, "fuse_dots", 1)
    result = cases.parity(cases.CASES_BY_NAME[name], dtype, "cuda", reference_in_dtype=True)
    bad = {k: (f"{error:.2e}", limit) for k, (error, limit) in cases.over_limits(result).items()}
    assert not bad, f"fuse_dots {name} {dtype}: relative errors (error, limit) above the limits: {bad}"


@pytest.fixture(scope="module")
def opcheck_inputs():
    return cases.opcheck_inputs("cuda")


_OPCHECK_UTILS = [
    *cases.OPCHECK_UTILS,
    *(pytest.param(u, marks=pytest.mark.slow) for u in cases.OPCHECK_SLOW_UTILS),
]
_OPS = [
    "epipolar_source_attention_fwd",
    "candidate_volume_attention_fwd",
    "epipolar_source_attention_bwd",
    "candidate_volume_attention_bwd",
]


@pytest.mark.gpu
@requires_gpu
@pytest.mark.parametrize("util", _OPCHECK_UTILS)
@pytest.mark.parametrize("op_name", _OPS)
def test_opcheck(op_name, util, opcheck_inputs):
    assert set(opcheck_inputs) == set(_OPS)
    op, args = opcheck_inputs[op_name]
    torch.library.opcheck(op, args, test_utils=(util,))

"""Builders shared by the tests and the benchmarks: tiny configs and models, attention inputs,
and the parity check of a backend against the reference.

Memory (:func:`saved_tensor_bytes`): the bytes autograd keeps for a backward, device-independent.

Configs and models (:func:`tiny_config`, :func:`tiny_model`, :func:`short_synthetic`): the
packaged ``tiny.yaml`` (64×192, C=16, D=16, two layers, synthetic scenes) with a few overrides,
small enough for CPU tests.

Attention inputs and parity (:class:`Case`, :func:`make_inputs`, :func:`parity`): one
definition of the inputs, the comparison and the tolerances of the fused backends' checks,
used by the GPU tests (``tests/kernels/test_triton_gpu.py``) and the GPU acceptance benchmark.
Relative error = ``max |got − want| / max |want|`` over a tensor. The bf16 comparison runs the
fp32 reference on the same bf16-rounded inputs, so the error left is the backend's own (not the
rounding of the inputs, which both sides share).

Geometry of :func:`make_inputs` (``T_ctx_tgt`` per sample ``b``, SID-like bins 0.1–100 m):

* even ``b``: forward drive (context camera 1 m behind, ``t_z = +1``), a small yaw and a sideways
  drift: every candidate is in front of the context camera, near ones leave the image;
* odd ``b``: the context camera 2 m *ahead* (``t_z = −2``): bins nearer than ~2 m are behind it;
* ``Case.all_invalid``: that sample is turned by 180° about the vertical axis
  (``R = diag(−1, 1, −1)``) *and* moved so the target is behind it (``t_z = −1``): the projected
  depth ``−d − 1 < 0`` for every bin ``d > 0``, so no candidate of that sample is valid.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path

import torch

from depthformer.config import Config, load_config
from depthformer.geometry import MIN_PROJECTED_DEPTH
from depthformer.models.depthformer import DepthFormer
from depthformer.models.factory import build_model
from depthformer.ops.common import PARAM_TENSOR_NAMES, AttentionParams, CandidateVolume, EpipolarSource
from depthformer.ops.epipolar_attention import epipolar_cross_attention
from depthformer.ops.reference import epipolar_coordinates, epipolar_sample

# --- memory ----------------------------------------------------------------------------------


@contextlib.contextmanager
def saved_tensor_bytes(exclude: Iterable[torch.Tensor] = ()) -> Iterator[dict[str, int]]:
    """Count what autograd saves for the backward of the operations run inside the block.

    Each storage is counted once, whole; the storages of ``exclude`` (parameters, say) are left
    out. ``counter["bytes"]`` holds the total once the block ends.
    """
    skip = {tensor.untyped_storage().data_ptr() for tensor in exclude}
    storages: dict[int, int] = {}

    def pack(tensor: torch.Tensor) -> torch.Tensor:
        storage = tensor.untyped_storage()
        if storage.data_ptr() not in skip:
            storages[storage.data_ptr()] = storage.nbytes()
        return tensor

    counter = {"bytes": 0}
    with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
        yield counter
    counter["bytes"] = sum(storages.values())


# --- tiny configs and models ------------------------------------------------------------------


def tiny_config_path() -> Path:
    """The packaged ``tiny.yaml`` (installed with the package as ``depthformer.configs``)."""
    return Path(str(resources.files("depthformer.configs") / "tiny.yaml"))


def tiny_config(*overrides: str) -> Config:
    """The tiny config with dotted ``overrides`` (``"train.max_steps=2"``) applied in order."""
    return load_config(tiny_config_path(), list(overrides))


def short_synthetic(frames: int = 6, train_seed: int = 0, val_seed: int | None = None) -> list[str]:
    """Overrides for one short synthetic sequence of ``frames`` frames with two boxes.

    With contexts (−1, +1) a sequence gives ``frames − 2`` samples; ``val_seed`` sets the one
    validation sequence (same length) as well.
    """
    overrides = [
        f"data.synthetic.train_seeds=[{train_seed}]",
        f"data.synthetic.frames_per_sequence={frames}",
        "data.synthetic.num_boxes=2",
    ]
    if val_seed is not None:
        overrides.append(f"data.synthetic.val_seeds=[{val_seed}]")
    return overrides


def tiny_model(seed: int = 0, *overrides: str) -> DepthFormer:
    """An untrained model of the tiny config, its weights drawn after ``torch.manual_seed(seed)``."""
    torch.manual_seed(seed)
    return build_model(tiny_config(*overrides).model)


# --- attention inputs and the parity check ----------------------------------------------------

# Tolerances (one table). bf16: outputs and input gradients 5e-3; parameter gradients
# are sums over all B·P pixels of bf16-rounded cotangents (the gradient reaching a bf16 output is
# itself bf16), 1e-2.
TOL = {"fp32": 1e-4, "bf16": 5e-3, "bf16_param": 1e-2}
# Measured bf16 errors above TOL (case, tensor) → the error on an H100 and where it was recorded.
# The gradient of a bf16 input is itself stored in bf16 (half an ulp is 2e-3 of an element), and
# the reference run in bf16 on the same inputs is further off on the same metric in both: 6.27e-3
# and 1.56e-2. The GPU test holds these to the bf16 reference's own error instead of TOL.
KNOWN_BF16_MISSES = {
    ("volume", "d_features"): (5.65e-3, "gpu_check_attention_80cbc28_nvidia_h100.json"),
    ("default_t_out_only", "d_t"): (5.39e-3, "gpu_check_t_out_only_bdfe200_nvidia_h100.json"),
}
DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
PARAM_NAMES = PARAM_TENSOR_NAMES
OUTPUT_NAMES = ("t_out", "attn", "logits")

# torch.library.opcheck utilities. test_aot_dispatch_dynamic traces the op (and its backward)
# through AOTAutograd with dynamic shapes and reruns it several times: by far the slowest, so
# it is opt-in in the GPU check (--opcheck-aot) and a `slow` test in the suite.
OPCHECK_UTILS = ("test_schema", "test_autograd_registration", "test_faketensor")
OPCHECK_SLOW_UTILS = ("test_aot_dispatch_dynamic",)


@dataclass(frozen=True)
class Case:
    """One parity case: sizes, and which edge cases it exercises."""

    name: str
    B: int
    C: int
    heads: int
    D: int
    h: int
    w: int
    all_invalid: int | None = None  # index of a sample with no valid candidate at all
    volume: bool = False  # a CandidateVolume (sampled, perturbed, some pixels all invalid)
    noncontiguous: bool = False  # t and the features with other strides (same values)
    # False: the layer as every layer of a stack but the last runs it (need_attention=False): only
    # t_out and the gradients exist, and the fused kernels neither compute nor keep α
    need_attention: bool = True
    # added to every context feature: candidates whose mean is far from zero (|μ|/σ ≈ offset), for
    # which a LayerNorm's moments formed without a shift lose their precision
    offset: float = 0.0

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}


CASES = [
    Case("default", 1, 128, 8, 128, 48, 160, noncontiguous=True),  # the KITTI model at 192×640
    Case("odd_batch2", 2, 64, 4, 37, 13, 29, noncontiguous=True),
    Case("odd_batch3_all_invalid", 3, 96, 6, 100, 7, 11, all_invalid=2),
    # three different poses, each with valid bins
    Case("batch3_poses", 3, 32, 4, 24, 9, 17, noncontiguous=True),
    Case("small_heads2", 2, 16, 2, 7, 5, 9),
    Case("volume", 2, 128, 8, 48, 10, 20, volume=True, noncontiguous=True),
    Case("default_t_out_only", 1, 128, 8, 128, 48, 160, noncontiguous=True, need_attention=False),
    Case("volume_t_out_only", 2, 128, 8, 48, 10, 20, volume=True, noncontiguous=True, need_attention=False),
]
CASES_BY_NAME = {case.name: case for case in CASES}
# The opcheck inputs: the smallest case, so its kernels are already compiled by the parity run.
OPCHECK_CASE = replace(CASES_BY_NAME["small_heads2"], name="opcheck")


def rel_err(got: torch.Tensor, want: torch.Tensor) -> float:
    """``max |got − want| / max |want|`` in float64 (elementwise relative error is meaningless near 0)."""
    scale = want.detach().double().abs().max().clamp_min(1e-30)
    return float((got.detach().double() - want.detach().double()).abs().max() / scale)


def intrinsics(h: int, w: int) -> torch.Tensor:
    """(3, 3) KITTI-like intrinsics at the matching grid ``h × w``."""
    return torch.tensor([[0.58 * w, 0.0, 0.5 * w - 0.5], [0.0, 1.92 * h, 0.5 * h - 0.5], [0.0, 0.0, 1.0]])


def poses(B: int, all_invalid: int | None = None) -> torch.Tensor:
    """(B, 4, 4) ``T_ctx_tgt``, a different pose per sample (see the module docstring)."""
    T = torch.eye(4).repeat(B, 1, 1)
    c, s = math.cos(0.03), math.sin(0.03)
    for b in range(B):
        T[b, :3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        T[b, :3, 3] = torch.tensor([-0.3 - 0.1 * b, 0.02, 1.0 if b % 2 == 0 else -2.0])
    if all_invalid is not None:
        T[all_invalid, :3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))
        T[all_invalid, :3, 3] = torch.tensor([0.1, 0.0, -1.0])  # projected depth −d − 1 < 0
    return T


def random_params(
    C: int, heads: int, g: torch.Generator, device: torch.device | str = "cpu", dtype: torch.dtype = torch.float32
) -> AttentionParams:
    """Random layer parameters, LayerNorm gains around 1, projections of unit-ish gain.

    Args:
        C: channels; heads: N_h, dividing C; g: the (CPU) generator drawing every tensor;
        device, dtype: where and how the tensors are stored.
    """

    def r(*shape: int, scale: float = 1.0, shift: float = 0.0) -> torch.Tensor:
        return (torch.randn(*shape, generator=g) * scale + shift).to(device=device, dtype=dtype)

    return AttentionParams(
        r(C, scale=0.2, shift=1.0), r(C, scale=0.2), r(C, scale=0.2, shift=1.0), r(C, scale=0.2),
        r(C, C, scale=2 * C**-0.5), r(C, C, scale=2 * C**-0.5), r(C, C, scale=C**-0.5), r(C, C, scale=C**-0.5),
        r(C, scale=0.2), r(C, scale=0.2), r(C, scale=0.2), r(C, scale=0.2), heads=heads,
    )  # fmt: skip


def make_source(case: Case, device, g: torch.Generator) -> EpipolarSource:
    """The case's context view: (B, C, h, w) random features (+ ``case.offset``), K, poses, (B, D)
    bins 0.1–100 m."""
    B, C, D, h, w = case.B, case.C, case.D, case.h, case.w
    bins = torch.exp(torch.linspace(math.log(0.1), math.log(100.0), D)).expand(B, D)
    context = torch.randn(B, C, h, w, generator=g) + case.offset
    K = intrinsics(h, w).expand(B, 3, 3)
    return EpipolarSource(
        context.to(device), K.to(device), poses(B, case.all_invalid).to(device), bins.to(device)
    )


def make_inputs(case: Case, device, seed: int = 0):
    """Tokens (B, P, C), the source, the parameters and the cotangents of (t_out, attn, logits)."""
    g = torch.Generator().manual_seed(seed)
    B, C, H, D, P = case.B, case.C, case.heads, case.D, case.h * case.w
    source = make_source(case, device, g)
    params = random_params(C, H, g, device)
    t = torch.randn(B, P, C, generator=g).to(device)
    weights = [torch.randn(*s, generator=g).to(device) for s in ((B, P, C), (B, P, D), (B, P, D))]
    if case.volume:
        x, valid = epipolar_sample(source)
        valid = valid.clone()
        valid[0, : P // 10] = False  # some pixels without any valid candidate
        source = CandidateVolume(x + 0.1 * torch.randn(x.shape, generator=g).to(device), valid)
    return t, source, params, weights


def candidate_stats(source: EpipolarSource | CandidateVolume) -> dict:
    """Fractions of valid, behind-camera and in-front-but-out-of-view candidates, per sample too."""
    if isinstance(source, CandidateVolume):
        valid = source.valid
        return {
            "valid_fraction": float(valid.float().mean()),
            "per_sample_valid_fraction": [float(v) for v in valid.flatten(1).float().mean(1)],
        }
    valid = epipolar_coordinates(source)[1]  # the reference's own validity
    _, _, h, w = source.context.shape
    v, u = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    pix = torch.stack([u.flatten(), v.flatten(), torch.ones(h * w, dtype=torch.long)]).to(source.K)
    rays = torch.linalg.inv(source.K) @ pix  # (B, 3, P) = K⁻¹ [u, v, 1]ᵀ
    R, t = source.T_ctx_tgt[:, :3, :3], source.T_ctx_tgt[:, :3, 3]
    ray_z = torch.einsum("bk,bkp->bp", R[:, 2], rays)  # (B, P): (R K⁻¹[u, v, 1])_z
    z = ray_z[:, :, None] * source.depth_bins[:, None, :] + t[:, 2, None, None]  # (B, P, D), context camera
    behind = z <= MIN_PROJECTED_DEPTH
    return {
        "valid_fraction": float(valid.float().mean()),
        "behind_camera_fraction": float(behind.float().mean()),
        "out_of_view_fraction": float((~behind & ~valid).float().mean()),
        "per_sample_valid_fraction": [float(f) for f in valid.flatten(1).float().mean(1)],
    }


def run_layer(backend, t, source, params, weights, dtype, noncontiguous=False, need_attention=True):
    """Outputs and gradients of ``Σ weights·(t_out, attn, logits)`` w.r.t. t, features, params
    (with ``need_attention=False`` of ``weights·t_out`` alone: the layer returns no attention).

    Args:
        backend: ``"torch"`` or ``"triton"``.
        t: (B, P, C); source: EpipolarSource or CandidateVolume; params: AttentionParams;
        weights: cotangents (B, P, C), (B, P, D), (B, P, D); dtype: storage dtype of the run;
        noncontiguous: pass t and the features with other strides (same values).

    Returns:
        outputs: {"t_out", "attn", "logits"}; grads: {"t", "features", <param names>}.
    """
    volume = isinstance(source, CandidateVolume)
    features = source.x if volume else source.context
    t_leaf = t.detach().to(dtype).requires_grad_()
    f_leaf = features.detach().to(dtype).requires_grad_()
    p_leaf = replace(
        params, **{n: getattr(params, n).detach().to(dtype).requires_grad_() for n in PARAM_NAMES}
    )
    t_in, f_in = t_leaf, f_leaf
    if noncontiguous:
        t_in = t_leaf.transpose(1, 2).contiguous().transpose(1, 2)
        f_in = (
            f_leaf.transpose(1, 2).contiguous().transpose(1, 2)  # (B, D, P, C) storage
            if volume
            else f_leaf.contiguous(memory_format=torch.channels_last)
        )
        assert not t_in.is_contiguous() and not f_in.is_contiguous()
    if volume:
        src = CandidateVolume(f_in, source.valid)
    else:
        src = EpipolarSource(f_in, source.K, source.T_ctx_tgt, source.depth_bins)
    outs = epipolar_cross_attention(t_in, src, p_leaf, backend=backend, return_logits=True,
                                    need_attention=need_attention)  # fmt: skip
    sum((o.float() * wt).sum() for o, wt in zip(outs, weights) if o is not None).backward()
    grads = {"t": t_leaf.grad, "features": f_leaf.grad, **{n: getattr(p_leaf, n).grad for n in PARAM_NAMES}}
    return {name: o for name, o in zip(OUTPUT_NAMES, outs) if o is not None}, grads


def _rounded(source, params, t, dtype):
    """The inputs rounded to ``dtype`` and back to fp32 (identity for fp32)."""
    rnd = lambda x: x.to(dtype).float()
    if isinstance(source, CandidateVolume):
        ref_source = CandidateVolume(rnd(source.x), source.valid)
    else:
        ref_source = EpipolarSource(rnd(source.context), source.K, source.T_ctx_tgt, source.depth_bins)
    return rnd(t), ref_source, replace(params, **{n: rnd(getattr(params, n)) for n in PARAM_NAMES})


def limits_for(dtype_name: str, names) -> dict[str, float]:
    """The tolerance of each compared tensor (TOL)."""
    limits = {k: TOL[dtype_name] for k in names}
    if dtype_name == "bf16":
        limits.update({f"d_{n}": TOL["bf16_param"] for n in PARAM_NAMES if f"d_{n}" in limits})
    return limits


def _all_invalid_checks(case: Case, t, got_out, got_grad, stats, dtype) -> dict:
    """The all-invalid sample: first that the reference sees no valid candidate, then exactness."""
    i = case.all_invalid
    checks = {"index": i, "reference_valid_fraction": stats["per_sample_valid_fraction"][i]}
    checks["truly_all_invalid"] = checks["reference_valid_fraction"] == 0.0
    if checks["truly_all_invalid"]:  # exactness only means something for a truly all-invalid sample
        checks["t_out_equals_t"] = bool(torch.equal(got_out["t_out"][i], t[i].to(dtype)))
        checks["attn_zero"] = bool((got_out["attn"][i] == 0).all())
        checks["logits_zero"] = bool((got_out["logits"][i] == 0).all())
        checks["d_features_zero"] = bool((got_grad["features"][i] == 0).all())
    checks["ok"] = all(v for k, v in checks.items() if k not in ("index", "reference_valid_fraction"))
    return checks


def over_limits(result: dict) -> dict[str, tuple[float, float]]:
    """The tensors of a :func:`parity` record above their limits (tensor → (error, limit)), where
    a known bf16 miss (:data:`KNOWN_BF16_MISSES`) is held to the bf16 reference's own error."""
    errors, limits = result["max_rel_err"], dict(result["limits"])
    if result["dtype"] == "bf16":
        reference = result["stats"].get("reference_bf16_max_rel_err", {})
        for name, tensor in KNOWN_BF16_MISSES:
            if name == result["case"]["name"] and tensor in reference:
                limits[tensor] = max(limits[tensor], reference[tensor])
    return {k: (errors[k], limits[k]) for k in errors if not errors[k] <= limits[k]}


def _b_k_error(got_grad: dict, want_grad: dict, need_attention: bool) -> float:
    """The error of k.bias's gradient, on a scale where it means something.

    The key bias adds ``q·b_k`` to all of a pixel's logits alike, so softmax and ``t_out`` do
    not see it: only the logits' own cotangent reaches it, and without the attention outputs
    (``need_attention=False``) its gradient vanishes in exact arithmetic. There the reference's
    value is rounding noise, and the error is taken on the scale of the largest parameter
    gradient; with the logits it is on the larger of its own scale and 1 % of that.
    """
    largest = max(float(want_grad[n].abs().max()) for n in PARAM_NAMES)
    own = float(want_grad["b_k"].abs().max())
    scale = largest if not need_attention else max(own, 1e-2 * largest)
    return float((got_grad["b_k"].double() - want_grad["b_k"].double()).abs().max()) / scale


def parity(
    case: Case, dtype_name: str, device, reference_in_dtype: bool = False, fused_tf32: bool = False,
    backend: str = "triton",
) -> dict:  # fmt: skip
    """A fused backend (``"triton"`` or ``"cuda"``) against the fp32 reference, forward and every gradient.

    Args:
        case: sizes and edge cases; dtype_name: ``"fp32"`` or ``"bf16"``; device: a CUDA device;
        reference_in_dtype: bf16 only: also run the reference itself in bf16 and record its
            error on the same metric (context for the fused numbers).
        fused_tf32: run the fused layer with TF32 cuBLAS products for its fp32 dense parts
            (``torch.backends.cuda.matmul.allow_tf32``, the ``train.tf32`` option); the
            reference runs keep the caller's setting.

    Returns:
        A JSON-ready record: ``ok``, ``max_rel_err`` and ``limits`` per tensor (``t_out``,
        ``attn``, ``logits``, ``d_t``, ``d_features``, ``d_<param>``), ``worst``, ``stats``
        (candidate fractions; the all-invalid sample's checks) and the fused run's seconds
        (compilation included on the first call of a shape).
    """
    t, source, params, weights = make_inputs(case, device)
    dtype = DTYPES[dtype_name]
    start = time.perf_counter()
    saved_tf32 = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = fused_tf32 or saved_tf32
    try:
        got_out, got_grad = run_layer(backend, t, source, params, weights, dtype, case.noncontiguous,
                                      case.need_attention)  # fmt: skip
    finally:
        torch.backends.cuda.matmul.allow_tf32 = saved_tf32
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()
    fused_s = time.perf_counter() - start
    want_out, want_grad = run_layer("torch", *_rounded(source, params, t, dtype), weights, torch.float32,
                                    need_attention=case.need_attention)  # fmt: skip
    if got_out.keys() != want_out.keys():
        raise AssertionError(f"outputs: {backend} {sorted(got_out)}, reference {sorted(want_out)}")
    errors = {k: rel_err(got_out[k], want_out[k]) for k in want_out}
    errors.update({f"d_{k}": rel_err(got_grad[k], want_grad[k]) for k in want_grad})
    errors["d_b_k"] = _b_k_error(got_grad, want_grad, case.need_attention)
    stats = candidate_stats(source)
    if case.all_invalid is not None:
        stats["all_invalid_sample"] = _all_invalid_checks(case, t, got_out, got_grad, stats, dtype)
    if dtype_name == "bf16" and reference_in_dtype:
        ref_out, ref_grad = run_layer("torch", t, source, params, weights, dtype, need_attention=case.need_attention)
        stats["reference_bf16_max_rel_err"] = {
            **{k: rel_err(ref_out[k], want_out[k]) for k in want_out},
            **{f"d_{k}": rel_err(ref_grad[k], want_grad[k]) for k in want_grad if k != "b_k"},
            "d_b_k": _b_k_error(ref_grad, want_grad, case.need_attention),
        }
    limits = limits_for(dtype_name, errors)
    ratio = {k: errors[k] / limits[k] for k in errors}
    worst = max(ratio, key=ratio.get)
    ok = ratio[worst] <= 1.0 and stats.get("all_invalid_sample", {}).get("ok", True)
    return {"case": case.as_dict(), "backend": backend, "dtype": dtype_name, "ok": bool(ok), "worst": worst, "max_rel_err": errors,
            "limits": limits, "stats": stats, "fused_seconds_incl_compile": round(fused_s, 3)}  # fmt: skip


def opcheck_inputs(device) -> dict:
    """The four custom ops with sample arguments at :data:`OPCHECK_CASE` (name → (op, args)).

    Forward ops get inputs that require grad (so ``test_autograd_registration`` and the AOT test
    exercise the registered backward); backward ops get detached forward outputs and both the
    attention and the logits cotangents.
    """
    # Imported here: it imports the Triton kernels, which the CPU builders above do not need.
    from depthformer.ops import triton_backend as tb

    case = OPCHECK_CASE
    _, source, _, _ = make_inputs(case, device)
    g = torch.Generator(device=device).manual_seed(3)
    B, P, C, H = case.B, case.h * case.w, case.C, case.heads
    q = torch.randn(B, P, C, device=device, generator=g).requires_grad_()
    w_blocks = tb.key_blocks(torch.randn(C, C, device=device, generator=g) * 0.3, H).requires_grad_()
    c = torch.randn(B, P, H, device=device, generator=g).requires_grad_()
    context = tb.channels_last_context(source.context).detach().requires_grad_()
    args = (context, tb.geometry_rows(source.K, source.T_ctx_tgt), source.depth_bins, q, w_blocks, c, 1e-5)
    x, valid = epipolar_sample(source)
    vargs = (x.detach().requires_grad_(), valid, q, w_blocks, c, 1e-5)
    s, attn, logits, lse, alpha = (o.detach() for o in tb.source_attention_fwd(*args))
    vs, vattn, vlogits, vlse, valpha = (o.detach() for o in tb.volume_attention_fwd(*vargs))
    ds = torch.randn(s.shape, device=device, generator=g).to(s.dtype)
    detached = [a.detach() if isinstance(a, torch.Tensor) else a for a in args[:6]]
    vdetached = [a.detach() if isinstance(a, torch.Tensor) else a for a in vargs[:5]]
    return {
        "epipolar_source_attention_fwd": (tb.source_attention_fwd, args),
        "candidate_volume_attention_fwd": (tb.volume_attention_fwd, vargs),
        "epipolar_source_attention_bwd": (tb.source_attention_bwd, (*detached, s, lse, alpha, ds, attn, logits, 1e-5, True)),
        "candidate_volume_attention_bwd": (tb.volume_attention_bwd, (*vdetached, vs, vlse, valpha, ds, vattn, vlogits, 1e-5, True)),
    }  # fmt: skip


def cuda_opcheck_inputs(device) -> dict:
    """The four operators of the CUDA extension with sample arguments at :data:`OPCHECK_CASE`
    (name → (op, args)), as :func:`opcheck_inputs` for the Triton ops. Needs the extension."""
    # Imported here: it needs the compiled extension.
    from depthformer.geometry.projection import MIN_PROJECTED_DEPTH, VALIDITY_TOLERANCE_PX
    from depthformer.ops import cuda_backend as cb
    from depthformer.ops.folding import channels_last_context, geometry_rows, key_blocks

    case = OPCHECK_CASE
    _, source, _, _ = make_inputs(case, device)
    g = torch.Generator(device=device).manual_seed(3)
    B, P, C, H = case.B, case.h * case.w, case.C, case.heads
    q = torch.randn(B, P, C, device=device, generator=g).requires_grad_()
    w_blocks = key_blocks(torch.randn(C, C, device=device, generator=g) * 0.3, H).detach().requires_grad_()
    c = torch.randn(B, P, H, device=device, generator=g).requires_grad_()
    context = channels_last_context(source.context).detach().requires_grad_()
    geometry = geometry_rows(source.K, source.T_ctx_tgt)
    bounds = (MIN_PROJECTED_DEPTH, VALIDITY_TOLERANCE_PX)
    args = (context, geometry, source.depth_bins, q, w_blocks, c, 1e-5, *bounds, True)
    x, valid = epipolar_sample(source)
    vargs = (x.detach().requires_grad_(), valid, q, w_blocks, c, 1e-5, True)
    s, attn, logits, lse = (o.detach() for o in cb.source_attention_fwd(*args))
    vs, vattn, vlogits, vlse = (o.detach() for o in cb.volume_attention_fwd(*vargs))
    ds = torch.randn(s.shape, device=device, generator=g)
    plain = [a.detach() if isinstance(a, torch.Tensor) else a for a in args[:6]]
    vplain = [a.detach() if isinstance(a, torch.Tensor) else a for a in vargs[:5]]
    return {
        "cuda_source_attention_fwd": (cb.source_attention_fwd, args),
        "cuda_volume_attention_fwd": (cb.volume_attention_fwd, vargs),
        "cuda_source_attention_bwd": (cb.source_attention_bwd, (*plain, s, lse, ds, attn, logits, 1e-5, *bounds, True)),
        "cuda_volume_attention_bwd": (cb.volume_attention_bwd, (*vplain, vs, vlse, ds, vattn, vlogits, 1e-5, True)),
    }  # fmt: skip

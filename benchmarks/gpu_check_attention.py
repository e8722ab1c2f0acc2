"""GPU acceptance check of the Triton backend (issue 6): parity with the reference and opcheck.

On a CUDA machine, runs

* **parity**: ``backend="triton"`` against the reference (``backend="torch"``, fp32, TF32 off)
  at the full default shape (B=1, C=128, 8 heads, D=128, 48×160) and at odd shapes (batch > 1
  with different poses, out-of-view and behind-camera candidates, a sample whose candidates are
  all invalid, non-power-of-two C and D, non-contiguous inputs, a ``CandidateVolume``), forward
  and every gradient (t, context or volume, all twelve parameters), fp32 and bf16. The bf16
  reference is the fp32 reference on the same bf16-rounded inputs, so the error is the
  backend's own. Relative error = ``max |triton − reference| / max |reference|`` per tensor;
  tolerances 1e-4 (fp32) and 5e-3 (bf16);
* **opcheck**: ``torch.library.opcheck`` on the four custom ops;
* **memory**: peak ``max_memory_allocated`` of one layer's forward+backward at the default
  shape against the size of one (B, P, D, C) fp32 volume.

Prints one line per case and writes ``$OUT/gpu_check_attention.json`` (``OUT`` defaults to
``./out``). Exit status 1 when a check fails. About 1 minute on an H100::

    OUT=out python benchmarks/gpu_check_attention.py
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
import traceback
from dataclasses import dataclass, fields, replace
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import torch

from depthformer.ops import (
    AttentionParams,
    CandidateVolume,
    EpipolarSource,
    epipolar_coordinates,
    epipolar_cross_attention,
    epipolar_sample,
)

# bf16: outputs and input gradients 5e-3 (issue 6); parameter gradients are sums over all B·P
# pixels of bf16-rounded cotangents (the gradient reaching a bf16 output is itself bf16), 1e-2.
TOL = {"fp32": 1e-4, "bf16": 5e-3, "bf16_param": 1e-2}
PARAM_NAMES = [f.name for f in fields(AttentionParams) if f.name not in ("heads", "eps")]
DEVICE = "cuda"


@dataclass(frozen=True)
class Case:
    name: str
    B: int
    C: int
    heads: int
    D: int
    h: int
    w: int
    all_invalid: int | None = None  # index of a sample turned away from the scene
    volume: bool = False
    noncontiguous: bool = False


CASES = [
    Case("default", 1, 128, 8, 128, 48, 160, noncontiguous=True),
    Case("odd_batch2", 2, 64, 4, 37, 13, 29, noncontiguous=True),
    Case("odd_batch3_all_invalid", 3, 96, 6, 100, 7, 11, all_invalid=2),
    Case("small_heads2", 2, 16, 2, 7, 5, 9),
    Case("volume", 2, 128, 8, 48, 10, 20, volume=True, noncontiguous=True),
]


def rel_err(got: torch.Tensor, want: torch.Tensor) -> float:
    scale = want.detach().double().abs().max().clamp_min(1e-30)
    return float((got.detach().double() - want.detach().double()).abs().max() / scale)


def make_inputs(case: Case, seed: int = 0):
    """Random tokens, features, parameters and cotangents; a different pose per sample."""
    g = torch.Generator().manual_seed(seed)
    B, C, H, D, h, w = case.B, case.C, case.heads, case.D, case.h, case.w
    K = torch.tensor([[0.58 * w, 0.0, 0.5 * w - 0.5], [0.0, 1.92 * h, 0.5 * h - 0.5], [0.0, 0.0, 1.0]])
    T = torch.eye(4).repeat(B, 1, 1)
    c, s = math.cos(0.03), math.sin(0.03)
    for b in range(B):  # forward drive with a sideways drift; odd samples: context ahead (behind-camera bins)
        T[b, :3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        T[b, :3, 3] = torch.tensor([-0.3 - 0.1 * b, 0.02, 1.0 if b % 2 == 0 else -2.0])
    if case.all_invalid is not None:
        T[case.all_invalid, :3, :3] = torch.diag(torch.tensor([-1.0, 1.0, -1.0]))
    bins = torch.exp(torch.linspace(math.log(0.1), math.log(100.0), D)).expand(B, D)
    context = torch.randn(B, C, h, w, generator=g)
    source = EpipolarSource(context.to(DEVICE), K.expand(B, 3, 3).to(DEVICE), T.to(DEVICE), bins.to(DEVICE))

    def r(*shape, scale=1.0, shift=0.0):
        return (torch.randn(*shape, generator=g) * scale + shift).to(DEVICE)

    params = AttentionParams(
        r(C, scale=0.2, shift=1.0), r(C, scale=0.2), r(C, scale=0.2, shift=1.0), r(C, scale=0.2),
        r(C, C, scale=2 * C**-0.5), r(C, C, scale=2 * C**-0.5), r(C, C, scale=C**-0.5), r(C, C, scale=C**-0.5),
        r(C, scale=0.2), r(C, scale=0.2), r(C, scale=0.2), r(C, scale=0.2), heads=H,
    )  # fmt: skip
    t = r(B, h * w, C)
    weights = [r(B, h * w, C), r(B, h * w, D), r(B, h * w, D)]
    if case.volume:
        x, valid = epipolar_sample(source)
        valid = valid.clone()
        valid[0, : h * w // 10] = False  # some pixels without any valid candidate
        source = CandidateVolume(x + 0.1 * torch.randn(x.shape, generator=g).to(DEVICE), valid)
    return t, source, params, weights


def run(backend, t, source, params, weights, dtype, noncontiguous):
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
            f_leaf.transpose(1, 2).contiguous().transpose(1, 2)
            if volume
            else f_leaf.contiguous(memory_format=torch.channels_last)
        )
    src = (
        CandidateVolume(f_in, source.valid)
        if volume
        else EpipolarSource(f_in, source.K, source.T_ctx_tgt, source.depth_bins)
    )
    outs = epipolar_cross_attention(t_in, src, p_leaf, backend=backend, return_logits=True)
    sum((o.float() * wt).sum() for o, wt in zip(outs, weights)).backward()
    grads = {"t": t_leaf.grad, "features": f_leaf.grad, **{n: getattr(p_leaf, n).grad for n in PARAM_NAMES}}
    return dict(zip(("t_out", "attn", "logits"), outs)), grads


def parity(case: Case, dtype_name: str) -> dict:
    t, source, params, weights = make_inputs(case)
    dtype = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype_name]
    start = time.perf_counter()
    got_out, got_grad = run("triton", t, source, params, weights, dtype, case.noncontiguous)
    if torch.cuda.is_available():
        torch.cuda.synchronize()
    fused_s = time.perf_counter() - start
    # Reference: fp32 on the inputs rounded to the dtype (identity for fp32).
    rnd = lambda x: x.to(dtype).float()
    if isinstance(source, CandidateVolume):
        ref_source = CandidateVolume(rnd(source.x), source.valid)
    else:
        ref_source = EpipolarSource(rnd(source.context), source.K, source.T_ctx_tgt, source.depth_bins)
    ref_params = replace(params, **{n: rnd(getattr(params, n)) for n in PARAM_NAMES})
    want_out, want_grad = run("torch", rnd(t), ref_source, ref_params, weights, torch.float32, False)
    errors = {k: rel_err(got_out[k], want_out[k]) for k in want_out}
    errors.update({f"d_{k}": rel_err(got_grad[k], want_grad[k]) for k in want_grad})
    # k.bias only shifts each head's logits: its gradient vanishes in exact arithmetic (rounding
    # noise only), so it is compared on the scale of the largest parameter gradient.
    largest = max(float(want_grad[n].abs().max()) for n in PARAM_NAMES)
    errors["d_b_k"] = float((got_grad["b_k"] - want_grad["b_k"]).abs().max()) / max(
        float(want_grad["b_k"].abs().max()), 1e-2 * largest
    )
    if isinstance(source, EpipolarSource):
        valid = epipolar_coordinates(source)[1]
        stats = {"valid_fraction": round(float(valid.float().mean()), 4)}
    else:
        stats = {"valid_fraction": round(float(source.valid.float().mean()), 4)}
    if case.all_invalid is not None:
        i = case.all_invalid
        stats["all_invalid_sample_exact"] = bool(torch.equal(got_out["t_out"][i], t[i].to(dtype)))
    if dtype_name == "bf16":  # context: the reference itself run in bf16, same metric
        ref_bf16_out, ref_bf16_grad = run("torch", t, source, params, weights, dtype, False)
        stats["reference_bf16_max_rel_err"] = {
            **{k: rel_err(ref_bf16_out[k], want_out[k]) for k in want_out},
            **{f"d_{k}": rel_err(ref_bf16_grad[k], want_grad[k]) for k in want_grad if k != "b_k"},
        }
    limits = {k: TOL[dtype_name] for k in errors}
    if dtype_name == "bf16":
        limits.update({f"d_{n}": TOL["bf16_param"] for n in PARAM_NAMES})
    ratio = {k: errors[k] / limits[k] for k in errors}
    worst = max(ratio, key=ratio.get)
    ok = ratio[worst] <= 1.0 and stats.get("all_invalid_sample_exact", True)
    return {"case": case.__dict__, "dtype": dtype_name, "ok": ok, "worst": worst, "max_rel_err": errors, "limits": limits,
            "stats": stats, "fused_seconds_incl_compile": round(fused_s, 2)}  # fmt: skip


def opchecks() -> dict:
    from depthformer.ops import triton_backend as tb

    case = Case("opcheck", 2, 32, 2, 9, 4, 6)
    _, source, _, _ = make_inputs(case)
    g = torch.Generator(device=DEVICE).manual_seed(3)
    B, P, C, H = case.B, case.h * case.w, case.C, case.heads
    q = torch.randn(B, P, C, device=DEVICE, generator=g).requires_grad_()
    w_key = (torch.randn(C, C, device=DEVICE, generator=g) * 0.3).requires_grad_()
    c = torch.randn(B, P, H, device=DEVICE, generator=g).requires_grad_()
    context = source.context.clone().requires_grad_()
    args = (context, source.K, source.T_ctx_tgt, source.depth_bins, q, w_key, c, H, 1e-5)
    x, valid = epipolar_sample(source)
    vargs = (x.detach().requires_grad_(), valid, q, w_key, c, H, 1e-5)
    s, attn, logits, lse = tb.source_attention_fwd(*args)
    vs, vattn, _, vlse = tb.volume_attention_fwd(*vargs)
    ds = torch.randn(s.shape, device=DEVICE, generator=g)
    detached = [a.detach() if isinstance(a, torch.Tensor) else a for a in args[:7]]
    vdetached = [a.detach() if isinstance(a, torch.Tensor) else a for a in vargs[:5]]
    checks = {
        "epipolar_source_attention_fwd": (tb.source_attention_fwd, args),
        "candidate_volume_attention_fwd": (tb.volume_attention_fwd, vargs),
        "epipolar_source_attention_bwd": (
            tb.source_attention_bwd, (*detached, s.detach(), lse, ds, attn.detach(), logits.detach(), H, 1e-5, True)
        ),
        "candidate_volume_attention_bwd": (
            tb.volume_attention_bwd, (*vdetached, vs.detach(), vlse, ds, vattn.detach(), None, H, 1e-5, True)
        ),
    }  # fmt: skip
    out = {}
    for name, (op, op_args) in checks.items():
        try:
            torch.library.opcheck(op, op_args)
            out[name] = "passed"
        except Exception as error:  # noqa: BLE001 -- reported as a failed check
            out[name] = f"FAILED: {type(error).__name__}: {error}".splitlines()[0]
            traceback.print_exc()
    return out


def memory() -> dict:
    case = CASES[0]
    t, source, params, weights = make_inputs(case)
    out = {}
    for backend in ("triton", "torch"):
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        run(backend, t, source, params, weights, torch.float32, False)
        torch.cuda.synchronize()
        out[f"{backend}_peak_bytes"] = torch.cuda.max_memory_allocated() - base
    volume_bytes = case.B * case.h * case.w * case.D * case.C * 4
    out["one_fp32_volume_bytes"] = volume_bytes
    out["ok"] = out["triton_peak_bytes"] < volume_bytes
    return out


def main() -> int:
    if not torch.cuda.is_available():
        raise SystemExit("gpu_check_attention.py needs a CUDA GPU")
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    import triton

    record = {"card": torch.cuda.get_device_name(), "torch": torch.__version__, "triton": triton.__version__,
              "cuda": torch.version.cuda, "tolerances": TOL, "parity": []}  # fmt: skip
    ok = True
    for case in CASES:
        for dtype_name in ("fp32", "bf16"):
            try:
                result = parity(case, dtype_name)
            except Exception as error:  # noqa: BLE001 -- a failing case is reported, the rest still run
                traceback.print_exc()
                result = {"case": case.__dict__, "dtype": dtype_name, "ok": False, "error": repr(error)}
            ok &= result["ok"]
            record["parity"].append(result)
            errs = result.get("max_rel_err", {})
            main_errs = " ".join(
                f"{k}={v:.1e}"
                for k, v in errs.items()
                if k in ("t_out", "attn", "logits", "d_t", "d_features")
            )
            worst = f"worst {result['worst']}={errs[result['worst']]:.2e}" if errs else result.get("error")
            print(
                f"[{'ok' if result['ok'] else 'FAIL'}] parity {case.name:<24} {dtype_name}: {worst}  {main_errs}",
                flush=True,
            )
    record["opcheck"] = opchecks()
    for name, status in record["opcheck"].items():
        ok &= status == "passed"
        print(f"[{'ok' if status == 'passed' else 'FAIL'}] opcheck {name}: {status}", flush=True)
    record["memory"] = memory()
    ok &= record["memory"]["ok"]
    m = record["memory"]
    print(f"[{'ok' if m['ok'] else 'FAIL'}] memory one layer fwd+bwd: triton {m['triton_peak_bytes'] / 2**20:.1f} MiB, "
          f"torch {m['torch_peak_bytes'] / 2**20:.1f} MiB, one fp32 volume {m['one_fp32_volume_bytes'] / 2**20:.1f} MiB")  # fmt: skip
    record["ok"] = bool(ok)
    out = Path(os.environ.get("OUT", "out"))
    out.mkdir(parents=True, exist_ok=True)
    (out / "gpu_check_attention.json").write_text(json.dumps(record, indent=2))
    print(f"{'ALL OK' if ok else 'SOME CHECKS FAILED'}; wrote {out / 'gpu_check_attention.json'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

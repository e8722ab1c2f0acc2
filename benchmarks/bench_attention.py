"""The fused Triton attention against the reference (issue 6, "Speed and memory").

Measures, in one process on one card:

* **headline**: the 6-layer ``EpipolarTransformer(self_attention="target")`` at 640×192 (matching
  grid 48×160, P = 7680), D = 128, C = 128, 8 heads, batch 1: ``forward`` (autograd on),
  ``forward_backward`` (a fixed random cotangent of the cost volume, gradients to both feature
  maps and every parameter) and ``inference`` (no grad), for the reference (``backend="torch"``,
  fp32, TF32 off; bf16 too) and the fused path (``backend="triton"``, fp32 and bf16); the
  speed-ups and memory ratios against the fp32 reference;
* **scaling** of ``forward_backward`` (and the fused bf16 ``forward``) with P (640×192 … 1280×384),
  D (16 … 256) and the batch (1, 2, 4);
* **kernels**: one cross layer's forward and backward custom ops alone at the headline shape,
  with the bytes gathered, the atomics issued and the achieved rates, plus ptxas' register and
  spill counts; with ``--sweep``, the same for a few launch configurations.

Memory is ``torch.cuda.max_memory_allocated()`` above what was allocated before the call
(model and inputs). Times are ``triton.testing.do_bench`` medians. Every record names the card,
versions and commit (helpers shared with ``bench_reference.py``).

Usage::

    python benchmarks/bench_attention.py                    # about 2–3 minutes on an H100
    python benchmarks/bench_attention.py --no-scaling       # headline and kernels only (~1 min)
    python benchmarks/bench_attention.py --sweep            # also sweep launch configurations

Writes ``benchmarks/results/attention_<card>.json`` (or ``$OUT/attention_<card>.json`` when the
environment variable ``OUT`` is set, or ``--out``), ``attention_<card>.png`` when matplotlib is
installed, and prints a table.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
from dataclasses import replace
from pathlib import Path

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
for path in (str(REPO), str(BENCH)):
    if path not in sys.path:  # run as a script from a checkout
        sys.path.insert(0, path)

import torch
from bench_reference import FULL, Shape, card_slug, environment, measure, transformer_inputs

from depthformer.models.attention import EpipolarTransformer

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
HEADLINE = replace(FULL, layers=6)
P_SCALING = [(192, 640), (288, 960), (384, 1280)]  # image height, width
D_SCALING = [16, 32, 64, 128, 256]
B_SCALING = [1, 2, 4]
SWEEP_FWD = [(8, 4), (8, 8), (16, 4), (16, 8), (32, 8)]  # (block_d, num_warps)
SWEEP_BWD = [(4, 8), (8, 4), (8, 8), (16, 8)]


def _cast_inputs(target, source, cotangent, dtype):
    from depthformer.ops import EpipolarSource

    target = target.detach().to(dtype).requires_grad_()
    context = source.context.detach().to(dtype).requires_grad_()
    return target, EpipolarSource(context, source.K, source.T_ctx_tgt, source.depth_bins), cotangent.to(dtype)


def bench_stack(
    shape: Shape, backend: str, dtype: torch.dtype, device, reps: int, warmup: int, measures=None
) -> dict:
    """forward / forward_backward / inference of the 6-layer ``target`` stack on one backend."""
    torch.manual_seed(0)
    model = EpipolarTransformer(
        channels=shape.channels, heads=shape.heads, layers=shape.layers, self_attention="target"
    ).to(device=device, dtype=dtype)
    target, source, cotangent = _cast_inputs(*transformer_inputs(shape, device, seed=0), dtype)
    leaves = [target, source.context, *model.parameters()]

    def forward():
        return model(target, source, backend=backend).attention

    def forward_backward():
        torch.autograd.backward(forward(), cotangent)

    def inference():
        with torch.no_grad():
            forward()

    record = {}
    fns = {"forward": forward, "forward_backward": forward_backward, "inference": inference}
    for name in measures or fns:
        record[name] = measure(
            fns[name], device, reps, warmup, leaves if name == "forward_backward" else None
        )
        for leaf in leaves:
            leaf.grad = None
    return record


def ratios(reference: dict, fused: dict) -> dict:
    """Speed-up (reference time / fused time) and memory ratio (reference peak / fused peak)."""
    out = {}
    for name in fused:
        r, f = reference.get(name, {}), fused[name]
        if "median_ms" in r and "median_ms" in f:
            out[name] = {
                "speedup": round(r["median_ms"] / f["median_ms"], 2),
                "memory_ratio": round(r["peak_bytes"] / max(f["peak_bytes"], 1), 2),
            }
    return out


def headline(device, reps: int, warmup: int) -> dict:
    runs = {}
    for backend, dtype in (("torch", "fp32"), ("torch", "bf16"), ("triton", "fp32"), ("triton", "bf16")):
        print(f"headline: {backend} {dtype} ...", flush=True)
        runs[f"{backend}_{dtype}"] = bench_stack(HEADLINE, backend, DTYPES[dtype], device, reps, warmup)
    base = runs["torch_fp32"]
    return {
        "shape": HEADLINE.as_dict(),
        "runs": runs,
        "vs_reference_fp32": {k: ratios(base, v) for k, v in runs.items() if k.startswith("triton")},
    }


def scaling(device, reps: int, warmup: int) -> dict:
    """forward_backward of reference fp32 / fused fp32 / fused bf16, and fused bf16 forward."""
    points = [("P", replace(HEADLINE, height=H, width=W)) for H, W in P_SCALING]
    points += [("D", replace(HEADLINE, bins=D)) for D in D_SCALING]
    points += [("batch", replace(HEADLINE, batch=B)) for B in B_SCALING]
    out = []
    for axis, shape in points:
        print(f"scaling {axis}: {shape.as_dict()} ...", flush=True)
        entry = {"axis": axis, "shape": shape.as_dict()}
        entry["torch_fp32"] = bench_stack(
            shape, "torch", torch.float32, device, reps, warmup, ["forward_backward"]
        )
        entry["triton_fp32"] = bench_stack(
            shape, "triton", torch.float32, device, reps, warmup, ["forward_backward"]
        )
        entry["triton_bf16"] = bench_stack(
            shape, "triton", torch.bfloat16, device, reps, warmup, ["forward", "forward_backward"]
        )
        P, D, C, Hh, B = shape.h * shape.w, shape.bins, shape.channels, shape.heads, shape.batch
        entry["elements"] = {"B*P*D*C": B * P * D * C, "B*P*(H*C+H*D)": B * P * (Hh * C + Hh * D)}
        out.append(entry)
    return out


def _compiled_stats(kernel) -> list[dict]:
    """ptxas registers / spills of every compiled variant of a Triton kernel (best effort)."""
    stats = []
    caches = getattr(kernel, "device_caches", None)
    try:
        tables = [entry[0] for entry in caches.values()] if caches else [getattr(kernel, "cache", {})]
        for table in tables:
            for compiled in table.values() if isinstance(table, dict) else []:
                compiled = compiled if hasattr(compiled, "n_regs") else getattr(compiled, "kernel", compiled)
                stats.append(
                    {
                        "n_regs": getattr(compiled, "n_regs", None),
                        "n_spills": getattr(compiled, "n_spills", None),
                        "shared": getattr(getattr(compiled, "metadata", None), "shared", None),
                        "constants": str(getattr(getattr(compiled, "src", None), "constants", ""))[:300],
                    }
                )
    except Exception as error:  # noqa: BLE001 -- diagnostics only, recorded in the JSON
        stats.append({"error": f"{type(error).__name__}: {error}"})
    return stats


def kernels(device, reps: int, warmup: int, sweep: bool) -> dict:
    """One cross layer's custom ops alone (forward kernel, backward kernel) at the headline shape."""
    from depthformer.kernels import attention_bwd, attention_fwd, launch

    from depthformer.ops import triton_backend as tb

    shape = HEADLINE
    B, C, H, D, P = shape.batch, shape.channels, shape.heads, shape.bins, shape.h * shape.w
    out = {}
    for dname, dtype in DTYPES.items():
        _, source, _ = _cast_inputs(*transformer_inputs(shape, device, seed=1), dtype)
        g = torch.Generator(device=device).manual_seed(2)
        q = torch.randn(B, P, C, device=device, generator=g).to(dtype)
        w_key = (torch.randn(C, C, device=device, generator=g) * C**-0.5).to(dtype)
        c = torch.randn(B, P, H, device=device, generator=g)
        args = (source.context, source.K, source.T_ctx_tgt, source.depth_bins, q, w_key, c, H, 1e-5)
        s, attn, _, lse = tb.source_attention_fwd(*args)
        ds = torch.randn_like(s)
        dattn = torch.randn_like(attn)

        def fwd(args=args):
            return tb.source_attention_fwd(*args)

        def bwd(with_dattn: bool, args=args, s=s, lse=lse, ds=ds, dattn=dattn):
            return tb.source_attention_bwd(
                *args[:7], s, lse, ds, dattn if with_dattn else None, None, H, 1e-5, True
            )

        configs = [({}, {})]
        if sweep:
            configs = [({"block_d_fwd": bd, "num_warps_fwd": nw}, {}) for bd, nw in SWEEP_FWD]
            configs += [({}, {"block_d_bwd": bd, "num_warps_bwd": nw}) for bd, nw in SWEEP_BWD]
        rows = []
        for fwd_cfg, bwd_cfg in configs:
            launch.OVERRIDES.clear()
            launch.OVERRIDES.update({**fwd_cfg, **bwd_cfg})
            row = {"overrides": dict(launch.OVERRIDES), "fwd_config": str(launch.launch_config("fwd", D, C, H)),
                   "bwd_config": str(launch.launch_config("bwd", D, C, H))}  # fmt: skip
            if fwd_cfg or not bwd_cfg:
                row["forward"] = measure(fwd, device, reps, warmup)
            if bwd_cfg or not fwd_cfg:
                row["backward"] = measure(lambda: bwd(False), device, reps, warmup)
                row["backward_with_dattn"] = measure(lambda: bwd(True), device, reps, warmup)
            rows.append(row)
        launch.OVERRIDES.clear()
        element = torch.empty((), dtype=dtype).element_size()
        candidates = B * P * D
        traffic = {
            "candidates": candidates,
            "gathered_bytes_per_sweep": candidates * 4 * C * element,  # 4 bilinear taps × C channels
            "atomics_per_backward": candidates * 4 * C,  # fp32 atomic adds into the context gradient
            "sweeps": {"forward": 1, "backward": 1, "backward_with_dattn": 2},
        }
        for row in rows:
            for name in ("forward", "backward", "backward_with_dattn"):
                ms = row.get(name, {}).get("median_ms")
                if ms:
                    sweeps = traffic["sweeps"][name]
                    row[name]["gather_GBps"] = round(
                        sweeps * traffic["gathered_bytes_per_sweep"] / ms / 1e6, 1
                    )
                    if name != "forward":
                        row[name]["Gatomics_per_s"] = round(traffic["atomics_per_backward"] / ms / 1e6, 2)
        out[dname] = {"traffic": traffic, "runs": rows}
    out["compiled"] = {
        "forward": _compiled_stats(attention_fwd.epipolar_attention_fwd_kernel),
        "backward": _compiled_stats(attention_bwd.epipolar_attention_bwd_kernel),
    }
    return out


def format_table(record: dict) -> str:
    lines = ["6-layer stack (self_attention='target'), 640x192, D=128, C=128, 8 heads, B=1"]
    lines.append(f"{'run':<14}{'forward':>22}{'forward+backward':>24}{'inference':>22}")
    for name, run in record["headline"]["runs"].items():
        cells = []
        for measure_name in ("forward", "forward_backward", "inference"):
            m = run.get(measure_name, {})
            cells.append(
                f"{m['median_ms']:9.2f} ms {m['peak_mib']:7.1f} MiB"
                if "median_ms" in m
                else f"{m.get('error', '-'):>20}"
            )
        lines.append(f"{name:<14}" + "".join(f"{c:>23}" for c in cells))
    for name, r in record["headline"]["vs_reference_fp32"].items():
        parts = [f"{k}: {v['speedup']}x faster, {v['memory_ratio']}x less memory" for k, v in r.items()]
        lines.append(f"{name} vs torch_fp32: " + "; ".join(parts))
    for entry in record.get("scaling", []):
        s = entry["shape"]
        cells = []
        for key in ("torch_fp32", "triton_fp32", "triton_bf16"):
            m = entry[key].get("forward_backward", {})
            cells.append(
                f"{key} {m['median_ms']:.2f} ms / {m['peak_mib']:.0f} MiB"
                if "median_ms" in m
                else f"{key} {m.get('error')}"
            )
        lines.append(
            f"scaling {entry['axis']:<5} P={s['P']:<6} D={s['bins']:<4} B={s['batch']}: " + " | ".join(cells)
        )
    for dname in DTYPES:
        for row in record["kernels"].get(dname, {}).get("runs", []):
            parts = [
                f"{k} {row[k]['median_ms']:.3f} ms"
                for k in ("forward", "backward", "backward_with_dattn")
                if "median_ms" in row.get(k, {})
            ]
            lines.append(f"kernels {dname} {row['overrides'] or 'default'}: " + ", ".join(parts))
    return "\n".join(lines)  # fmt: skip


def plot(record: dict, path: Path) -> str | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for col, axis in enumerate(("P", "D", "batch")):
        entries = [e for e in record.get("scaling", []) if e["axis"] == axis]
        xs = [e["shape"][{"P": "P", "D": "bins", "batch": "batch"}[axis]] for e in entries]
        for key in ("torch_fp32", "triton_fp32", "triton_bf16"):
            ms = [e[key].get("forward_backward", {}).get("median_ms") for e in entries]
            mib = [e[key].get("forward_backward", {}).get("peak_mib") for e in entries]
            axes[0, col].plot(xs, ms, "o-", label=key)
            axes[1, col].plot(xs, mib, "o-", label=key)
        axes[0, col].set(title=f"forward+backward vs {axis}", ylabel="ms", xscale="log", yscale="log")
        axes[1, col].set(xlabel=axis, ylabel="peak MiB", xscale="log", yscale="log")
    axes[0, 0].legend()
    fig.suptitle(f"epipolar attention, 6-layer 'target' stack — {record['environment']['card']}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return str(path)


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=10, help="at least this many timed calls per measure")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--no-scaling", action="store_true", help="skip the P / D / batch scaling")
    parser.add_argument(
        "--sweep", action="store_true", help="time a few launch configurations of the kernels"
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="JSON path (default: see the module docstring)"
    )
    parser.add_argument("--commit", default=None, help="commit SHA to record when the checkout has no .git")
    return parser.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    if not torch.cuda.is_available():
        raise SystemExit("bench_attention.py needs a CUDA GPU (the fused path is timed on the card)")
    device = torch.device("cuda")
    torch.backends.cuda.matmul.allow_tf32 = False  # the fp32 reference is exact fp32
    torch.backends.cudnn.allow_tf32 = False
    env = environment(device, args.commit)
    record = {
        "benchmark": "bench_attention",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "environment": env,
        "timing": "triton.testing.do_bench median; memory: max_memory_allocated above the inputs",
        "headline": headline(device, args.reps, args.warmup),
    }
    record["kernels"] = kernels(device, args.reps, args.warmup, args.sweep)
    if not args.no_scaling:
        record["scaling"] = scaling(device, max(3, args.reps // 2), 1)
    out_dir = Path(os.environ["OUT"]) if os.environ.get("OUT") else REPO / "benchmarks" / "results"
    path = args.out or out_dir / f"attention_{card_slug(env['card'])}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    record["plot"] = plot(record, path.with_suffix(".png"))
    path.write_text(json.dumps(record, indent=2))
    print(format_table(record))
    print(f"wrote {path}" + (f" and {record['plot']}" if record["plot"] else " (no matplotlib: no plot)"))
    return record


if __name__ == "__main__":
    main()

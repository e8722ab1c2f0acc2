"""Is the compiled fused stack bound by the GPU or by the host?

The headline's compiled bf16 stack took 4.68 ms forward with autograd recording but 2.87 ms
without (``attention_stack_80cbc28_nvidia_h100.json``, CUDA graphs, TF32 dense parts), while in
fp32 the two were level (7.85 / 7.84 ms). The kernels are the same in both modes, so the
difference is either work the training graph adds on the GPU or host work that the GPU waits
for. This times each of the headline's three calls of :func:`bench_attention.stack_fns`
(``forward``, ``forward_backward``, ``inference``) four ways, each call alone (the GPU idle
before it, so these are not the headline's pipelined ``do_bench`` medians):

- ``host_ms``: from the call's start to its return (what the host spends enqueueing it);
- ``wall_ms``: the same up to ``torch.cuda.synchronize()`` after it;
- ``events_ms``: CUDA events around it, as ``do_bench`` takes them (includes the GPU's waits for
  the host);
- ``kernel_ms`` / ``span_ms``: under ``torch.profiler``, the summed duration of the call's GPU
  kernels and the time from its first kernel's start to its last one's end;
- ``host_profile``: cProfile's top functions by cumulative host time per call.

``--explain`` first records ``torch._dynamo.explain`` of the stack's forward (graphs, breaks).
What it found on an H100 with torch 2.11 (``compiled_timeline_80cbc28_nvidia_h100.json``): the
bf16 forward took 4.2 ms of host time for 2.8 ms of kernels, forward+backward 11.2 ms for
10.4 ms; the stack ran as 16 compiled graphs per forward (13 CUDA-graph replays), because
``vars(params).items()`` in the Triton backend's check broke the graph in every layer
(``graph_breaks_4210637_nvidia_h100.log``). So the compiled headline was host-bound and moved
with the host: 10.7 to 17.1 ms forward+backward for the same code on two machines.

    python -m benchmarks.tools.compiled_timeline [--explain] [--dtype bf16] [--tf32] [--reps 20] [--out timeline.json]
"""

from __future__ import annotations

import argparse
import datetime
import json
import statistics
import sys
import time
from pathlib import Path

import torch

from benchmarks.bench_attention import DTYPES, HEADLINE, stack_fns
from benchmarks.bench_reference import _events_median, environment

CALLS = ("forward", "forward_backward", "inference")


def _median(values: list[float]) -> float:
    return round(statistics.median(values), 4)


def _host_and_wall(call, reps: int) -> tuple[float, float]:
    host, wall = [], []
    for _ in range(reps):
        torch.cuda.synchronize()
        start = time.perf_counter()
        call()
        host.append(1e3 * (time.perf_counter() - start))
        torch.cuda.synchronize()
        wall.append(1e3 * (time.perf_counter() - start))
    return _median(host), _median(wall)


def _kernels(call, reps: int) -> tuple[float, float, int]:
    """Median summed kernel time, median first-to-last kernel span (ms) and kernels per call."""
    from torch.profiler import ProfilerActivity, profile

    sums, spans, counts = [], [], []
    for _ in range(reps):
        torch.cuda.synchronize()
        with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
            call()
            torch.cuda.synchronize()
        kernels = [e for e in prof.events() if e.device_type == torch.autograd.DeviceType.CUDA]
        if not kernels:
            raise RuntimeError("the profiler recorded no GPU kernels (CUPTI unavailable?)")
        sums.append(sum(e.time_range.elapsed_us() for e in kernels) / 1e3)
        spans.append((max(e.time_range.end for e in kernels) - min(e.time_range.start for e in kernels)) / 1e3)
        counts.append(len(kernels))
    return _median(sums), _median(spans), int(statistics.median(counts))


def _host_profile(call, reps: int, top: int = 30) -> list[dict]:
    """cProfile of ``reps`` calls: the ``top`` functions by cumulative host time (ms per call)."""
    import cProfile
    import pstats

    profiler = cProfile.Profile()
    torch.cuda.synchronize()
    profiler.enable()
    for _ in range(reps):
        call()
    profiler.disable()
    torch.cuda.synchronize()
    stats = pstats.Stats(profiler).stats
    rows = sorted(stats.items(), key=lambda kv: kv[1][3], reverse=True)[:top]
    return [
        {"function": f"{Path(file).name}:{line}({fn})", "calls": nc / reps,
         "own_ms": round(1e3 * tt / reps, 4), "cumulative_ms": round(1e3 * ct / reps, 4)}
        for (file, line, fn), (_, nc, tt, ct, _) in rows
    ]  # fmt: skip


def explain(dtype: str, device: torch.device) -> dict:
    """``torch._dynamo.explain`` of the stack's forward: how many graphs, and why it breaks."""
    torch._dynamo.reset()
    fns, _ = stack_fns(HEADLINE, "triton", DTYPES[dtype], device)
    result = torch._dynamo.explain(fns["forward"])()
    return {
        "graphs": result.graph_count,
        "graph_breaks": result.graph_break_count,
        "reasons": [
            {"reason": b.reason.splitlines()[0][:400],
             "where": [f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in b.user_stack[-4:]]}
            for b in result.break_reasons
        ],
    }  # fmt: skip


def timeline(dtype: str, tf32: bool, reps: int, device: torch.device) -> dict:
    torch._dynamo.reset()
    torch.backends.cuda.matmul.allow_tf32 = tf32
    fns, leaves = stack_fns(HEADLINE, "triton", DTYPES[dtype], device, "reduce-overhead")
    out = {}
    for name in CALLS:

        def call(fn=fns[name]):
            for leaf in leaves:  # as bench_reference.median_ms: no gradient accumulation
                leaf.grad = None
            fn()

        for _ in range(5):  # compile, record the graphs
            call()
        host, wall = _host_and_wall(call, reps)
        kernel, span, count = _kernels(call, max(3, reps // 4))
        out[name] = {
            "host_ms": host, "wall_ms": wall, "events_ms": round(_events_median(call, reps), 4),
            "kernel_ms": kernel, "span_ms": span, "kernels": count,
        }  # fmt: skip
        out[name]["host_profile"] = _host_profile(call, 10)
        print(name, out[name], flush=True)
    torch.backends.cuda.matmul.allow_tf32 = False
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dtype", nargs="+", default=["bf16", "fp32"], choices=sorted(DTYPES))
    parser.add_argument("--tf32", action="store_true", help="TF32 cuBLAS products for the dense parts")
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--explain", action="store_true", help="first, the graph breaks of each dtype's stack")
    parser.add_argument("--commit", default=None)
    parser.add_argument("--out", type=Path, default=Path("compiled_timeline.json"))
    args = parser.parse_args(argv)
    if not torch.cuda.is_available():
        print("compiled_timeline: needs a CUDA GPU (CUDA graphs, the profiler's GPU kernels)", file=sys.stderr)
        return 2
    device = torch.device("cuda")
    record = {
        "benchmark": "compiled_timeline",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "environment": environment(device, args.commit),
        "shape": HEADLINE.as_dict(),
        "setting": "6-layer target stack, triton backend, torch.compile reduce-overhead"
        + (", TF32 dense parts" if args.tf32 else ""),
        "runs": {},
    }
    if args.explain:
        record["explain"] = {dtype: explain(dtype, device) for dtype in args.dtype}
        print(json.dumps(record["explain"], indent=1), flush=True)
        args.out.write_text(json.dumps(record, indent=1))
    for dtype in args.dtype:
        record["runs"][dtype] = timeline(dtype, args.tf32, args.reps, device)
        args.out.write_text(json.dumps(record, indent=1))
    print(f"{'run':<24}{'host':>8}{'wall':>8}{'events':>8}{'kernels':>9}{'span':>8}  ms")
    for dtype, calls in record["runs"].items():
        for name, r in calls.items():
            print(f"{dtype + ' ' + name:<24}{r['host_ms']:>8.2f}{r['wall_ms']:>8.2f}{r['events_ms']:>8.2f}"
                  f"{r['kernel_ms']:>9.2f}{r['span_ms']:>8.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Hardware counters of the fused attention kernels under Nsight Compute: what limits them.

Each variant (kernel × storage dtype × launch overrides) runs in a child process of this script
under ``ncu``: the child builds one cross layer's operands at the headline shape (640×192 → 48×160
grid, D = 128, C = 128, 8 heads, batch 1; :func:`bench_attention.kernel_calls`), launches the
op twice, and ``ncu`` profiles every launch of that kernel (the record keeps the last one, after
the warm-up). Sections: speed of light, occupancy, launch statistics, warp states, schedulers,
memory and compute workload, instruction statistics; the full raw metric page is kept in the
JSON. The clocks are left alone (``--clock-control none``, as the device's METHOD.md asks), so
durations are the card's own and comparable with ``do_bench`` times of the same card.

Printed per variant: duration, the SM / L1 / L2 / DRAM throughputs as % of peak, achieved
occupancy, issue-slot use, L1 and L2 hit rates, and the largest warp-stall reasons (warps stalled
per issued instruction), which name the limiter.

Needs a CUDA GPU and ``ncu`` on the PATH (or ``--ncu PATH``); without them it says so and exits.

    python -m benchmarks.tools.ncu_attention --out $OUT/ncu_attention.json --commit SHA
    python -m benchmarks.tools.ncu_attention --variants fwd:bf16 fwd:bf16:pixels_fwd=2
"""

from __future__ import annotations

import argparse
import csv
import datetime
import io
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

SECTIONS = (
    "SpeedOfLight", "Occupancy", "LaunchStats", "WarpStateStats", "SchedulerStats",
    "MemoryWorkloadAnalysis", "ComputeWorkloadAnalysis", "InstructionStats",
)  # fmt: skip
KERNEL_NAMES = {"fwd": "epipolar_attention_fwd_kernel", "bwd": "epipolar_attention_bwd_kernel"}
# The cuda backend's kernels (csrc/, the extension): its whole layer runs, forward and backward.
CUDA_KERNEL_NAMES = {"cuda_fwd": "^attention_fwd_kernel", "cuda_bwd": "^attention_bwd_kernel"}
KERNELS = ("fwd", "bwd", "bwd_dattn", "bwd_nodx", *CUDA_KERNEL_NAMES)
DEFAULT_VARIANTS = (
    "fwd:bf16", "bwd:bf16", "bwd_dattn:bf16", "fwd:fp32", "bwd:fp32",
    "fwd:bf16:pixels_fwd=2", "bwd:bf16:pixels_bwd=2",
)  # fmt: skip
# Summary metrics (raw names; a name this ncu does not report is left out of the summary).
SUMMARY = {
    "duration_us": "gpu__time_duration.sum",
    "sm_pct": "sm__throughput.avg.pct_of_peak_sustained_elapsed",
    "l1_pct": "l1tex__throughput.avg.pct_of_peak_sustained_active",
    "l2_pct": "lts__throughput.avg.pct_of_peak_sustained_elapsed",
    "dram_pct": "gpu__dram_throughput.avg.pct_of_peak_sustained_elapsed",
    "occupancy_pct": "sm__warps_active.avg.pct_of_peak_sustained_active",
    "issue_pct": "smsp__issue_active.avg.pct_of_peak_sustained_active",
    "l1_hit_pct": "l1tex__t_sector_hit_rate.pct",
    "l2_hit_pct": "lts__t_sector_hit_rate.pct",
    "instructions": "smsp__inst_executed.sum",
    "tensor_pipe_pct": "sm__pipe_tensor_op_hmma_cycles_active.avg.pct_of_peak_sustained_active",
}
# Stall-reason metric families, the first one present wins: warps stalled per issued
# instruction, the same as a latency ratio, or PC-sampling counts (what WarpStateStats collects
# depends on the ncu version). (prefix, suffix) of the raw names around the reason.
STALL_FAMILIES = (
    ("smsp__average_warps_issue_stalled_", "_per_issue_active.ratio"),
    ("smsp__average_warp_latency_issue_stalled_", ".ratio"),
    ("smsp__pcsamp_warps_issue_stalled_", ""),
)


@dataclass(frozen=True)
class Variant:
    """One profiled launch: ``kernel`` (the Triton backend's fwd, bwd, bwd_dattn, bwd_nodx; the
    cuda backend's cuda_fwd, cuda_bwd), ``dtype`` (bf16, fp32), launch ``overrides``
    (``kernels.launch.OVERRIDES`` entries; Triton only)."""

    kernel: str
    dtype: str
    overrides: tuple[tuple[str, int | str], ...] = ()

    @classmethod
    def parse(cls, text: str) -> Variant:
        """``"bwd:bf16:pixels_bwd=2:fuse_dots=1"`` → Variant (checked)."""
        from depthformer.kernels.launch import parse_override

        kernel, _, rest = text.partition(":")
        dtype, _, extra = rest.partition(":")
        if kernel not in KERNELS or dtype not in ("bf16", "fp32"):
            raise ValueError(f"variant {text!r}: expected KERNEL:DTYPE[:KEY=VALUE...], "
                             f"KERNEL in {' '.join(KERNELS)}, DTYPE in bf16 fp32")  # fmt: skip
        if kernel in CUDA_KERNEL_NAMES and extra:
            raise ValueError(f"variant {text!r}: launch overrides apply to the Triton kernels only")
        try:
            overrides = tuple(parse_override(item) for item in filter(None, extra.split(":")))
        except ValueError as error:
            raise ValueError(f"variant {text!r}: {error}") from None
        return cls(kernel, dtype, overrides)

    @property
    def name(self) -> str:
        return ":".join([self.kernel, self.dtype, *(f"{k}={v}" for k, v in self.overrides)])


def child(variant: Variant) -> None:
    """Launch the variant's op twice on the GPU (run under ncu by :func:`profile`)."""
    import torch
    from depthformer.kernels import launch

    from benchmarks.bench_attention import DTYPES, kernel_calls

    if variant.kernel in CUDA_KERNEL_NAMES:
        from depthformer import testing

        case = testing.CASES_BY_NAME["default"]  # the headline layer: 48×160 grid, D = C = 128, 8 heads
        t, source, params, weights = testing.make_inputs(case, "cuda")
        for _ in range(2):
            testing.run_layer("cuda", t, source, params, weights, DTYPES[variant.dtype])
        torch.cuda.synchronize()
        return
    launch.OVERRIDES.update(dict(variant.overrides))
    fwd, bwd = kernel_calls(DTYPES[variant.dtype], torch.device("cuda"))
    call = {
        "fwd": fwd, "bwd": lambda: bwd(False), "bwd_dattn": lambda: bwd(True), "bwd_nodx": lambda: bwd(False, False),
    }[variant.kernel]  # fmt: skip
    for _ in range(2):
        call()
    torch.cuda.synchronize()


def parse_raw_csv(text: str) -> list[dict[str, str]]:
    """ncu's ``--page raw --csv`` output: a header row, a units row, one row per profiled launch.

    Returns one ``{metric: "value unit"}`` dict per launch (lines before the header, ncu's own
    ``==PROF==`` messages, are skipped)."""
    lines = [line for line in text.splitlines() if line.startswith('"')]
    rows = list(csv.reader(io.StringIO("\n".join(lines))))
    if len(rows) < 3:
        return []
    header, units = rows[0], rows[1]
    return [
        {name: (f"{value} {unit}".strip() if unit else value) for name, unit, value in zip(header, units, row)}
        for row in rows[2:]
    ]


# Microseconds per unit of ncu's durations: older releases spell the unit out, 2025.3 abbreviates it.
TIME_UNITS_US = {"nsecond": 1e-3, "ns": 1e-3, "usecond": 1.0, "us": 1.0, "msecond": 1e3, "ms": 1e3,
                 "second": 1e6, "s": 1e6}


def _number(text: str | None) -> float | None:
    if text is None:
        return None
    head = text.split(" ")[0].replace(",", "")
    try:
        return float(head)
    except ValueError:
        return None


def kernel_metrics(metrics: dict[str, str]) -> dict[str, str]:
    """The launch's metrics without ncu's own replay settings (``profiler__*``), which describe
    the profiler, not the kernel."""
    return {name: value for name, value in metrics.items() if not name.startswith("profiler__")}


def summarise(metrics: dict[str, str]) -> dict:
    """The summary metrics and the six largest stall reasons of one launch."""
    out = {key: _number(metrics.get(name)) for key, name in SUMMARY.items()}
    if out["duration_us"] is not None:
        unit = metrics[SUMMARY["duration_us"]].rpartition(" ")[2]
        if unit not in TIME_UNITS_US:
            raise ValueError(f"{SUMMARY['duration_us']}: unknown time unit {unit!r}")
        out["duration_us"] *= TIME_UNITS_US[unit]
    for prefix, suffix in STALL_FAMILIES:
        stalls = {
            name[len(prefix) : len(name) - len(suffix)]: _number(value)
            for name, value in metrics.items()
            if name.startswith(prefix) and name.endswith(suffix) and "not_issued" not in name
        }
        stalls = {k: v for k, v in stalls.items() if v is not None and "." not in k}
        if stalls:
            out["stall_metric"] = prefix + "<reason>" + suffix
            out["stalls_per_issue"] = dict(sorted(stalls.items(), key=lambda kv: -kv[1])[:6])
            break
    return {k: v for k, v in out.items() if v is not None}


def profile(variant: Variant, ncu: str, timeout: float) -> dict:
    """Run the variant's child under ncu; the last launch's metrics, or the error."""
    if variant.kernel in CUDA_KERNEL_NAMES:
        name = CUDA_KERNEL_NAMES[variant.kernel]
    else:
        name = KERNEL_NAMES["fwd" if variant.kernel == "fwd" else "bwd"]
    command = [
        ncu, "--clock-control", "none", "--csv", "--page", "raw", "--kernel-name", f"regex:{name}",
        *(arg for section in SECTIONS for arg in ("--section", section)),
        sys.executable, "-m", "benchmarks.tools.ncu_attention",
        "--child", variant.name,
    ]  # fmt: skip
    env = os.environ.copy()  # the child imports this module from the checkout
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(Path(__file__).resolve().parents[2]), env.get("PYTHONPATH")) if p)
    start = time.perf_counter()
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env, check=False)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s"}
    launches = parse_raw_csv(done.stdout)
    record: dict = {"seconds": round(time.perf_counter() - start, 1), "launches_profiled": len(launches)}
    if done.returncode != 0 or not launches:
        tail = (done.stderr or done.stdout).strip().splitlines()[-8:]
        return {**record, "error": f"ncu exited {done.returncode}, no metrics", "output_tail": tail}
    record["summary"] = summarise(launches[-1])
    record["metrics"] = kernel_metrics(launches[-1])
    return record


def format_table(results: dict[str, dict]) -> str:
    cols = ("duration_us", "sm_pct", "l1_pct", "l2_pct", "dram_pct", "occupancy_pct", "issue_pct", "l1_hit_pct")
    lines = [f"{'variant':34}" + "".join(f"{c[:-3] if c.endswith('_pct') else 'us':>9}" for c in cols) + "  stalls"]
    for name, r in results.items():
        if "summary" not in r:
            lines.append(f"{name:34} {r.get('error')}: {' | '.join(r.get('output_tail', []))[:200]}")
            continue
        s = r["summary"]
        cells = "".join(f"{s[c]:9.1f}" if c in s else f"{'-':>9}" for c in cols)
        stalls = " ".join(f"{k}={v:.2f}" for k, v in s.get("stalls_per_issue", {}).items())
        lines.append(f"{name:34}{cells}  {stalls}")
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS),
                        help="KERNEL:DTYPE[:KEY=VALUE...], e.g. bwd:bf16:pixels_bwd=2")  # fmt: skip
    parser.add_argument("--ncu", default=None, help="the ncu executable (default: from the PATH)")
    parser.add_argument("--timeout", type=float, default=180.0, help="seconds per variant")
    parser.add_argument("--out", type=Path, default=None, help="JSON record (default $OUT/ncu_attention.json)")
    parser.add_argument("--commit", default=None, help="commit SHA to record when the checkout has no .git")
    parser.add_argument("--resummarise", type=Path, default=None, metavar="RECORD",
                        help="recompute the summaries of a stored record from its raw metrics (no GPU); "
                             "written to --out, else in place")  # fmt: skip
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    try:
        args.variants = [Variant.parse(v) for v in args.variants]
    except ValueError as error:
        parser.error(str(error))
    return args


def resummarise(path: Path, out: Path, commit: str | None) -> dict:
    """Recompute each variant's summary of the record at ``path`` from its stored raw metrics
    (dropping the profiler's own settings from them)."""
    record = json.loads(path.read_text())
    for result in record["variants"].values():
        if "metrics" in result:
            result["metrics"] = kernel_metrics(result["metrics"])
            result["summary"] = summarise(result["metrics"])
    record["resummarised"] = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": commit,
    }
    out.write_text(json.dumps(record, indent=1) + "\n")
    return record


def main(argv: list[str] | None = None) -> dict | None:
    args = parse_args(argv)
    if args.child is not None:
        child(Variant.parse(args.child))
        return None
    if args.resummarise is not None:
        record = resummarise(args.resummarise, args.out or args.resummarise, args.commit)
        print(format_table(record["variants"]))
        return record
    import torch

    ncu = args.ncu or shutil.which("ncu")
    if not torch.cuda.is_available():
        raise SystemExit("ncu_attention.py needs a CUDA GPU")
    if ncu is None:
        raise SystemExit("ncu_attention.py needs Nsight Compute: no ncu on the PATH (give --ncu PATH)")
    from benchmarks.bench_reference import environment

    out = args.out or Path(os.environ.get("OUT", "/tmp")) / "ncu_attention.json"
    record = {
        "benchmark": "ncu_attention",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "environment": environment(torch.device("cuda"), args.commit),
        "ncu": subprocess.run([ncu, "--version"], capture_output=True, text=True, check=False).stdout.strip(),
        "shape": "640x192 -> 48x160 grid, D=128, C=128, 8 heads, batch 1 (one cross layer)",
        "sections": list(SECTIONS),
        "variants": {},
    }
    for variant in args.variants:
        print(f"== {variant.name} ...", flush=True)
        record["variants"][variant.name] = profile(variant, ncu, args.timeout)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(record, indent=1) + "\n")
    print(format_table(record["variants"]))
    print(f"wrote {out}")
    return record


if __name__ == "__main__":
    main()

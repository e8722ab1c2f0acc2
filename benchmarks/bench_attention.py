"""The fused Triton attention against the reference: time and memory of one layer and of the 6-layer stack.

Measures, in one process on one card (fp32 with TF32 off):

* **headline**: the 6-layer ``EpipolarTransformer(self_attention="target")`` at 640×192 (matching
  grid 48×160, P = 7680), D = 128, C = 128, 8 heads, batch 1: ``forward`` (autograd on),
  ``forward_backward`` (a fixed random cotangent of the cost volume, gradients to both feature
  maps and every parameter) and ``inference`` (no grad), for the reference (``backend="torch"``,
  fp32; bf16 too) and the fused paths (``backend="triton"`` and ``backend="cuda"``, fp32 and bf16); the speed-ups and
  memory ratios against the fp32 reference;
* **layer**: one cross layer (``epipolar_cross_attention``) at the headline shape for the
  reference (fp32) and both fused backends, ``triton`` and ``cuda`` (fp32, bf16), with the CUDA
  backend's speed-up over the Triton one;
* **profile**: one fused ``forward_backward`` of the headline stack under ``torch.profiler``:
  device time per custom op (per layer: total / calls) and the top kernels;
* **kernels**: one cross layer's forward and backward custom ops alone at the headline shape,
  with the bytes gathered, the atomics issued and the achieved rates, plus ptxas' register and
  spill counts; with ``--launch-sweep``, the same for a few launch configurations;
* **scaling** (``--sweep``): ``forward`` and ``forward_backward`` of the reference (fp32) and the
  fused path (fp32, bf16) along three axes from the headline shape, one axis at a time: the
  image 320×96, 640×192, 960×288, 1280×384 (grid h/4 × w/4), D ∈ {16, 32, 64, 128, 256}, batch
  ∈ {1, 2, 4}. ``quick`` (default): one cross layer (``epipolar_cross_attention``, cotangents on
  t_out and attn); ``full``: also the 6-layer stack; ``none``: skipped. A run that runs out of
  memory is recorded as ``{"error": "out of memory"}``;
* **memory_fit**: the fused layer's measured peak against the two memory models
  ``B·P·(H·C + H·D)·bytes`` (per-pixel state, docs/design.md) and ``B·P·D·C·bytes`` (a candidate
  volume): per-point ratios, a least-squares factor through the origin with its relative RMS
  residual, and the log-log exponent of the peak along D next to each model's own exponent.

Memory is ``torch.cuda.max_memory_allocated()`` above what was allocated before the call
(model and inputs). Times are ``triton.testing.do_bench`` medians. Every record names the card,
versions and commit (helpers shared with ``bench_reference.py``). The JSON is rewritten
(atomically) after every section and every scaling point, so a run cut short keeps its numbers
(``"complete": false``).

Usage::

    python -m benchmarks.bench_attention                     # headline, profile, kernels, layer sweep
    python -m benchmarks.bench_attention --sweep none        # no scaling sweep
    python -m benchmarks.bench_attention --sweep full        # also the 6-layer stack sweep (minutes more)
    python -m benchmarks.bench_attention --launch-sweep      # also time a few launch configurations
    python -m benchmarks.bench_attention --skip headline profile --sweep none --launch-sweep pixels
    python -m benchmarks.bench_attention --launch pixels_fwd=2 pixels_bwd=2  # the headline with overrides

Writes ``benchmarks/results/attention_<card>.json`` (or ``$OUT/attention_<card>.json`` when the
environment variable ``OUT`` is set, or ``--out``), ``attention_<card>.png`` (the layer sweep)
and ``attention_<card>_stack.png`` (the stack sweep) when matplotlib is installed, and prints a
table.
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import os
import time
import traceback
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import torch

from depthformer.testing import PARAM_NAMES, random_params
from benchmarks.bench_reference import FULL, Shape, _free, card_slug, environment, measure, transformer_inputs
from depthformer.models.attention import EpipolarTransformer
from depthformer.ops import EpipolarSource, epipolar_cross_attention

REPO = Path(__file__).resolve().parents[1]

DTYPES = {"fp32": torch.float32, "bf16": torch.bfloat16}
HEADLINE = replace(FULL, layers=6)
RESOLUTIONS = [(96, 320), (192, 640), (288, 960), (384, 1280)]  # image height, width
D_SCALING = [16, 32, 64, 128, 256]
B_SCALING = [1, 2, 4]
SCALING_RUNS = (("torch", "fp32"), ("triton", "fp32"), ("triton", "bf16"))
FUSED = ("triton", "cuda")  # the fused backends: same dense parts, Triton or CUDA C++ cores
LAYER_RUNS = (("torch", "fp32"), *((b, d) for b in FUSED for d in ("fp32", "bf16")))
SCALING_MEASURES = ("forward", "forward_backward")
AXIS_FIELD = {"P": "P", "D": "bins", "batch": "batch"}  # the shape field each axis varies
GRAPH_POOL_NOTE = (
    "not measured: CUDA graphs allocate their memory pool while recording (warm-up), before the "
    "measured call, so max_memory_allocated above the inputs misses it"
)
SWEEP_FWD = [(16, 4), (32, 4), (64, 4), (32, 8), (64, 8), (128, 8)]  # (block_d, num_warps)
SWEEP_BWD = [(16, 4), (32, 4), (16, 8), (32, 8)]
SWEEP_GROUPS = ("pixels", "backward", "tiles", "taps", "registers", "occupancy")  # --launch-sweep groups
SWEEP_MAXNREG = (168, 128)  # register caps of the "registers" group: 3 and 4 programs of 4 warps per SM
# bf16 only: 16 resident warps per SM by a 128-register cap with 32-bin tiles or 8 warps (offline for
# sm_90a with Triton 3.6 these spill 8-96 bytes a thread, the 8-warp backward with dattn 264), and the
# backward's fused products under the default cap (24 bytes).
SWEEP_OCCUPANCY = (
    ({"block_d_fwd": 32, "maxnreg_fwd": 128}, {}),
    ({"block_d_fwd": 32, "num_warps_fwd": 8, "maxnreg_fwd": 128}, {}),
    ({"num_warps_fwd": 8, "maxnreg_fwd": 128}, {}),
    ({}, {"num_warps_bwd": 8, "maxnreg_bwd": 128}),
    ({}, {"fuse_dots": 1}),
)
SWEEP_PIXELS = (2, 4)  # consecutive target pixels per program (L1 reuse of neighbouring epipolar lines)


def _cast_inputs(target, source, cotangent, dtype):
    target = target.detach().to(dtype).requires_grad_()
    context = source.context.detach().to(dtype).requires_grad_()
    return target, EpipolarSource(context, source.K, source.T_ctx_tgt, source.depth_bins), cotangent.to(dtype)


def _measure_all(fns: dict, names, leaves, device, reps: int, warmup: int) -> dict:
    record = {}
    for name in names:
        record[name] = measure(
            fns[name], device, reps, warmup, leaves if name == "forward_backward" else None
        )
        for leaf in leaves:
            leaf.grad = None
    return record


def stack_fns(shape: Shape, backend: str, dtype: torch.dtype, device, compile_mode: str | None = None):
    """forward / forward_backward / inference of the 6-layer ``target`` stack, and its leaves.

    ``compile_mode``: run the stack under ``torch.compile(mode=compile_mode)`` (the custom ops
    stay opaque; the dense parts around them are fused and, with ``"reduce-overhead"``, the
    whole call is replayed as a CUDA graph). The warm-up calls of :func:`measure` compile it.
    """
    torch.manual_seed(0)
    model = EpipolarTransformer(
        channels=shape.channels, heads=shape.heads, layers=shape.layers, self_attention="target"
    ).to(device=device, dtype=dtype)
    target, source, cotangent = _cast_inputs(*transformer_inputs(shape, device, seed=0), dtype)
    leaves = [target, source.context, *model.parameters()]

    def run(t, context):
        rebuilt = EpipolarSource(context, source.K, source.T_ctx_tgt, source.depth_bins)
        return model(t, rebuilt, backend=backend).attention

    if compile_mode is not None:
        run = torch.compile(run, mode=compile_mode)

    def forward():
        if compile_mode == "reduce-overhead":
            # A new iteration: without this, a forward whose backward never runs (the
            # "forward" timing) leaves CUDA-graph trees a pending backward, and every further
            # call leaves the graph's fast path (168 ms instead of 14 for bf16 on an H200,
            # attention_compiled_nvidia_h200.json).
            torch.compiler.cudagraph_mark_step_begin()
        return run(target, source.context)

    def forward_backward():
        torch.autograd.backward(forward(), cotangent)

    def inference():
        with torch.no_grad():
            forward()

    return {"forward": forward, "forward_backward": forward_backward, "inference": inference}, leaves


def layer_fns(shape: Shape, backend: str, dtype: torch.dtype, device):
    """forward / forward_backward of one cross layer (``epipolar_cross_attention``), and its leaves.

    The inputs of :func:`bench_reference.transformer_inputs` (forward motion, SID bins, every
    candidate valid), random layer parameters, cotangents on ``t_out`` (B, P, C) and ``attn``
    (B, P, D) (the last layer's outputs that reach the loss).
    """
    target, source, _ = _cast_inputs(*transformer_inputs(shape, device, seed=0), dtype)
    B, C, P, D = shape.batch, shape.channels, shape.h * shape.w, shape.bins
    t = target.detach().flatten(2).transpose(1, 2).contiguous().requires_grad_()  # (B, C, h, w) → (B, P, C)
    g = torch.Generator().manual_seed(1)
    params = random_params(C, shape.heads, g, device)
    params = replace(params, **{n: getattr(params, n).to(dtype).requires_grad_() for n in PARAM_NAMES})
    cot_t = torch.randn(B, P, C, generator=g).to(device=device, dtype=dtype)
    cot_attn = torch.randn(B, P, D, generator=g).to(device=device, dtype=dtype)
    leaves = [t, source.context, *(getattr(params, n) for n in PARAM_NAMES)]

    def forward():
        return epipolar_cross_attention(t, source, params, backend=backend)

    def forward_backward():
        torch.autograd.backward(forward(), [cot_t, cot_attn])

    return {"forward": forward, "forward_backward": forward_backward}, leaves


def layer(device, reps: int, warmup: int) -> dict:
    """One cross layer (``epipolar_cross_attention``) at the headline shape, every backend of
    ``LAYER_RUNS`` in this process: ``forward`` and ``forward_backward`` (cotangents on t_out and
    attn), and the CUDA backend's speed-up over the Triton one per dtype."""
    shape = replace(HEADLINE, layers=1)
    runs = {}
    for backend, dtype in LAYER_RUNS:
        name = f"{backend}_{dtype}"
        try:
            fns, leaves = layer_fns(shape, backend, DTYPES[dtype], device)
            runs[name] = _measure_all(fns, fns, leaves, device, reps, warmup)
        except Exception as error:  # noqa: BLE001 -- a broken run is recorded; the others still run
            traceback.print_exc()
            runs[name] = {"error": f"{type(error).__name__}: {error}".splitlines()[0]}
        fns = leaves = None
        _free(device)
    cuda_vs_triton = {
        dtype: ratios(runs[f"triton_{dtype}"], runs[f"cuda_{dtype}"]) for dtype in ("fp32", "bf16")
        if f"triton_{dtype}" in runs and f"cuda_{dtype}" in runs
    }  # fmt: skip
    return {"shape": shape.as_dict(), "runs": runs, "cuda_vs_triton": cuda_vs_triton,
            "vs_reference_fp32": {k: ratios(runs["torch_fp32"], v) for k, v in runs.items() if k != "torch_fp32"}}


def ratios(reference: dict, fused: dict) -> dict:
    """Speed-up (reference time / fused time) and memory ratio (reference peak / fused peak)."""
    out = {}
    for name, f in fused.items():
        r = reference.get(name, {})
        if "median_ms" in r and "median_ms" in f:
            out[name] = {"speedup": round(r["median_ms"] / f["median_ms"], 2)}
            if r.get("peak_bytes") is not None and f.get("peak_bytes") is not None:
                out[name]["memory_ratio"] = round(r["peak_bytes"] / max(f["peak_bytes"], 1), 2)
    return out


def headline_runs(
    compile_modes: tuple[str, ...] = (), tf32: bool = False, only: Sequence[str] = ()
) -> list[tuple[str, str, str | None, bool]]:
    """(backend, dtype, compile mode, TF32) of every headline run.

    Compiled runs are the fused path's. ``tf32``: every fused run once more with TF32 cuBLAS
    products (``torch.backends.cuda.matmul.allow_tf32``, the ``train.tf32`` option) for its fp32
    dense parts; the reference runs always use exact fp32 products. ``only``: keep the runs of
    these names (``_run_name``) and the fp32 reference, which every ratio needs.
    """
    runs = [
        ("torch", "fp32", None, False),
        ("torch", "bf16", None, False),
        *((backend, dtype, None, False) for backend in FUSED for dtype in ("fp32", "bf16")),
    ]
    runs += [(b, dtype, mode, False) for b in FUSED for mode in compile_modes for dtype in ("fp32", "bf16")]
    if tf32:
        runs += [(backend, dtype, mode, True) for backend, dtype, mode, _ in runs if backend in FUSED]
    if only:
        unknown = set(only) - {_run_name(*run) for run in runs}
        if unknown:
            raise ValueError(f"unknown headline runs {sorted(unknown)} (with these --compile / --tf32)")
        runs = [run for run in runs if run[0:2] == ("torch", "fp32") or _run_name(*run) in only]
    return runs


def _run_name(backend: str, dtype: str, mode: str | None, tf32: bool = False) -> str:
    compiled = "" if mode is None else f"_compiled_{mode.replace('-', '_')}"
    return f"{backend}_{dtype}{compiled}" + ("_tf32" if tf32 else "")


def headline(
    device, reps: int, warmup: int, compile_modes: tuple[str, ...] = (), tf32: bool = False, only: Sequence[str] = ()
) -> dict:
    runs, compile_stats = {}, {}
    for backend, dtype, mode, tf32_run in headline_runs(compile_modes, tf32, only):
        name = _run_name(backend, dtype, mode, tf32_run)
        start = time.perf_counter()
        torch.backends.cuda.matmul.allow_tf32 = tf32_run
        if mode is not None:
            # Each compiled run starts afresh: the runs share the layers' code, and their dtypes, grad
            # modes, TF32 flag and the layers' need_attention add up past dynamo's recompile limit
            # (8), after which it runs the frames eagerly (the TF32 runs were once timed at eager speed this way).
            torch._dynamo.reset()
            torch._dynamo.utils.counters.clear()
        try:
            fns, leaves = stack_fns(HEADLINE, backend, DTYPES[dtype], device, mode)
            extra = 3 if mode else 0  # compiled runs: warm-up calls that compile and record graphs
            runs[name] = _measure_all(fns, fns, leaves, device, reps, warmup + extra)
            if mode is not None:  # one graph is the aim: each break costs a graph launch and host work
                compile_stats[name] = _compile_stats()
            if mode == "reduce-overhead":
                for entry in runs[name].values():  # the graphs' memory pool predates the measured call
                    entry.update(peak_bytes=None, peak_mib=None, peak_note=GRAPH_POOL_NOTE)
        except Exception as error:  # noqa: BLE001 -- a broken run is recorded; the others still run
            traceback.print_exc()
            runs[name] = {"error": f"{type(error).__name__}: {error}".splitlines()[0]}
        torch.backends.cuda.matmul.allow_tf32 = False
        fns = leaves = None
        _free(device)
        print(f"headline {name}: {time.perf_counter() - start:.1f}s", flush=True)
    base = runs["torch_fp32"]
    return {
        "shape": HEADLINE.as_dict(),
        "runs": runs,
        "compile_stats": compile_stats,
        "vs_reference_fp32": {k: ratios(base, v) for k, v in runs.items() if k != "torch_fp32"},
    }


def _compile_stats() -> dict:
    """Dynamo's counters since the last ``counters.clear()``: graphs compiled, graph breaks by reason."""
    counters = torch._dynamo.utils.counters
    return {
        "unique_graphs": int(counters["stats"].get("unique_graphs", 0)),
        "graph_breaks": {reason.splitlines()[0][:200]: n for reason, n in counters["graph_break"].items()},
    }


def scaling_points(base: Shape = HEADLINE) -> list[tuple[list[str], Shape]]:
    """The distinct shapes of the three axes from ``base``, each with the axes it lies on."""
    points: dict[Shape, list[str]] = {}
    for H, W in RESOLUTIONS:
        points.setdefault(replace(base, height=H, width=W), []).append("P")
    for D in D_SCALING:
        points.setdefault(replace(base, bins=D), []).append("D")
    for B in B_SCALING:
        points.setdefault(replace(base, batch=B), []).append("batch")
    return [(axes, shape) for shape, axes in points.items()]


def scaling(kind: str, device, reps: int, warmup: int, on_point=None) -> list[dict]:
    """``forward`` / ``forward_backward`` of the reference fp32, fused fp32 and fused bf16 per point.

    Args:
        kind: ``"layer"`` (one cross layer) or ``"stack"`` (the 6-layer ``target`` stack).
        on_point: called with the list so far after every point (the caller saves the record).
    """
    out = []
    for axes, shape in scaling_points(replace(HEADLINE, layers=1) if kind == "layer" else HEADLINE):
        start = time.perf_counter()
        entry = {"axes": axes, "shape": shape.as_dict()}
        for backend, dtype in SCALING_RUNS:
            make = layer_fns if kind == "layer" else stack_fns
            try:
                fns, leaves = make(shape, backend, DTYPES[dtype], device)
                entry[f"{backend}_{dtype}"] = _measure_all(
                    fns, SCALING_MEASURES, leaves, device, reps, warmup
                )
            except torch.OutOfMemoryError as error:  # building the inputs ran out of memory
                message = str(error).splitlines()[0]
                entry[f"{backend}_{dtype}"] = {m: {"error": "out of memory", "message": message} for m in SCALING_MEASURES}  # fmt: skip
            except Exception as error:  # noqa: BLE001 -- a broken run is recorded; the sweep goes on
                traceback.print_exc()
                message = f"{type(error).__name__}: {error}".splitlines()[0]
                entry[f"{backend}_{dtype}"] = {m: {"error": message} for m in SCALING_MEASURES}
            fns = leaves = None
            _free(device)
        P, D, C, H, B = shape.h * shape.w, shape.bins, shape.channels, shape.heads, shape.batch
        entry["elements"] = {"B*P*D*C": B * P * D * C, "B*P*(H*C+H*D)": B * P * (H * C + H * D)}
        entry["seconds"] = round(time.perf_counter() - start, 1)
        out.append(entry)
        print(f"scaling {kind} {'/'.join(axes):<11} P={P:<6} D={D:<4} B={B}: {entry['seconds']}s", flush=True)
        if on_point is not None:
            on_point(out)
    return out


# --------------------------------------------------------------------------- memory models


def _lstsq_slope(xs: list[float], ys: list[float]) -> float | None:
    """Least-squares slope of ``ys`` on ``xs`` (with intercept); None for fewer than two points."""
    if len(xs) < 2:
        return None
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    return None if sxx == 0 else sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx


def _log_log_slope(points: list[dict], x: str, y: str) -> float | None:
    slope = _lstsq_slope([math.log(p[x]) for p in points], [math.log(p[y]) for p in points])
    return None if slope is None else round(slope, 3)


def _model_fit(measured: list[float], model: list[float]) -> dict:
    """``measured ≈ factor · model`` through the origin: factor, relative RMS residual, ratios."""
    factor = sum(m * y for m, y in zip(model, measured)) / sum(m * m for m in model)
    residual = math.sqrt(sum(((y - factor * m) / y) ** 2 for m, y in zip(model, measured)) / len(measured))
    ratio = [y / m for m, y in zip(model, measured)]
    return {
        "factor": round(factor, 4),
        "relative_rms_residual": round(residual, 4),
        "ratio_min": round(min(ratio), 4),
        "ratio_max": round(max(ratio), 4),
        "ratio_spread": round(max(ratio) / min(ratio), 3),  # 1.0: measured ∝ model exactly
    }


MEMORY_MODELS = {"per_pixel_state": "B*P*(H*C+H*D)*bytes", "candidate_volume": "B*P*D*C*bytes"}


def memory_fit(entries: list[dict]) -> dict:
    """Measured fused peak memory against ``B·P·(H·C+H·D)·bytes`` and ``B·P·D·C·bytes``.

    For each fused run and measure over every scaling point that ran: the per-point ratios, a
    fit through the origin per model, and the log-log exponent of the peak along the D axis next
    to each model's (the claim of docs/design.md: the peak follows the first, not the second). The
    reference fp32 is fitted too, as the control that does hold a candidate volume.
    """
    out = {"models": MEMORY_MODELS, "runs": {}}
    for run, dtype in [("torch", "fp32"), ("triton", "fp32"), ("triton", "bf16")]:
        element = torch.empty((), dtype=DTYPES[dtype]).element_size()
        for measure_name in SCALING_MEASURES:
            points = []
            for e in entries:
                peak = e.get(f"{run}_{dtype}", {}).get(measure_name, {}).get("peak_bytes")
                if not peak or peak <= 0:
                    continue  # out of memory, or not measured
                s = e["shape"]
                B, P, D, C, H = s["batch"], s["P"], s["bins"], s["channels"], s["heads"]
                points.append({
                    "axes": e["axes"], "P": P, "D": D, "B": B, "peak_bytes": peak,
                    "per_pixel_state": B * P * (H * C + H * D) * element,
                    "candidate_volume": B * P * D * C * element,
                })  # fmt: skip
            if not points:
                continue
            measured = [p["peak_bytes"] for p in points]
            result = {"bytes_per_element": element, "points": len(points)}
            for model in MEMORY_MODELS:
                result[model] = _model_fit(measured, [p[model] for p in points])
            d_axis = sorted((p for p in points if "D" in p["axes"]), key=lambda p: p["D"])
            if len(d_axis) >= 2:
                result["exponent_along_D"] = {
                    key: _log_log_slope(d_axis, "D", key) for key in ("peak_bytes", *MEMORY_MODELS)
                }
                result["exponent_along_D"]["measured"] = result["exponent_along_D"].pop("peak_bytes")
            fits = {model: result[model]["relative_rms_residual"] for model in MEMORY_MODELS}
            result["better_model"] = min(fits, key=fits.get)
            result["per_point"] = [
                {k: p[k] for k in ("axes", "P", "D", "B", "peak_bytes")}
                | {f"ratio_{m}": round(p["peak_bytes"] / p[m], 4) for m in MEMORY_MODELS}
                for p in points
            ]
            out["runs"][f"{run}_{dtype}_{measure_name}"] = result
    return out


# --------------------------------------------------------------------------- profile and kernels


def _device_us(event, self_only: bool) -> float:
    """Device time of a profiler event average in µs (the attribute name changed across torch versions)."""
    names = (
        ("self_device_time_total", "self_cuda_time_total")
        if self_only
        else ("device_time_total", "cuda_time_total")
    )
    for name in names:
        value = getattr(event, name, None)
        if value is not None:
            return float(value)
    return 0.0


def profile_stack(device, top: int = 24, tf32: bool = False) -> dict:
    """Device time per custom op and the top kernels of one fused forward+backward of the stack,
    for each fused backend: keys ``fp32`` and ``bf16`` (triton), ``cuda_fp32`` and ``cuda_bf16``.

    Eager (a CUDA-graph replay would hide the kernels); ``tf32``: with TF32 cuBLAS products for the
    fp32 dense parts, as the headline's ``*_tf32`` runs. A backend that cannot run is recorded
    with its error.
    """
    out = {"shape": HEADLINE.as_dict(), "layers": HEADLINE.layers, "tf32": tf32}
    for backend, dname in ((b, d) for b in FUSED for d in DTYPES):
        key = dname if backend == "triton" else f"{backend}_{dname}"
        try:
            out[key] = _profile_one(backend, DTYPES[dname], device, top, tf32)
        except Exception as error:  # noqa: BLE001 -- recorded; the other profiles still run
            traceback.print_exc()
            out[key] = {"error": f"{type(error).__name__}: {error}".splitlines()[0]}
        torch.backends.cuda.matmul.allow_tf32 = False
        _free(device)
    return out


def _profile_one(backend: str, dtype: torch.dtype, device, top: int, tf32: bool) -> dict:
    """One backend's profile of the headline stack (see :func:`profile_stack`)."""
    from torch.profiler import ProfilerActivity, profile

    torch.backends.cuda.matmul.allow_tf32 = tf32
    fns, leaves = stack_fns(HEADLINE, backend, dtype, device)
    for _ in range(2):  # compile and warm up
        fns["forward_backward"]()
        for leaf in leaves:
            leaf.grad = None
    torch.cuda.synchronize()
    with profile(activities=[ProfilerActivity.CPU, ProfilerActivity.CUDA]) as prof:
        fns["forward_backward"]()
        torch.cuda.synchronize()
    events = prof.key_averages()
    ops = {
        e.key: {
            "calls": e.count,
            "device_ms_total": round(_device_us(e, False) / 1e3, 4),
            "device_ms_per_call": round(_device_us(e, False) / 1e3 / max(e.count, 1), 4),
        }
        for e in events
        if e.key.startswith("depthformer::")
    }
    kernels_ = sorted(events, key=lambda e: _device_us(e, True), reverse=True)
    result = {
        "total_device_ms": round(sum(_device_us(e, True) for e in events) / 1e3, 3),
        "custom_ops": ops,
        "top_kernels": [
            {
                "name": e.key[:160],
                "calls": e.count,
                "self_device_ms_total": round(_device_us(e, True) / 1e3, 4),
            }
            for e in kernels_[:top]
            if _device_us(e, True) > 0
        ],
    }
    del fns, leaves, prof
    return result


def _compiled_stats() -> list[dict]:
    """ptxas registers / spills of every compiled variant of every Triton kernel in ``depthformer.kernels``."""
    import importlib
    import pkgutil

    import depthformer.kernels as package
    from triton.runtime.jit import JITFunction

    stats = []
    for info in pkgutil.iter_modules(package.__path__):
        module = importlib.import_module(f"{package.__name__}.{info.name}")
        for name, obj in vars(module).items():
            fn = obj if isinstance(obj, JITFunction) else getattr(obj, "fn", None)
            if (
                not isinstance(fn, JITFunction)
                or getattr(fn, "__module__", module.__name__) != module.__name__
            ):
                continue
            caches = getattr(fn, "device_caches", None) or {}
            for entry in caches.values():
                table = entry[0] if isinstance(entry, tuple) else entry
                for compiled in table.values() if isinstance(table, dict) else []:
                    compiled = (
                        compiled if hasattr(compiled, "n_regs") else getattr(compiled, "kernel", compiled)
                    )
                    stats.append({
                        "kernel": f"{info.name}.{name}",
                        "n_regs": getattr(compiled, "n_regs", None),
                        "n_spills": getattr(compiled, "n_spills", None),
                        "shared": getattr(getattr(compiled, "metadata", None), "shared", None),
                        "num_warps": getattr(getattr(compiled, "metadata", None), "num_warps", None),
                    })  # fmt: skip
    return stats


def kernel_calls(dtype: torch.dtype, device, shape: Shape = HEADLINE):
    """The custom ops of one cross layer at ``shape`` on fixed random operands, as two callables.

    Returns:
        fwd(need_attn=True): the forward op, with the attention output (the last layer's case)
        or without (the others'); bwd(with_dattn, need_dx=True): the backward op, with the
        attention's own cotangent (the last layer's case) or without, with or without the
        context gradient. Both run with the launch configuration current at the call.
    """
    from depthformer.ops import triton_backend as tb

    B, C, H, P = shape.batch, shape.channels, shape.heads, shape.h * shape.w
    _, source, _ = _cast_inputs(*transformer_inputs(shape, device, seed=1), dtype)
    g = torch.Generator(device=device).manual_seed(2)
    q = torch.randn(B, P, C, device=device, generator=g).to(dtype)
    w_blocks = tb.key_blocks(torch.randn(C, C, device=device, generator=g) * C**-0.5, H).to(dtype)
    c = torch.randn(B, P, H, device=device, generator=g)
    context, geometry = tb.channels_last_context(source.context), tb.geometry_rows(source.K, source.T_ctx_tgt)
    args = (context, geometry, source.depth_bins, q, w_blocks, c, 1e-5)
    s, attn, _, lse, alpha = tb.source_attention_fwd(*args)
    ds = torch.randn_like(s)
    dattn = torch.randn_like(attn)

    def fwd(need_attn: bool = True):
        return tb.source_attention_fwd(*args, need_attn)

    def bwd(with_dattn: bool, need_dx: bool = True):
        dattn_in = dattn if with_dattn else None
        return tb.source_attention_bwd(*args[:6], s, lse, alpha, ds, dattn_in, None, 1e-5, need_dx)

    return fwd, bwd


def kernels(device, reps: int, warmup: int, launch_sweep: Sequence[str] = (), on_progress=None) -> dict:
    """One cross layer's custom ops alone (forward, backward) at the headline shape, per dtype.

    ``launch_sweep``: groups of :data:`SWEEP_GROUPS` whose launch configurations are timed after
    the defaults (none: the defaults only).

    bf16 first (the training mode); ``on_progress(partial)`` is called after every row and every
    dtype, so a run cut short keeps what it measured.
    """
    from depthformer.kernels import launch

    shape = HEADLINE
    B, C, H, D, P = shape.batch, shape.channels, shape.heads, shape.bins, shape.h * shape.w
    out = {}
    for dname in ("bf16", "fp32"):
        dtype = DTYPES[dname]
        fwd, bwd = kernel_calls(dtype, device)

        configs = [({}, {})]  # the defaults, then the groups of ``launch_sweep`` in SWEEP_GROUPS' order
        if "pixels" in launch_sweep:
            configs += [({"pixels_fwd": n}, {}) for n in SWEEP_PIXELS]
            configs += [({}, {"pixels_bwd": n}) for n in SWEEP_PIXELS]
        if "backward" in launch_sweep:
            configs += [({}, {"fuse_dots": 1}), ({}, {"merge_taps": 1})]
            configs += [({}, {"fuse_dots": 1, "merge_taps": 1})]
            configs += [({}, {"deterministic": 1})]  # the fixed-point context gradient (two passes)
        if "tiles" in launch_sweep:
            configs += [({"block_d_fwd": bd, "num_warps_fwd": nw}, {}) for bd, nw in SWEEP_FWD]
            configs += [({}, {"block_d_bwd": bd, "num_warps_bwd": nw}) for bd, nw in SWEEP_BWD]
        if "taps" in launch_sweep:  # the tap table's rows one tile ahead, against the default
            fwd_default = launch.launch_config("fwd", D, C, H, dtype).prefetch_taps
            bwd_default = launch.launch_config("bwd", D, C, H, dtype).prefetch_taps
            configs += [({"prefetch_taps_fwd": int(not fwd_default)}, {}), ({}, {"prefetch_taps_bwd": int(not bwd_default)})]
            configs += [({"block_d_fwd": 32, "prefetch_taps_fwd": int(not fwd_default)}, {})]
        if "registers" in launch_sweep:  # a register cap for more programs per SM, then the defaults again
            configs += [({"maxnreg_fwd": cap}, {}) for cap in SWEEP_MAXNREG]
            configs += [({}, {"maxnreg_bwd": cap}) for cap in SWEEP_MAXNREG]
            configs += [({}, {})]  # the first rows of a process run slow on an H100: the defaults last too
        if "occupancy" in launch_sweep and dname == "bf16":
            configs += [*SWEEP_OCCUPANCY, ({}, {})]
        rows = []
        for fwd_cfg, bwd_cfg in configs:
            launch.OVERRIDES.clear()
            launch.OVERRIDES.update({**fwd_cfg, **bwd_cfg})
            row = {"overrides": dict(launch.OVERRIDES)}
            for kernel in ("fwd", "bwd", "bwd_dattn"):
                row[f"{kernel}_config"] = str(launch.launch_config(kernel, D, C, H, dtype))
            if fwd_cfg or not bwd_cfg:
                row["forward"] = measure(fwd, device, reps, warmup)
                # the other layers of a stack: no attention output
                row["forward_no_attn"] = measure(lambda fwd=fwd: fwd(False), device, reps, warmup)
            if bwd_cfg or not fwd_cfg:
                row["backward"] = measure(lambda bwd=bwd: bwd(False), device, reps, warmup)
                row["backward_with_dattn"] = measure(lambda bwd=bwd: bwd(True), device, reps, warmup)
                # Without the context gradient: no dX, no scatter; the difference is their cost.
                row["backward_no_dx"] = measure(lambda bwd=bwd: bwd(False, False), device, reps, warmup)
            rows.append(row)
            if on_progress is not None:
                on_progress({**out, dname: {"runs": rows, "complete": False}})
        launch.OVERRIDES.clear()
        element = torch.empty((), dtype=dtype).element_size()
        candidates = B * P * D
        traffic = {
            "candidates": candidates,
            "gathered_bytes_per_sweep": candidates * 4 * C * element,  # 4 bilinear taps × C channels
            "atomics_per_backward": candidates * 4 * C,  # fp32 atomic adds into the context gradient
            "sweeps": {"forward": 1, "forward_no_attn": 1, "backward": 1, "backward_with_dattn": 1, "backward_no_dx": 1},
        }
        for row in rows:
            for name in ("forward", "forward_no_attn", "backward", "backward_with_dattn", "backward_no_dx"):
                ms = row.get(name, {}).get("median_ms")
                if ms:
                    sweeps = traffic["sweeps"][name]
                    row[name]["gather_GBps"] = round(
                        sweeps * traffic["gathered_bytes_per_sweep"] / ms / 1e6, 1
                    )
                    if name not in ("forward", "forward_no_attn", "backward_no_dx"):
                        row[name]["Gatomics_per_s"] = round(traffic["atomics_per_backward"] / ms / 1e6, 2)
        out[dname] = {"traffic": traffic, "runs": rows}
        del fwd, bwd
        _free(device)
        if on_progress is not None:
            on_progress(out)
    try:
        out["compiled"] = _compiled_stats()
    except Exception as error:  # noqa: BLE001 -- diagnostics only, recorded in the JSON
        out["compiled"] = {"error": f"{type(error).__name__}: {error}".splitlines()[0]}
    return out


# --------------------------------------------------------------------------- output


def _cell(m: dict) -> str:
    if "median_ms" in m:
        mib = "-" if m.get("peak_mib") is None else f"{m['peak_mib']:.1f}"
        return f"{m['median_ms']:9.2f} ms {mib:>7} MiB"
    return f"{'OOM' if m.get('error') == 'out of memory' else m.get('error', '-'):>20}"


def format_table(record: dict) -> str:
    lines = []
    if "runs" in record.get("headline", {}):
        lines.append("6-layer stack (self_attention='target'), 640x192, D=128, C=128, 8 heads, B=1")
        width = max(14, *(len(name) + 1 for name in record["headline"]["runs"]))
        lines.append(f"{'run':<{width}}{'forward':>23}{'forward+backward':>23}{'inference':>23}")
        for name, run in record["headline"]["runs"].items():
            cells = [_cell(run.get(m, run)) for m in ("forward", "forward_backward", "inference")]
            lines.append(f"{name:<{width}}" + "".join(f"{c:>23}" for c in cells))
        for name, r in record["headline"]["vs_reference_fp32"].items():
            parts = [
                f"{k}: {v['speedup']}x faster"
                + (f", {v['memory_ratio']}x less memory" if "memory_ratio" in v else ", memory not measured")
                for k, v in r.items()
            ]
            lines.append(f"{name} vs torch_fp32: " + "; ".join(parts))
        for name, stats in record["headline"].get("compile_stats", {}).items():
            breaks = sum(stats["graph_breaks"].values())
            lines.append(f"{name}: {stats['unique_graphs']} graphs compiled, {breaks} graph breaks")
    if "runs" in record.get("layer", {}):
        lines.append("one cross layer, 640x192, D=128, C=128, 8 heads, B=1")
        for name, run in record["layer"]["runs"].items():
            cells = [_cell(run.get(m, run)) for m in ("forward", "forward_backward")]
            lines.append(f"{name:<14}" + "".join(f"{c:>23}" for c in cells))
        for dtype, r in record["layer"]["cuda_vs_triton"].items():
            lines.append(f"cuda_{dtype} vs triton_{dtype}: " + "; ".join(f"{k}: {v['speedup']}x" for k, v in r.items()))
    for dname, prof in (record.get("profile") or {}).items():
        if isinstance(prof, dict) and "custom_ops" in prof:
            parts = [
                f"{k.split('::')[-1]} {v['device_ms_per_call']:.3f} ms x{v['calls']}"
                for k, v in prof["custom_ops"].items()
            ]
            lines.append(f"profile {dname} (per call): " + ", ".join(parts))
    for kind in ("layer", "stack"):
        for entry in record.get("scaling", {}).get(kind, []):
            s = entry["shape"]
            cells = []
            for key in ("torch_fp32", "triton_fp32", "triton_bf16"):
                fb = entry.get(key, {}).get("forward_backward", {})
                cells.append(f"{key} {_cell(fb).strip()}")
            lines.append(
                f"{kind} fwd+bwd {'/'.join(entry['axes']):<11} P={s['P']:<6} D={s['bins']:<4} B={s['batch']}: "
                + " | ".join(cells)
            )
    for name, fit in (record.get("memory_fit") or {}).get("runs", {}).items():
        if not name.startswith("triton"):
            continue
        exp = fit.get("exponent_along_D", {})
        lines.append(
            f"memory fit {name}: per-pixel-state ratio {fit['per_pixel_state']['ratio_min']}-"
            f"{fit['per_pixel_state']['ratio_max']} (rms {fit['per_pixel_state']['relative_rms_residual']}), "
            f"volume ratio {fit['candidate_volume']['ratio_min']}-{fit['candidate_volume']['ratio_max']} "
            f"(rms {fit['candidate_volume']['relative_rms_residual']}); exponent in D: measured "
            f"{exp.get('measured')}, models {exp.get('per_pixel_state')} / {exp.get('candidate_volume')}"
        )
    for dname in DTYPES:
        for row in (record.get("kernels") or {}).get(dname, {}).get("runs", []):
            parts = [
                f"{k} {row[k]['median_ms']:.3f} ms"
                for k in ("forward", "backward", "backward_with_dattn")
                if "median_ms" in row.get(k, {})
            ]
            lines.append(f"kernels {dname} {row['overrides'] or 'default'}: " + ", ".join(parts))
    return "\n".join(lines)  # fmt: skip


def _positive(values):
    """Values with None / non-positive (OOM, not measured) replaced by NaN (a gap in the line)."""
    return [v if isinstance(v, (int, float)) and v > 0 else float("nan") for v in values]


def plot(entries: list[dict], title: str, path: Path) -> str | None:
    """Time and peak memory against P, D and the batch (log-log); gaps and "OOM" where a run failed.

    Returns the path written, or None without matplotlib or without any measured point.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    if not entries:
        return None
    fig, axes = plt.subplots(2, 3, figsize=(14, 7.5), squeeze=False)
    colors = {"torch_fp32": "C0", "triton_fp32": "C1", "triton_bf16": "C2"}
    styles = {"forward_backward": "o-", "forward": "s--"}
    legend = {}
    for col, axis in enumerate(("P", "D", "batch")):
        on_axis = sorted(
            (e for e in entries if axis in e["axes"]), key=lambda e: e["shape"][AXIS_FIELD[axis]]
        )
        xs = [e["shape"][AXIS_FIELD[axis]] for e in on_axis]
        top, bottom = axes[0, col], axes[1, col]
        drawn, failed = {"top": False, "bottom": False}, []
        for key, color in colors.items():
            for measure_name, style in styles.items():
                cells = [e.get(key, {}).get(measure_name, {}) for e in on_axis]
                label = f"{key} {measure_name.replace('_', '+')}"
                failed += [f"{label} at {x}: {c['error']}" for x, c in zip(xs, cells) if "error" in c]
                for ax, field, where in ((top, "median_ms", "top"), (bottom, "peak_mib", "bottom")):
                    values = _positive([c.get(field) for c in cells])
                    if not all(math.isnan(v) for v in values):  # a line with no point is left out
                        (line,) = ax.plot(xs, values, style, color=color, label=label)
                        legend.setdefault(label, line)
                        drawn[where] = True
        top.set(title=f"vs {axis}", ylabel="median ms")
        bottom.set(xlabel="P (pixels of the matching grid)" if axis == "P" else AXIS_FIELD[axis],
                   ylabel="peak MiB above inputs")  # fmt: skip
        if failed:
            top.text(
                0.02, 0.02, "\n".join(failed), transform=top.transAxes, fontsize=7, color="red", va="bottom"
            )
        for ax, where in ((top, "top"), (bottom, "bottom")):
            if drawn[where]:  # a log axis needs positive data (an empty one raises in tight_layout)
                ax.set_xscale("log", base=2)
                ax.set_yscale("log")
                ax.grid(True, which="both", alpha=0.3)
            else:
                ax.text(0.5, 0.5, "no measured point", ha="center", va="center", transform=ax.transAxes)
    if legend:
        fig.legend(list(legend.values()), list(legend), loc="lower center", ncol=3, fontsize=8)
    fig.suptitle(title)
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return str(path)


def _plots(record: dict, json_path: Path) -> dict:
    """The scaling plots; a plotting failure is recorded, never fatal (the numbers are in the JSON)."""
    plots = {}
    card = record["environment"]["card"]
    for kind, suffix, what in (
        ("layer", "", "one cross layer"),
        ("stack", "_stack", "6-layer 'target' stack"),
    ):
        entries = record.get("scaling", {}).get(kind)
        if not entries:
            continue
        path = json_path.with_name(json_path.stem + suffix + ".png")
        try:
            plots[kind] = plot(entries, f"epipolar attention, {what} - {card}", path)
        except Exception as error:  # noqa: BLE001
            traceback.print_exc()
            plots[kind] = {"error": f"{type(error).__name__}: {error}".splitlines()[0]}
    return plots


def replot(path: Path) -> dict:
    """Draw the scaling plots of the record at ``path`` beside it and note them in it (with the
    memory fit of the layer sweep where the record has none: a sweep cut off at its time limit).

    Raises:
        SystemExit: no such record, no scaling sweep in it, or matplotlib missing.
    """
    if not path.is_file():
        raise SystemExit(f"--replot: {path} not found")
    record = json.loads(path.read_text())
    if not record.get("scaling"):
        raise SystemExit(f"--replot: {path} holds no scaling sweep (run with --sweep quick or full)")
    if record["scaling"].get("layer") and "memory_fit" not in record:  # a sweep cut off before its fit
        record["memory_fit"] = memory_fit(record["scaling"]["layer"])
    plots = _plots(record, path)
    if not any(isinstance(p, str) for p in plots.values()):
        raise SystemExit(f"--replot: nothing drawn ({plots}); is matplotlib installed?")
    record["plots"] = plots
    _save(record, path)
    print("wrote", ", ".join(p for p in plots.values() if isinstance(p, str)))
    return record


def _save(record: dict, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n")
    os.replace(tmp, path)


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=10, help="at least this many timed calls per measure")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument(
        "--sweep", choices=("none", "quick", "full"), default="quick",
        help="scaling sweep: none; quick = one cross layer (default); full = also the 6-layer stack",
    )  # fmt: skip
    parser.add_argument("--sweep-reps", type=int, default=5, help="timed calls per measure in the sweep")
    parser.add_argument("--no-scaling", action="store_true", help="same as --sweep none")
    parser.add_argument("--skip", nargs="+", default=[], choices=("headline", "layer", "profile", "kernels"),
                        help="sections to leave out")  # fmt: skip
    parser.add_argument(
        "--launch-sweep", nargs="*", default=None, choices=SWEEP_GROUPS, metavar="GROUP",
        help=f"time a few launch configurations of the kernels: groups {', '.join(SWEEP_GROUPS)} (none named: all)",
    )  # fmt: skip
    parser.add_argument(
        "--launch", nargs="+", default=[], metavar="KEY=VALUE",
        help="launch overrides (kernels.launch.OVERRIDE_KEYS) for the headline's fused runs, e.g. pixels_fwd=2",
    )  # fmt: skip
    parser.add_argument(
        "--out", type=Path, default=None, help="JSON path (default: see the module docstring)"
    )
    parser.add_argument(
        "--replot", type=Path, default=None, metavar="JSON",
        help="only draw the scaling plots of a record (made where matplotlib was missing, e.g. the GPU machine)",
    )  # fmt: skip
    parser.add_argument(
        "--compile", nargs="+", default=[], choices=("default", "reduce-overhead"), metavar="MODE",
        help="also time the fused stack under torch.compile with these modes (default, reduce-overhead)",
    )  # fmt: skip
    parser.add_argument(
        "--tf32", action="store_true",
        help="also time every fused headline run with TF32 cuBLAS products for its dense parts (the profile: only with them)",
    )  # fmt: skip
    parser.add_argument(
        "--runs", nargs="+", default=[], metavar="NAME",
        help="headline runs to time (and the torch fp32 reference), e.g. triton_bf16_compiled_reduce_overhead_tf32",
    )  # fmt: skip
    parser.add_argument("--commit", default=None, help="commit SHA to record when the checkout has no .git")
    args = parser.parse_args(argv)
    if args.no_scaling:
        args.sweep = "none"
    if args.launch_sweep is not None and not args.launch_sweep:
        args.launch_sweep = list(SWEEP_GROUPS)
    args.launch = _launch_overrides(args.launch, parser)
    try:
        headline_runs(tuple(args.compile), args.tf32, args.runs)
    except ValueError as error:
        parser.error(str(error))
    return args


def _launch_overrides(items: list[str], parser: argparse.ArgumentParser) -> dict[str, int | str]:
    """``["pixels_fwd=2", "precision=tf32"]`` → ``{"pixels_fwd": 2, "precision": "tf32"}`` (checked keys)."""
    from depthformer.kernels.launch import parse_override

    try:
        return dict(parse_override(item) for item in items)
    except ValueError as error:
        parser.error(f"--launch {error}")


def _section(record: dict, name: str, path: Path, fn) -> None:
    """Run one section into ``record[name]``; an exception is recorded and the run goes on."""
    start = time.perf_counter()
    print(f"== {name} ...", flush=True)
    try:
        record[name] = fn()
    except Exception as error:  # noqa: BLE001 -- one broken section must not cost the others
        traceback.print_exc()
        record[name] = {"error": f"{type(error).__name__}: {error}".splitlines()[0]}
    record["seconds"][name] = round(time.perf_counter() - start, 1)
    _save(record, path)
    print(f"== {name}: {record['seconds'][name]}s", flush=True)


def main(argv=None) -> dict:
    args = parse_args(argv)
    if args.replot is not None:  # no GPU needed: the numbers are in the record
        return replot(args.replot)
    if not torch.cuda.is_available():
        raise SystemExit("bench_attention.py needs a CUDA GPU (the fused path is timed on the card)")
    device = torch.device("cuda")
    torch.backends.cuda.matmul.allow_tf32 = False  # the fp32 reference is exact fp32
    torch.backends.cudnn.allow_tf32 = False
    env = environment(device, args.commit)
    out_dir = Path(os.environ["OUT"]) if os.environ.get("OUT") else REPO / "benchmarks" / "results"
    path = args.out or out_dir / f"attention_{card_slug(env['card'])}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "benchmark": "bench_attention",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "environment": env,
        "tf32": "off, except the headline runs named *_tf32 (--tf32)" if args.tf32 else False,
        "timing": "triton.testing.do_bench median; memory: max_memory_allocated above the inputs",
        "options": {"reps": args.reps, "warmup": args.warmup, "sweep": args.sweep, "sweep_reps": args.sweep_reps,
                    "runs": args.runs,
                    "launch_sweep": args.launch_sweep, "launch": args.launch, "skip": args.skip, "compile": args.compile,
                    "tf32_runs": args.tf32},
        "complete": False,
        "seconds": {},
    }  # fmt: skip
    start = time.perf_counter()
    if "headline" not in args.skip:
        from depthformer.kernels import launch

        launch.OVERRIDES.update(args.launch)
        try:
            _section(
                record, "headline", path,
                lambda: headline(device, args.reps, args.warmup, tuple(args.compile), args.tf32, args.runs),
            )
        finally:
            launch.OVERRIDES.clear()
    if "layer" not in args.skip:
        _section(record, "layer", path, lambda: layer(device, args.reps, args.warmup))
    if "profile" not in args.skip:
        _section(record, "profile", path, lambda: profile_stack(device, tf32=args.tf32))
    if "kernels" not in args.skip:

        def save_partial(partial):
            record["kernels"] = {**partial, "complete": False}
            _save(record, path)

        _section(
            record, "kernels", path,
            lambda: kernels(device, args.reps, args.warmup, args.launch_sweep or (), save_partial),
        )
    if args.sweep != "none":
        record["scaling"] = {}
        for kind in ("layer", "stack") if args.sweep == "full" else ("layer",):
            sweep_start = time.perf_counter()
            print(f"== scaling {kind} ...", flush=True)

            def save_partial(points, kind=kind):
                record["scaling"][kind] = points
                _save(record, path)

            try:
                record["scaling"][kind] = scaling(kind, device, args.sweep_reps, 1, save_partial)
            except Exception as error:  # noqa: BLE001 -- the points so far are already saved
                traceback.print_exc()
                record["scaling"][f"{kind}_error"] = f"{type(error).__name__}: {error}".splitlines()[0]
            record["seconds"][f"scaling_{kind}"] = round(time.perf_counter() - sweep_start, 1)
            _save(record, path)
            print(f"== scaling {kind}: {record['seconds'][f'scaling_{kind}']}s", flush=True)
        if record["scaling"].get("layer"):
            try:
                record["memory_fit"] = memory_fit(record["scaling"]["layer"])
            except Exception as error:  # noqa: BLE001
                traceback.print_exc()
                record["memory_fit"] = {"error": f"{type(error).__name__}: {error}".splitlines()[0]}
    record["plots"] = _plots(record, path)
    record["seconds"]["total"] = round(time.perf_counter() - start, 1)
    record["complete"] = True
    _save(record, path)
    print(format_table(record))
    written = [str(p) for p in record["plots"].values() if isinstance(p, str)]
    print(
        f"wrote {path}"
        + (f" and {', '.join(written)}" if written else " (no plot: matplotlib missing or no sweep)")
    )
    return record


if __name__ == "__main__":
    main()

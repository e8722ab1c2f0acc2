"""Baselines of the reference path: parameters, peak memory and time.

Measures, in one process on one device:

* the parameter count of every network of the default model (:func:`count_parameters`);
* for each ``self_attention`` mode (``candidates``, ``target``, ``none``), the epipolar
  transformer **alone** (``EpipolarTransformer``, ``backend="torch"``) at 640×192, i.e. the
  matching grid ``h × w = 48 × 160``, ``D = C = 128``, ``L = 6``, 8 heads, batch 1, fp32 with
  TF32 off: median time and peak memory of

  - ``forward``: the training forward (autograd records the graph),
  - ``forward_backward``: forward, then backward of a fixed random cotangent of the cost
    volume (gradients reach both feature maps and every parameter),
  - ``inference``: forward under ``torch.no_grad()``;

* optionally (``--train-step``), one full training step of the default model: forward, the
  objective (paper §3.4) and backward (no optimiser step), batch 1 at 640×192.

Peak memory is ``torch.cuda.max_memory_allocated()`` after ``reset_peak_memory_stats()``,
minus what was allocated before the call (model, inputs): the memory the call itself needs.
Times are medians: ``triton.testing.do_bench`` when Triton imports (at least ``--reps`` timed
calls), else CUDA events over ``--reps`` calls after ``--warmup`` calls; on CPU,
``time.perf_counter``. A mode that runs out of memory is recorded as such.

Inputs are random but realistic: random feature maps, KITTI-like intrinsics
(``fx = 0.58 w``, ``fy = 1.92 h``, principal point at the centre) at the matching grid, the
matching context ``t−1`` one metre behind the target (``T_ctx_tgt`` translation ``(0, 0, +1)``
m, forward driving), so every candidate is in front of the context camera and in view; SID bins
0.1–100 m.

Usage::

    python -m benchmarks.bench_reference                  # the full run, on the GPU
    python -m benchmarks.bench_reference --train-step     # plus one full training step
    python -m benchmarks.bench_reference --tiny --device cpu   # a seconds-long smoke run

The JSON record goes to ``--out`` (default ``benchmarks/results/reference_<card>.json``,
``reference_<card>_tiny.json`` with ``--tiny``); a table is printed last.
"""

from __future__ import annotations

import argparse
import datetime
import gc
import json
import platform
import re
import statistics
import subprocess
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from depthformer import __version__ as depthformer_version
from depthformer.config import ModelConfig, load_config
from depthformer.data.batch import FrameBatch
from depthformer.geometry import depth_bins
from depthformer.losses.objective import compute_objective
from depthformer.models.attention import SELF_ATTENTION_MODES, EpipolarTransformer
from depthformer.models.depthformer import DepthFormer
from depthformer.models.factory import build_model, count_parameters
from depthformer.ops import EpipolarSource, epipolar_coordinates
from depthformer.training.checkpoint import git_commit

REPO = Path(__file__).resolve().parents[1]

MEASURES = ("forward", "forward_backward", "inference")
MIB = 2**20


@dataclass(frozen=True)
class Shape:
    """Problem size: image ``height × width``; the matching grid is a quarter of it."""

    height: int
    width: int
    channels: int
    bins: int
    layers: int
    heads: int
    batch: int

    @property
    def h(self) -> int:
        return self.height // 4

    @property
    def w(self) -> int:
        return self.width // 4

    def as_dict(self) -> dict[str, int]:
        return {**asdict(self), "h": self.h, "w": self.w, "P": self.h * self.w}


FULL = Shape(height=192, width=640, channels=128, bins=128, layers=6, heads=8, batch=1)
TINY = Shape(height=64, width=192, channels=16, bins=8, layers=2, heads=2, batch=1)
MIN_DEPTH, MAX_DEPTH = 0.1, 100.0


# --------------------------------------------------------------------------- environment


def _git(*args: str) -> str | None:
    try:
        result = subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return result.stdout.strip() if result.returncode == 0 else None


def _triton_version() -> str | None:
    try:
        import triton
    except ImportError:
        return None
    return triton.__version__


def card_name(device: torch.device) -> str:
    """``torch.cuda.get_device_name`` on a GPU, else ``"cpu"``."""
    return torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"


def card_slug(card: str) -> str:
    """A file-name form of the card: ``"NVIDIA H100 80GB HBM3"`` → ``"nvidia_h100_80gb_hbm3"``."""
    return re.sub(r"[^a-z0-9]+", "_", card.lower()).strip("_")


def environment(device: torch.device, commit: str | None) -> dict[str, object]:
    """Card, versions and commit for the JSON record (STYLE "Tests and benchmarks")."""
    status = _git("status", "--porcelain", "--untracked-files=no")
    return {
        "card": card_name(device),
        "device": str(device),
        "versions": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "triton": _triton_version(),
            "cuda": torch.version.cuda,
            "cudnn": torch.backends.cudnn.version() if device.type == "cuda" else None,
            "depthformer": depthformer_version,
        },
        "commit": commit if commit is not None else git_commit(),
        # A commit given on the command line means a copy without its own .git (the GPU box),
        # where `git status` answers for whatever repository encloses it: unknown, not dirty.
        "dirty": None if status is None or commit is not None else bool(status),
    }


# --------------------------------------------------------------------------- measurement


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _free(device: torch.device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def peak_bytes(fn: Callable[[], object], device: torch.device) -> tuple[int | None, int | None]:
    """Memory of one call above what was allocated before it (None, None on CPU).

    Returns:
        peak: the call's peak allocation.
        retained: what is still allocated when it returns, while its result is held (for a
            grad-enabled forward: the activations saved for backward).
    """
    if device.type != "cuda":
        fn()
        return None, None
    _free(device)
    _sync(device)
    base = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    result = fn()
    _sync(device)
    peak = torch.cuda.max_memory_allocated(device) - base
    retained = torch.cuda.memory_allocated(device) - base
    del result
    return peak, retained


def _events_median(fn: Callable[[], object], reps: int) -> float:
    times = []
    for _ in range(reps):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def median_ms(
    fn: Callable[[], object],
    device: torch.device,
    reps: int,
    warmup: int,
    grad_to_none: list[torch.Tensor] | None = None,
) -> tuple[float, str]:
    """Median time of ``fn`` in milliseconds, and the method used.

    ``grad_to_none`` tensors get ``.grad = None`` before every call, so backward timings do not
    include gradient accumulation.
    """

    def call() -> None:
        for tensor in grad_to_none or ():
            tensor.grad = None
        fn()

    for _ in range(warmup):
        call()
    _sync(device)
    if device.type != "cuda":
        times = []
        for _ in range(reps):
            start = time.perf_counter()
            call()
            times.append(1e3 * (time.perf_counter() - start))
        return statistics.median(times), "time.perf_counter median"
    try:
        from triton.testing import do_bench
    except ImportError:
        return _events_median(call, reps), f"CUDA events median of {reps}"
    # do_bench sizes its loops by time; ask for enough time that it runs >= reps calls.
    estimate = max(_events_median(call, 3), 1e-3)
    try:
        ms = do_bench(call, warmup=warmup * estimate, rep=1.5 * reps * estimate, return_mode="median")
    except torch.OutOfMemoryError:
        raise
    except Exception as error:  # a Triton driver problem must not cost the run: say so in the record
        reason = f"{type(error).__name__}: {error}".splitlines()[0]
        return _events_median(call, reps), f"CUDA events median of {reps} (do_bench failed: {reason})"
    return float(ms), f"triton.testing.do_bench median (>= {reps} calls)"


def measure(
    fn: Callable[[], object],
    device: torch.device,
    reps: int,
    warmup: int,
    grad_to_none: list[torch.Tensor] | None = None,
) -> dict[str, object]:
    """Time and peak memory of ``fn``; an out-of-memory error is recorded, not raised."""
    failure = None
    try:
        # Timed first: the warm-up calls also allocate the library workspaces (cuBLAS, cuDNN),
        # which then count as "before" and not as the call's own memory.
        ms, method = median_ms(fn, device, reps, warmup, grad_to_none)
        for tensor in grad_to_none or ():
            tensor.grad = None
        peak, retained = peak_bytes(fn, device)
    except torch.OutOfMemoryError as error:
        failure = str(error).splitlines()[0]
    if failure is not None:  # outside the handler, so the traceback's tensors are released
        _free(device)
        return {"error": "out of memory", "message": failure}
    return {
        "median_ms": round(ms, 4),
        "timing": method,
        "peak_bytes": peak,
        "peak_mib": None if peak is None else round(peak / MIB, 1),
        "retained_bytes": retained,
    }


# --------------------------------------------------------------------------- inputs


def kitti_like_intrinsics(height: int, width: int) -> torch.Tensor:
    """(3, 3) KITTI-average intrinsics at ``height × width`` (pixel centres at integers)."""
    return torch.tensor(
        [[0.58 * width, 0.0, 0.5 * width - 0.5], [0.0, 1.92 * height, 0.5 * height - 0.5], [0.0, 0.0, 1.0]]
    )


def forward_motion(batch: int, metres: float = 1.0) -> torch.Tensor:
    """(B, 4, 4) ``T_ctx_tgt`` of a context frame ``metres`` behind the target (forward drive)."""
    T = torch.eye(4).repeat(batch, 1, 1)
    T[:, 2, 3] = metres  # a target point at depth z sits at z + metres in the previous camera
    return T


def transformer_inputs(
    shape: Shape, device: torch.device, seed: int
) -> tuple[torch.Tensor, EpipolarSource, torch.Tensor]:
    """Target features, the context view and a cost-volume cotangent, all random but realistic.

    Returns:
        target_features: (B, C, h, w), requires grad.
        source: context features (B, C, h, w) (requires grad), K (B, 3, 3) at h×w, the forward
            motion ``T_ctx_tgt`` (B, 4, 4), SID bins (B, D) 0.1–100 m.
        cotangent: (B, D, h, w) gradient of the loss w.r.t. the cost volume.
    """
    g = torch.Generator().manual_seed(seed)
    B, C, h, w, D = shape.batch, shape.channels, shape.h, shape.w, shape.bins
    target = torch.randn(B, C, h, w, generator=g).to(device).requires_grad_()
    context = torch.randn(B, C, h, w, generator=g).to(device).requires_grad_()
    K = kitti_like_intrinsics(h, w).expand(B, 3, 3).contiguous().to(device)
    bins = depth_bins(D, MIN_DEPTH, MAX_DEPTH, "sid", device=device).expand(B, D).contiguous()
    source = EpipolarSource(context=context, K=K, T_ctx_tgt=forward_motion(B).to(device), depth_bins=bins)
    cotangent = torch.randn(B, D, h, w, generator=g).to(device)
    return target, source, cotangent


def random_frames(shape: Shape, device: torch.device, seed: int) -> FrameBatch:
    """A batch of random frames at ``height × width`` with contexts (−1, +1)."""
    g = torch.Generator().manual_seed(seed)
    B, H, W = shape.batch, shape.height, shape.width
    target = torch.rand(B, 3, H, W, generator=g)
    contexts = torch.rand(B, 2, 3, H, W, generator=g)
    batch = FrameBatch(
        target=target, contexts=contexts, target_photo=target, contexts_photo=contexts,
        K=kitti_like_intrinsics(H, W).expand(B, 3, 3).contiguous(), context_offsets=(-1, 1),
        matching_augmented=torch.zeros(B, dtype=torch.bool),
    )
    return batch.to(device)


# --------------------------------------------------------------------------- benchmarks


def bench_transformer(
    shape: Shape, mode: str, device: torch.device, reps: int, warmup: int, seed: int
) -> dict[str, object]:
    """The three measures of one ``self_attention`` mode (the transformer alone)."""
    torch.manual_seed(seed)
    transformer = EpipolarTransformer(
        channels=shape.channels, heads=shape.heads, layers=shape.layers, self_attention=mode,
        candidate_heads=shape.heads,
    ).to(device)
    target, source, cotangent = transformer_inputs(shape, device, seed)
    leaves = [target, source.context, *transformer.parameters()]

    def forward() -> torch.Tensor:
        return transformer(target, source, backend="torch").attention

    def forward_backward() -> None:
        torch.autograd.backward(forward(), cotangent)

    def inference() -> None:
        with torch.no_grad():
            forward()

    record: dict[str, object] = {"transformer_parameters": sum(p.numel() for p in transformer.parameters())}
    for name, fn in (("forward", forward), ("forward_backward", forward_backward), ("inference", inference)):
        record[name] = measure(fn, device, reps, warmup, leaves if name == "forward_backward" else None)
        for leaf in leaves:
            leaf.grad = None
    return record


def bench_train_step(
    shape: Shape, model: DepthFormer, device: torch.device, reps: int, warmup: int, seed: int
) -> dict:
    """One training step of the whole model: forward, objective, backward (no optimiser)."""
    model = model.to(device).train()
    batch = random_frames(shape, device, seed)
    generator = torch.Generator(device=device).manual_seed(seed)
    params = list(model.parameters())

    def step() -> None:
        compute_objective(model(batch, backend="torch"), batch, generator=generator).total.backward()

    record = measure(step, device, reps, warmup, params)
    model.zero_grad(set_to_none=True)
    return record


# --------------------------------------------------------------------------- output


def format_table(record: dict) -> str:
    """The per-mode numbers as a fixed-width table."""
    lines = [
        f"reference epipolar transformer on {record['card']} ({record['dtype']}, "
        f"{record['shapes']['height']}x{record['shapes']['width']}, D={record['shapes']['bins']}, "
        f"C={record['shapes']['channels']}, L={record['shapes']['layers']}, B={record['shapes']['batch']})",
        f"{'mode':<12}{'fwd ms':>10}{'fwd MiB':>10}{'fwd+bwd ms':>12}{'fwd+bwd MiB':>13}"
        f"{'infer ms':>10}{'infer MiB':>11}",
    ]

    def cells(entry: dict, width_ms: int, width_mib: int) -> str:
        if "error" in entry:
            return f"{'OOM':>{width_ms}}{'-':>{width_mib}}"
        mib = "-" if entry["peak_mib"] is None else f"{entry['peak_mib']:.0f}"
        return f"{entry['median_ms']:>{width_ms}.2f}{mib:>{width_mib}}"

    for mode, entry in record["modes"].items():
        lines.append(
            f"{mode:<12}{cells(entry['forward'], 10, 10)}{cells(entry['forward_backward'], 12, 13)}"
            f"{cells(entry['inference'], 10, 11)}"
        )
    if record.get("train_step"):
        lines.append(f"{'train step':<12}{'':>20}{cells(record['train_step'], 12, 13)}")
    counts = record["parameters"]
    lines.append("parameters: " + ", ".join(f"{k} {v:,}" for k, v in counts.items()))
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tiny", action="store_true", help="tiny sizes (CPU smoke test) instead of 640x192")
    parser.add_argument("--device", default=None, help="cuda or cpu (default: cuda if available)")
    parser.add_argument(
        "--modes", nargs="+", default=list(SELF_ATTENTION_MODES), choices=SELF_ATTENTION_MODES,
        help="self_attention modes to measure (default: all)",
    )
    parser.add_argument("--reps", type=int, default=20, help="timed calls per measure (>= 20 to report)")
    parser.add_argument("--warmup", type=int, default=3, help="untimed calls before timing")
    parser.add_argument("--train-step", action="store_true", help="also time one full training step")
    parser.add_argument("--out", type=Path, default=None, help="JSON output path")
    parser.add_argument("--commit", default=None, help="git commit to record (default: git rev-parse HEAD)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.reps < 1 or args.warmup < 0:
        parser.error("--reps must be >= 1 and --warmup >= 0")
    return args


def main(argv: list[str] | None = None) -> dict:
    """Run the benchmarks, write the JSON record, print the table; returns the record."""
    args = parse_args(argv)
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda":
        if device.index is None:
            device = torch.device("cuda", torch.cuda.current_device())
        torch.cuda.set_device(device)
    # The reference in true fp32: TF32 would change both the numbers and the speed.
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    torch.set_float32_matmul_precision("highest")

    shape = TINY if args.tiny else FULL
    if args.tiny:
        cfg = load_config(REPO / "configs" / "tiny.yaml").model
        cfg = replace(cfg, num_bins=shape.bins, matching_channels=shape.channels,
                      attention_layers=shape.layers, attention_heads=shape.heads)
    else:
        cfg = ModelConfig()
    record: dict[str, object] = {
        "benchmark": "reference_epipolar_transformer",
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        **environment(device, args.commit),
        "dtype": "float32",
        "tf32": False,
        "backend": "torch",
        "shapes": shape.as_dict(),
        "inputs": {},
        "model_config": {"self_attention": cfg.self_attention, "num_bins": cfg.num_bins,
                         "matching_channels": cfg.matching_channels, "attention_layers": cfg.attention_layers,
                         "attention_heads": cfg.attention_heads},
        "parameters": {},
        "modes": {},
        "train_step": None,
    }
    _, source, _ = transformer_inputs(shape, device, args.seed)
    valid = epipolar_coordinates(source)[1]
    record["inputs"] = {
        "K": source.K[0].tolist(),
        "T_ctx_tgt": source.T_ctx_tgt[0].tolist(),
        "depth_bins": f"sid {MIN_DEPTH}-{MAX_DEPTH} m",
        "valid_fraction": round(float(valid.float().mean()), 4),
        "features": "standard normal",
        "seed": args.seed,
    }
    del source, valid
    torch.manual_seed(args.seed)
    model = build_model(cfg)
    record["parameters"] = count_parameters(model)
    for mode in args.modes:
        record["modes"][mode] = bench_transformer(shape, mode, device, args.reps, args.warmup, args.seed)
        _free(device)
    if args.train_step:
        record["train_step"] = bench_train_step(shape, model, device, args.reps, args.warmup, args.seed)
    del model

    out = args.out or REPO / "benchmarks" / "results" / (
        f"reference_{card_slug(str(record['card']))}{'_tiny' if args.tiny else ''}.json"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {out}")
    print(format_table(record))
    return record


if __name__ == "__main__":
    main()

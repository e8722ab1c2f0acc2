"""One training step of the whole model per backend, precision and compile option.

What a user's step costs: :meth:`Trainer.train_step` (the self-supervised objective, backward,
Adam) of the configured model on a batch of random frames, timed with ``do_bench`` (at least
``--reps`` calls) after ``--warmup`` untimed steps, which also compile. Every variant starts from
the same initial weights, in one process, on one device, beside the torch fp32 reference.
Variants are named ``{backend}_{precision}[_tf32][_compiled][@TAG]`` (``@TAG``: a repeat): ``backend`` is
``model.attention_backend`` (``torch``, ``triton`` or ``cuda``), ``precision`` is ``train.precision``
(``fp32`` or ``bf16``), ``_tf32`` sets ``train.tf32``, ``_compiled`` ``train.compile=transformer``,
``_budget{GB|none}`` ``model.memory_budget_gb`` (the candidate stack's chunks; ``none``: unchunked).
Memory is the step's peak ``max_memory_allocated`` above what was allocated before it (the
model, the optimiser's state after the warm-up, the batch); for compiled variants too (no CUDA
graphs here).

    python -m benchmarks.bench_train_step [--config configs/kitti.yaml] [--set KEY=VALUE ...] \\
        [--variants torch_fp32 triton_bf16_tf32 triton_bf16_tf32_compiled] [--out step.json]
    python -m benchmarks.bench_train_step --tiny --device cpu --variants torch_fp32 torch_bf16   # CPU smoke
"""

from __future__ import annotations

import argparse
import datetime
import json
import re
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import torch

from benchmarks.bench_reference import Shape, _free, environment, measure, random_frames
from depthformer.config import Config, load_config
from depthformer.training.trainer import Trainer

REPO = Path(__file__).resolve().parents[1]

VARIANT = re.compile(
    r"^(torch|triton|cuda)_(fp32|bf16)(_tf32)?(_compiled)?(?:_budget(none|[0-9]+(?:\.[0-9]+)?))?$"
)
DEFAULT_VARIANTS = ("torch_fp32", "triton_fp32", "triton_bf16_tf32", "triton_bf16_tf32_compiled")
REFERENCE = "torch_fp32"


def variant_overrides(name: str) -> list[str]:
    """``"triton_bf16_tf32_compiled"`` → the config overrides of that variant. A suffix ``@TAG``
    (``torch_fp32@2``) names a repeat of the same variant: how far two runs of one variant
    drift apart is the yardstick for the gaps between variants.

    Raises:
        ValueError: not ``{torch|triton|cuda}_{fp32|bf16}[_tf32][_compiled][_budget{GB|none}][@TAG]``.
    """
    match = VARIANT.match(name.split("@", 1)[0])
    if match is None:
        raise ValueError(
            f"variant {name!r}: expected {{torch|triton|cuda}}_{{fp32|bf16}}[_tf32][_compiled][_budget{{GB|none}}]"
        )
    backend, precision, tf32, compiled, budget = match.groups()
    overrides = [
        f"model.attention_backend={backend}", f"train.precision={precision}",
        f"train.tf32={'true' if tf32 else 'false'}", f"train.compile={'transformer' if compiled else 'none'}",
    ]  # fmt: skip
    if budget is not None:  # the candidate stack's chunk budget; "none": unchunked
        overrides.append(f"model.memory_budget_gb={'null' if budget == 'none' else budget}")
    return overrides


def config_shape(cfg: Config) -> Shape:
    """The benchmark shape of ``cfg``'s model and data (for random frames of its size)."""
    m = cfg.model
    return Shape(
        height=cfg.data.height, width=cfg.data.width, channels=m.matching_channels, bins=m.num_bins,
        layers=m.attention_layers, heads=m.attention_heads, batch=cfg.train.batch_size,
    )  # fmt: skip


def time_variant(cfg: Config, device: torch.device, reps: int, warmup: int, seed: int) -> dict:
    """Median time and peak memory of one training step of ``cfg``'s model."""
    shape = config_shape(cfg)
    with tempfile.TemporaryDirectory() as run_dir:  # the trainer writes nothing before it saves
        # The trainer's sampler only counts the dataset: the step gets its batch from here.
        trainer = Trainer(cfg, run_dir, device, dataset=[None] * cfg.train.batch_size)
        batch = random_frames(shape, device, seed)
        started = time.perf_counter()
        losses = []
        for _ in range(warmup):  # the compiled variants compile here; Adam allocates its state
            losses.append(trainer.train_step(batch)["total"])
        warm_s = time.perf_counter() - started
        record = measure(lambda: trainer.train_step(batch), device, reps, 0)
        # The first step's loss is of the initial weights, the same in every variant: a check of the
        # backends against each other (the later ones also move with the updates' rounding).
        record.update(warmup_s=round(warm_s, 1), first_loss=round(losses[0], 6) if losses else None,
                      last_loss=round(losses[-1], 6) if losses else None,
                      chunk_pixels=trainer.model.transformer.last_chunk_pixels)
        if "error" not in record:
            record["inference"] = time_inference(trainer, batch, device, reps)
    torch.backends.cuda.matmul.allow_tf32 = False
    return record


def time_inference(trainer: Trainer, batch, device: torch.device, reps: int) -> dict:
    """The same model's no-grad forward in eval mode (what ``predict`` and ``evaluate`` run), in the
    variant's precision: median time and peak above the weights and the batch."""
    trainer.optimizer.zero_grad(set_to_none=True)
    trainer.model.eval()

    def forward() -> None:
        with torch.no_grad(), trainer._autocast():
            trainer.model(batch)

    result = measure(forward, device, reps, 1)
    trainer.model.train()
    if "median_ms" in result:
        result["frames_per_s"] = round(1e3 * batch.batch_size / result["median_ms"], 2)
    return result


# The paper's memory ablation (memory by depth bins D, channels C and layers L): one factor at a
# time from the paper's model (D = C = 128, L = 6).
ABLATION_DEFAULT = {"bins": 128, "channels": 128, "layers": 6}
ABLATION_VALUES = {"bins": (16, 48, 96, 128), "channels": (32, 48, 96, 128), "layers": (2, 4, 6)}
ABLATION_KEYS = {
    "bins": "model.num_bins", "channels": "model.matching_channels", "layers": "model.attention_layers",
}  # fmt: skip
# The reference with every volume kept (as the paper's code), and the fused path as a user gets it.
ABLATION_VARIANTS = ("torch_fp32_budgetnone", "triton_fp32")


def ablation_rows(
    default: dict[str, int] = ABLATION_DEFAULT, values: dict[str, tuple[int, ...]] = ABLATION_VALUES
) -> list[dict[str, int]]:
    """The (D, C, L) of every row of the memory ablation, ``default`` once."""
    rows = []
    for factor, options in values.items():
        for value in options:
            row = {**default, factor: value}
            if row not in rows:
                rows.append(row)
    return rows


def _absolute_peak_gib(fn, device: torch.device) -> float | None:
    """``max_memory_allocated`` during ``fn``, in GiB, everything allocated included (None on CPU)."""
    if device.type != "cuda":
        fn()
        return None
    _free(device)
    torch.cuda.synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    torch.cuda.synchronize(device)
    return round(torch.cuda.max_memory_allocated(device) / 2**30, 3)


def memory_row(cfg: Config, device: torch.device, seed: int) -> dict:
    """Train and test memory of ``cfg``'s model: a training step's peak after one warm-up step
    (weights, Adam's state, batch and activations) and a no-grad forward's peak in eval mode."""
    shape = config_shape(cfg)
    record: dict[str, object] = {}
    try:
        with tempfile.TemporaryDirectory() as run_dir:
            trainer = Trainer(cfg, run_dir, device, dataset=[None] * cfg.train.batch_size)
            batch = random_frames(shape, device, seed)
            trainer.train_step(batch)  # Adam's state exists from here on
            record["train_gib"] = _absolute_peak_gib(lambda: trainer.train_step(batch), device)
            trainer.optimizer.zero_grad(set_to_none=True)
            trainer.optimizer.state.clear()  # a test-time process holds the weights alone
            trainer.model.eval()

            def forward() -> None:
                with torch.no_grad(), trainer._autocast():
                    trainer.model(batch)

            record["test_gib"] = _absolute_peak_gib(forward, device)
            record["chunk_pixels"] = trainer.model.transformer.last_chunk_pixels
    except torch.OutOfMemoryError as error:
        record = {"error": "out of memory", "message": str(error).splitlines()[0]}
    _free(device)
    return record


def run_ablation(config_path: Path, overrides: list[str], variants: list[str], device: torch.device,
                 seed: int, rows: list[dict[str, int]]) -> dict[str, list[dict]]:
    """Every ablation row for each variant."""
    results: dict[str, list[dict]] = {}
    for name in variants:
        results[name] = []
        for row in rows:
            settings = [f"{ABLATION_KEYS[factor]}={value}" for factor, value in row.items()]
            cfg = load_config(config_path, [*overrides, *variant_overrides(name), *settings])
            results[name].append({**row, **memory_row(cfg, device, seed)})
            print("ablation", name, results[name][-1], flush=True)
        torch.backends.cuda.matmul.allow_tf32 = False
    return results


def record_header(benchmark: str, device: torch.device, commit: str | None, config_path: Path,
                  overrides: list[str]) -> dict:
    """The fields every training-step record starts with: what ran where, on which model."""
    base = load_config(config_path, overrides)
    return {
        "benchmark": benchmark,
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "environment": environment(device, commit),
        "config": str(config_path.relative_to(REPO)) if config_path.is_relative_to(REPO) else str(config_path),
        "overrides": overrides,
        "shape": config_shape(base).as_dict(),
        "self_attention": base.model.self_attention,
    }


def run_variants(record: dict, config_path: Path, overrides: list[str], variants: list[str],
                 measure: Callable[[Config], dict], device: torch.device, out: Path, echo: bool = False) -> None:
    """``record["runs"][name] = measure(cfg)`` for each variant, in a fresh compile cache; a broken
    variant is recorded with its error and the others still run. The record is written after each."""
    for name in variants:
        cfg = load_config(config_path, [*overrides, *variant_overrides(name)])
        torch._dynamo.reset()
        try:
            record["runs"][name] = measure(cfg)
        except Exception as error:  # noqa: BLE001 -- a broken variant is recorded; the others still run
            traceback.print_exc()
            record["runs"][name] = {"error": f"{type(error).__name__}: {error}".splitlines()[0]}
        torch.backends.cuda.matmul.allow_tf32 = False  # train.tf32 is process-wide; back to the default
        _free(device)
        if echo:
            print(name, record["runs"][name], flush=True)
        out.write_text(json.dumps(record, indent=1))


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=REPO / "configs" / "kitti.yaml")
    parser.add_argument("--tiny", action="store_true", help="configs/tiny.yaml (a CPU smoke test)")
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS))
    parser.add_argument("--device", default=None, help="cuda or cpu (default: cuda if available)")
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--commit", default=None)
    parser.add_argument("--out", type=Path, default=Path("train_step.json"))
    parser.add_argument("--ablation", action="store_true",
                        help="also the paper's memory ablation: train and test GiB by D, C and L")
    parser.add_argument("--ablation-variants", nargs="+", default=list(ABLATION_VARIANTS))
    parser.add_argument("--skip-steps", action="store_true", help="no step timings (with --ablation)")
    parser.add_argument("--ablation-default", type=int, nargs=3, default=None, metavar=("D", "C", "L"),
                        help="vary only this model, one row (a small model's smoke test)")
    args = parser.parse_args(argv)
    for name in [*args.variants, *(args.ablation_variants if args.ablation else [])]:
        try:
            variant_overrides(name)
        except ValueError as error:
            parser.error(str(error))
    if args.skip_steps:
        args.variants = []
    elif REFERENCE not in args.variants:
        args.variants.insert(0, REFERENCE)  # every ratio needs it
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    config_path = REPO / "configs" / "tiny.yaml" if args.tiny else args.config
    record = {
        **record_header("bench_train_step", device, args.commit, config_path, args.overrides),
        # train.tf32 sets cuBLAS's flag only: the convolutions run as cuDNN's flag says (PyTorch's
        # default: TF32 on), in every variant alike.
        "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
        "timing": "Trainer.train_step (objective, backward, Adam) on random frames; triton.testing.do_bench "
        "median on CUDA; memory: max_memory_allocated above the inputs, model and optimiser state",
        "runs": {},
    }
    def time_one(cfg: Config) -> dict:
        return time_variant(cfg, device, args.reps, args.warmup, args.seed)

    run_variants(record, config_path, args.overrides, args.variants, time_one, device, args.out, echo=True)
    if args.ablation:
        rows = ablation_rows()
        if args.ablation_default is not None:
            default = dict(zip(ABLATION_DEFAULT, args.ablation_default))
            rows = ablation_rows(default, {factor: (default[factor],) for factor in ABLATION_DEFAULT})
        record["ablation"] = {
            "measure": "absolute max_memory_allocated in GiB (weights, optimiser state, batch, activations; "
            "no CUDA context): train = a training step after one warm-up step, test = a no-grad forward in "
            "eval mode; one factor at a time from D = C = 128, L = 6",
            "runs": run_ablation(
                config_path, args.overrides, args.ablation_variants, device, args.seed, rows
            ),
        }
        record["ablation"]["plot"] = draw_ablation(record, args.out.with_suffix(".png"))
        args.out.write_text(json.dumps(record, indent=1))
        print_ablation(record["ablation"]["runs"])
    if args.variants:
        print_steps(record)
    return record


def draw_ablation(record: dict, path: Path) -> str | dict:
    """The ablation's figure beside the JSON (``tools/plot_memory_ablation``); never fatal: where
    it cannot be drawn (no matplotlib, e.g. on the GPU machine) the reason is recorded instead and
    ``python -m benchmarks.tools.plot_memory_ablation RECORD`` draws it later."""
    from benchmarks.tools.plot_memory_ablation import plot

    try:
        return str(plot(record, path))
    except SystemExit as error:
        return {"error": str(error)}


def print_ablation(runs: dict[str, list[dict]]) -> None:
    """The ablation as a table: one row per (D, C, L), train/test GiB per variant."""
    names = list(runs)
    print(f"{'D':>5}{'C':>5}{'L':>3}" + "".join(f"{name + ' train/test GiB':>34}" for name in names))
    for index, row in enumerate(runs[names[0]] if names else []):
        cells = []
        for name in names:
            entry = runs[name][index]
            ok = "error" not in entry
            cells.append(f"{entry.get('train_gib')}/{entry.get('test_gib')}" if ok else "OOM")
        print(f"{row['bins']:>5}{row['channels']:>5}{row['layers']:>3}" + "".join(f"{c:>34}" for c in cells))


def print_steps(record: dict) -> None:
    """The step timings as a table, against the torch fp32 reference."""
    reference = record["runs"][REFERENCE].get("median_ms")
    first = record["runs"][REFERENCE].get("first_loss")
    print(f"{'variant':<30}{'step ms':>10}{'vs ref':>8}{'peak MiB':>10}{'1st loss':>11}{'rel. to ref':>12}{'last loss':>11}")
    for name, run in record["runs"].items():
        if "median_ms" not in run:
            print(f"{name:<30}{run.get('error', 'failed')}")
            continue
        ratio = f"{reference / run['median_ms']:.2f}x" if reference else "-"
        mib = "-" if run.get("peak_mib") is None else f"{run['peak_mib']:.0f}"
        loss = run.get("first_loss")
        gap = f"{abs(loss - first) / abs(first):.1e}" if loss is not None and first else "-"
        last = run.get("last_loss")
        print(f"{name:<30}{run['median_ms']:>10.1f}{ratio:>8}{mib:>10}{loss if loss is not None else '-':>11}{gap:>12}"
              f"{last if last is not None else '-':>11}")


if __name__ == "__main__":
    main()

"""One training step of the whole model per backend, precision and compile option.

What a user's step costs: :meth:`Trainer.train_step` (the self-supervised objective, backward,
Adam) of the configured model on a batch of random frames, timed with ``do_bench`` (at least
``--reps`` calls) after ``--warmup`` untimed steps, which also compile. Every variant starts from
the same initial weights, in one process, on one device, beside the torch fp32 reference.
Variants are named ``{backend}_{precision}[_tf32][_compiled][@TAG]`` (``@TAG``: a repeat): ``backend`` is
``model.attention_backend`` (``torch`` or ``triton``), ``precision`` is ``train.precision``
(``fp32`` or ``bf16``), ``_tf32`` sets ``train.tf32``, ``_compiled`` ``train.compile=transformer``.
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
from pathlib import Path

import torch

from benchmarks.bench_reference import Shape, _free, environment, measure, random_frames
from depthformer.config import Config, load_config
from depthformer.training.trainer import Trainer

REPO = Path(__file__).resolve().parents[1]

VARIANT = re.compile(r"^(torch|triton)_(fp32|bf16)(_tf32)?(_compiled)?$")
DEFAULT_VARIANTS = ("torch_fp32", "triton_fp32", "triton_bf16_tf32", "triton_bf16_tf32_compiled")
REFERENCE = "torch_fp32"


def variant_overrides(name: str) -> list[str]:
    """``"triton_bf16_tf32_compiled"`` → the config overrides of that variant. A suffix ``@TAG``
    (``torch_fp32@2``) names a repeat of the same variant: how far two runs of one variant
    drift apart is the yardstick for the gaps between variants.

    Raises:
        ValueError: not ``{torch|triton}_{fp32|bf16}[_tf32][_compiled][@TAG]``.
    """
    match = VARIANT.match(name.split("@", 1)[0])
    if match is None:
        raise ValueError(f"variant {name!r}: expected {{torch|triton}}_{{fp32|bf16}}[_tf32][_compiled]")
    backend, precision, tf32, compiled = match.groups()
    return [
        f"model.attention_backend={backend}", f"train.precision={precision}",
        f"train.tf32={'true' if tf32 else 'false'}", f"train.compile={'transformer' if compiled else 'none'}",
    ]  # fmt: skip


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
                      last_loss=round(losses[-1], 6) if losses else None)
    torch.backends.cuda.matmul.allow_tf32 = False
    return record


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
    args = parser.parse_args(argv)
    for name in args.variants:
        try:
            variant_overrides(name)
        except ValueError as error:
            parser.error(str(error))
    if REFERENCE not in args.variants:
        args.variants.insert(0, REFERENCE)  # every ratio needs it
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    config_path = REPO / "configs" / "tiny.yaml" if args.tiny else args.config
    base = load_config(config_path, args.overrides)
    record = {
        "benchmark": "bench_train_step",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "environment": environment(device, args.commit),
        "config": str(config_path.relative_to(REPO)) if config_path.is_relative_to(REPO) else str(config_path),
        "overrides": args.overrides,
        "shape": config_shape(base).as_dict(),
        "self_attention": base.model.self_attention,
        # train.tf32 sets cuBLAS's flag only: the convolutions run as cuDNN's flag says (PyTorch's
        # default: TF32 on), in every variant alike.
        "cudnn_allow_tf32": torch.backends.cudnn.allow_tf32,
        "timing": "Trainer.train_step (objective, backward, Adam) on random frames; triton.testing.do_bench "
        "median on CUDA; memory: max_memory_allocated above the inputs, model and optimiser state",
        "runs": {},
    }
    for name in args.variants:
        cfg = load_config(config_path, [*args.overrides, *variant_overrides(name)])
        torch._dynamo.reset()
        try:
            record["runs"][name] = time_variant(cfg, device, args.reps, args.warmup, args.seed)
        except Exception as error:  # noqa: BLE001 -- a broken variant is recorded; the others still run
            traceback.print_exc()
            record["runs"][name] = {"error": f"{type(error).__name__}: {error}".splitlines()[0]}
        _free(device)
        print(name, record["runs"][name], flush=True)
        args.out.write_text(json.dumps(record, indent=1))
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
    return record


if __name__ == "__main__":
    main()

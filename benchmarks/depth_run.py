"""Shared by ``synthetic_depth.py`` and ``kitti_mini.py``: train for a budget, evaluate every output, write one record.

One benchmark run: train DepthFormer for a fixed number of steps (``train(cfg, run_dir)``, with
the trainer's ``train.max_minutes`` as a safety stop), evaluate **every** output with the
protocol of ``depthformer evaluate`` (:func:`~depthformer.evaluation.evaluate.run_evaluation`),
draw a few depth panels (:func:`~depthformer.demo.write_depth_images`) and write one JSON
record: card, versions and commit (``bench_reference.environment``), the config and its
overrides, steps requested and done, wall times, the training-loss summary
(``train_curve.summarise``) and the metrics table, which is printed last in the layout of the
paper's Table 2.

Outputs of a run named ``NAME`` under ``--out OUT``: ``OUT/NAME.json``,
``OUT/NAME/depth/depth_*.png`` and, unless ``--run-dir`` puts it elsewhere, the training folder
``OUT/NAME/run`` (``config.yaml``, ``metrics.jsonl``, ``checkpoints/last.pt``).
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from benchmarks.bench_reference import environment
from benchmarks.tools.probe_geometry import geometry_fit, pose_agreement
from benchmarks.tools.probe_layout import layout_probe
from benchmarks.tools.probe_volume_use import volume_use
from benchmarks.train_curve import summarise
from depthformer.config import Config, EvalConfig, config_to_dict, load_config
from depthformer.data.batch import collate_frames
from depthformer.data.kitti import KittiRawDataset
from depthformer.demo import write_depth_images
from depthformer.errors import DepthFormerError
from depthformer.evaluation.evaluate import (
    EvaluationResult,
    collate_evaluation,
    evaluation_dataset,
    run_evaluation,
)
from depthformer.evaluation.loading import load_model
from depthformer.models.factory import build_model, count_parameters
from depthformer.training.trainer import TrainResult, resolve_device, train
from depthformer.viz.files import write_json

REPO = Path(__file__).resolve().parents[1]

# Rows of the depth panels: image, ground truth, then these outputs.
PANEL_OUTPUTS = ("decoded_s0", "high_response", "ssim_argmin", "teacher")
# Epochs never end a benchmark run: its budget is --steps (and --max-minutes).
UNLIMITED_EPOCHS = 1_000_000


def add_run_arguments(parser: argparse.ArgumentParser, config: Path, out: Path) -> None:
    """The options both scripts share (each with its help text)."""
    parser.add_argument("--config", type=Path, default=config,
                        help=f"YAML differences from the defaults (default: {config.relative_to(REPO)})")
    parser.add_argument("--steps", type=int, default=500, help="training steps (the budget; default 500)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override applied last, e.g. --set model.num_bins=128 (repeatable)")
    parser.add_argument("--out", type=Path, default=out, help="output folder (default: %(default)s)")
    parser.add_argument("--name", default="main", help="run name: OUT/NAME.json and OUT/NAME/ (default: main)")
    parser.add_argument("--run-dir", type=Path, default=None,
                        help="training folder with the checkpoint (default: OUT/NAME/run)")
    parser.add_argument("--max-minutes", type=float, default=None,
                        help="safety stop: end training at the step boundary where the next step would pass M minutes "
                             "(recorded as stopped_early), then evaluate")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available)")
    parser.add_argument("--commit", default=None, help="commit to record when the checkout has no .git")
    parser.add_argument("--workers", type=int, default=2, help="data loader workers per run (default 2)")
    parser.add_argument("--images", type=int, default=4, help="depth panels to write (default 4)")
    parser.add_argument("--threads", type=int, default=4,
                        help="torch CPU threads of this process (concurrent runs share the cores; default 4)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from the run dir's last checkpoint (a run stopped by --max-minutes, a signal "
                             "or a crash after training); the budget counts the steps already done")
    parser.add_argument("--matmul-precision", choices=("highest", "high"), default="high",
                        help="sets train.tf32, the trainer's cuBLAS TF32 switch: 'high' allows TF32 on the GPU (default)")


def check_run_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Reject budgets and counts that cannot run."""
    if args.steps < 1 or args.threads < 1 or args.workers < 0 or args.images < 0:
        parser.error("--steps and --threads must be >= 1, --workers and --images >= 0")
    if args.max_minutes is not None and args.max_minutes <= 0:
        parser.error("--max-minutes must be > 0")
    if not args.name or "/" in args.name:
        parser.error("--name must be a plain file name")


def run_config(args: argparse.Namespace, script_overrides: Sequence[str]) -> tuple[Config, list[str]]:
    """The config of the run: ``--config``, then the budget (with ``train.tf32`` as
    ``--matmul-precision`` says) and the script's settings, then ``--set``.

    Returns:
        The resolved config and the overrides applied on top of the file, in order.
    """
    budget = [f"train.max_steps={args.steps}", f"train.epochs={UNLIMITED_EPOCHS}", f"data.num_workers={args.workers}",
              # the one switch: the trainer sets cuBLAS's TF32 flag from it, process-wide
              f"train.tf32={str(args.matmul_precision == 'high').lower()}"]
    if args.max_minutes is not None:
        budget.append(f"train.max_minutes={args.max_minutes:f}")  # YAML reads '1e-06' as a string
    overrides = [*budget, *script_overrides, *args.overrides]
    return load_config(args.config, overrides), overrides


def eval_overrides(overrides: Sequence[str]) -> list[str]:
    """The ``eval.*`` overrides: they change the split's protocol preset (as in ``depthformer evaluate``)."""
    return [item for item in overrides if item.strip().startswith("eval.")]


def run_folder(args: argparse.Namespace) -> Path:
    """``OUT/NAME``: depth panels and per-run inputs (split lists, ground truth)."""
    return args.out / args.name


@dataclass(frozen=True)
class Training:
    """A finished (or stopped) training run.

    Attributes:
        result: the trainer's result (last step, checkpoint, interrupted, out_of_time).
        seconds: wall time of ``train`` (model building and the loop), seconds.
        peak_memory_gib: peak of ``torch.cuda.max_memory_allocated``, GiB (None on CPU).
        run_dir: the training folder.
    """

    result: TrainResult
    seconds: float
    peak_memory_gib: float | None
    run_dir: Path


def train_for_budget(cfg: Config, run_dir: Path, device: torch.device, resume: bool = False) -> Training:
    """Train with ``cfg`` (``train.max_steps``, ``train.max_minutes``) into ``run_dir``, from its
    last checkpoint with ``resume`` (the trainer runs at least one more step)."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    start = time.perf_counter()
    result = train(cfg, run_dir, device=str(device), resume="last" if resume else None)
    seconds = time.perf_counter() - start
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    return Training(result, seconds, peak, run_dir)


@dataclass(frozen=True)
class Evaluation:
    """Every output evaluated on the test set, and the panels drawn.

    Attributes:
        result: the metrics per output.
        report: ``run_evaluation``'s JSON report (protocol, split, ground truth, …).
        images: the depth panel PNGs.
        seconds: wall time of evaluation and panels, seconds.
        volume_use: the decoded depth with the cost volume as computed, zeroed, uniform, another
            frame's and mirrored (``probe_volume_use.volume_use``): whether the multi-frame
            network uses it, and its content.
        geometry: on synthetic data, how much of the true parallax the predicted depth and pose
            explain (``probe_geometry.geometry_fit``); on KITTI raw, the predicted camera motion
            against the OXTS one (``probe_geometry.pose_agreement``); None otherwise.
        layout: the scores of depth that ignores the frame, and how much of each frame's own
            depth (beyond the test set's layout) each output explains (``probe_layout.layout_probe``).
    """

    result: EvaluationResult
    report: dict[str, Any]
    images: list[Path]
    seconds: float
    volume_use: dict[str, Any]
    geometry: dict[str, Any] | None = None
    layout: dict[str, Any] | None = None


def evaluate_run(
    checkpoint: Path, split: str, device: torch.device, image_dir: Path, images: int, numbers: Path,
    overrides: Sequence[str] = (), data_root: str | Path | None = None, gt_path: Path | None = None,
    split_file: Path | None = None,
) -> Evaluation:
    """``depthformer evaluate`` on the checkpoint, the volume-use probe, then ``images`` panels of
    evenly spaced test frames. The numbers are written to ``numbers`` (JSON) before the panels, so
    that nothing measured is lost to a later failure.

    Args:
        checkpoint: the trained checkpoint.
        split: a protocol preset and test set (``synthetic``, ``eigen``, …).
        device: where the model runs.
        image_dir: folder of the panels.
        images: number of panels.
        numbers: where the evaluation, volume-use and geometry numbers are written first.
        overrides: ``eval.*`` overrides of the preset.
        data_root, gt_path, split_file: as for ``run_evaluation``.
    """
    start = time.perf_counter()
    result, report = run_evaluation(checkpoint, split, data_root, out=None, gt_path=gt_path, split_file=split_file,
                                    device=str(device), overrides=overrides)
    loaded = load_model(checkpoint, device)
    dataset = evaluation_dataset(loaded.config, split, data_root, gt_path, split_file)
    batches = DataLoader(dataset, batch_size=loaded.config.train.batch_size, collate_fn=collate_evaluation)
    protocol = EvalConfig(**report["protocol"])
    volume = volume_use(loaded.model, batches, protocol, device)
    layout = layout_probe(loaded.model, batches, protocol, device)
    geometry = None
    if split == "synthetic":  # true depth and poses
        frames = DataLoader(dataset, batch_size=loaded.config.train.batch_size, collate_fn=collate_frames)
        geometry = geometry_fit(loaded.model, frames, device)
    elif split in ("eigen", "eigen_benchmark") and split_file is not None and data_root is not None:
        cfg = loaded.config
        posed = KittiRawDataset(data_root, split_file, cfg.data.height, cfg.data.width, cfg.data.context_offsets,
                                load_poses=True)  # fmt: skip
        frames = DataLoader(posed, batch_size=cfg.train.batch_size, collate_fn=collate_frames)
        geometry = pose_agreement(loaded.model, frames, device, "OXTS (depthformer.data.kitti_oxts)")
    write_json(numbers, {**report, "volume_use": volume, "geometry": geometry, "layout": layout})
    picked = np.unique(np.linspace(0, len(dataset) - 1, num=min(images, len(dataset))).round().astype(int))
    loader = DataLoader(Subset(dataset, picked.tolist()), batch_size=1, collate_fn=collate_evaluation)
    paths = write_depth_images(loaded.model, loader, image_dir, device, images, PANEL_OUTPUTS) if images else []
    return Evaluation(result, report, paths, time.perf_counter() - start, volume, geometry, layout)


def model_sizes(cfg: Config) -> dict[str, Any]:
    """Input size and the model's sizes (the paper's are ``model_sizes(Config())``: 640×192, D = C = 128, …)."""
    m = cfg.model
    return {
        "height": cfg.data.height, "width": cfg.data.width, "num_bins": m.num_bins,
        "matching_channels": m.matching_channels, "attention_layers": m.attention_layers,
        "attention_heads": m.attention_heads, "self_attention": m.self_attention,
    }


def model_summary(cfg: Config) -> dict[str, Any]:
    """:func:`model_sizes` plus how the run computed (backend, batch, precision)."""
    return {
        **model_sizes(cfg), "attention_backend": cfg.model.attention_backend, "batch_size": cfg.train.batch_size,
        "precision": cfg.train.precision, "float32_matmul_precision": "high" if cfg.train.tf32 else "highest",
    }


def _training_summary(run_dir: Path) -> dict[str, Any] | None:
    """First-10 % vs last-10 % losses and the logged curve (None when nothing was logged)."""
    metrics = run_dir / "metrics.jsonl"
    if not metrics.is_file() or not metrics.read_text().strip():
        return None
    summary = summarise(metrics)
    return summary if summary["logged_records"] else None


def build_record(
    benchmark: str, setting: str, args: argparse.Namespace, command: Sequence[str], cfg: Config,
    overrides: Sequence[str], data: dict[str, Any], training: Training, evaluation: Evaluation,
    device: torch.device, prepare_seconds: float, total_seconds: float,
) -> dict[str, Any]:
    """The JSON record of one run: environment, command and config, steps and times, evaluation."""
    result = training.result
    report = {k: v for k, v in evaluation.report.items() if k not in ("config", "commit", "torch", "device")}
    return {
        "benchmark": benchmark,
        "name": args.name,
        "setting": setting,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        **environment(device, args.commit),
        "command": " ".join(command),
        "config_file": str(args.config),
        "overrides": list(overrides),
        "model": model_summary(cfg),
        "paper_model": model_sizes(Config()),
        "parameters": count_parameters(build_model(cfg.model)),
        "data": data,
        "steps_requested": args.steps,
        "steps_done": result.step,
        "stopped_early": result.out_of_time or result.interrupted,
        "stop_reason": "max_minutes" if result.out_of_time else "signal" if result.interrupted else None,
        "max_minutes": args.max_minutes,
        "wall_seconds": {"prepare": round(prepare_seconds, 1), "train": round(training.seconds, 1),
                         "evaluate": round(evaluation.seconds, 1), "total": round(total_seconds, 1)},
        "train_samples_per_s": round(result.step * cfg.train.batch_size / max(training.seconds, 1e-9), 2),
        "peak_memory_gib": None if training.peak_memory_gib is None else round(training.peak_memory_gib, 2),
        "run_dir": str(training.run_dir),
        "training": _training_summary(training.run_dir),
        "evaluation": report,
        "table": evaluation.result.table(),
        "volume_use": evaluation.volume_use,
        "geometry": evaluation.geometry,
        "layout": evaluation.layout,
        "images": [os.path.relpath(p, args.out) for p in evaluation.images],  # relative to the record's folder
        "config": config_to_dict(cfg),
    }


def setup_device(args: argparse.Namespace) -> torch.device:
    """The run's device; sets ``--threads`` (``--matmul-precision`` reaches the trainer as ``train.tf32``)."""
    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    if device.type == "cuda" and device.index is None:
        device = torch.device("cuda", torch.cuda.current_device())
    return device


def run_script(main: Callable[[], object]) -> None:
    """Run a script's ``main``; bad input (a missing file, a config error) prints one line and exits 2."""
    try:
        main()
    except DepthFormerError as err:
        print(f"error: {err}", file=sys.stderr)
        raise SystemExit(2) from None


def write_and_print(record: dict[str, Any], out: Path, headline: str) -> Path:
    """Write ``OUT/NAME.json``, then print the headline, the file names and the table (last)."""
    path = write_json(out / f"{record['name']}.json", record)
    steps = f"{record['steps_done']} of {record['steps_requested']} steps"
    if record["stopped_early"]:
        steps += f" (stopped early: {record['stop_reason']})"
    m, p = record["model"], record["evaluation"]["protocol"]
    print(f"\n{headline}")
    print(f"{record['benchmark']} '{record['name']}' on {record['card']}: {steps} "
          f"in {record['wall_seconds']['train']:.0f} s; "
          f"model {m['width']}x{m['height']}, D={m['num_bins']}, C={m['matching_channels']}, "
          f"{m['attention_layers']} layers x {m['attention_heads']} heads, self-attention {m['self_attention']}, "
          f"batch {m['batch_size']}")
    print(f"evaluated {record['evaluation']['num_images']} test frames: median scaling "
          f"{'on' if p['median_scaling'] else 'off'}, depth cap {p['min_depth']:g}-{p['max_depth']:g} m, "
          f"Garg crop {'on' if p['garg_crop'] else 'off'}")
    print(f"record: {path}")
    if record["images"]:
        print(f"depth panels (image / ground truth / {' / '.join(PANEL_OUTPUTS)}): "
              f"{', '.join(str(out / p) for p in record['images'])}")
    use = record["volume_use"]["decoded"]
    print("decoded AbsRel with the cost volume " + ", ".join(f"{k} {v['abs_rel']:.3f}" for k, v in use.items())
          + " (equal values: the depth network does not use its volume)")
    layout = record.get("layout") or {}
    if "layout_baselines" in layout:
        b, r = layout["layout_baselines"], layout["frame_specific_r"]
        print(f"depth that ignores the frame: another frame's truth {b['other_frame_truth']:.3f}, the layout "
              f"prior {b['layout_prior']:.3f} AbsRel; frame-specific r against the truth: "
              + ", ".join(f"{k} {v:.2f}" for k, v in r.items()) + " (0: the layout at best)")
    geometry = record.get("geometry") or {}
    if "parallax_explained" in geometry:
        print(f"parallax explained by the predicted depth and pose: {geometry['parallax_explained']}"
              " (1: as the true geometry; <= 0: no better than a camera that only turns)")
    if "pose_source" in geometry:
        print(f"predicted motion against {geometry['pose_source']}: direction cosine "
              f"{geometry['translation_cosine_mean']}, length ratio {geometry['translation_ratio_median']}, "
              f"rotation error {geometry['rotation_error_deg_median']} deg ({geometry['moving_pairs']} pairs)")
    print()
    print(record["table"])
    return path

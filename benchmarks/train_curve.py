"""Train DepthFormer on synthetic sequences for a fixed budget and record the learning curve.

A check on a GPU that training progresses: the photometric loss falls and the high-response confidence (fraction
of pixels above λ_min) rises. Writes ``train_curve.json`` (card, versions, commit, config
differences, per-logged-step losses, windowed summaries, step time and peak memory) next to
the run's ``metrics.jsonl``.

    python -m benchmarks.train_curve --steps 600 --out OUT_DIR [--set key=value ...]

A run stopped from outside (a device call's time limit) leaves its ``metrics.jsonl`` but no
record; ``--from-metrics FILE --card NAME --note TEXT`` (with the run's ``--set`` options)
writes the record from that file instead of training, with the steps and peak memory its
last logged training line states and ``wall_seconds: null``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from depthformer.config import config_to_dict, load_config
from depthformer.training.checkpoint import git_commit
from depthformer.training.trainer import train

ROOT = Path(__file__).resolve().parents[1]
DIAGNOSTIC_PREFIXES = ("step_ratio/", "grad_rms/")
DIAGNOSTIC_KEYS = ("matching_parallax_px", "pose_translation_cos", "pose_translation_ratio", "automasked_fraction")


def _card() -> str:
    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"


def _window_mean(records: list[dict], key: str, first: bool, fraction: float = 0.1) -> float:
    n = max(1, int(len(records) * fraction))
    chosen = records[:n] if first else records[-n:]
    return sum(r[key] for r in chosen) / len(chosen)


def summarise(metrics_file: Path) -> dict:
    """First-10 % vs last-10 % means of the logged training records."""
    records = [json.loads(line) for line in metrics_file.read_text().splitlines()]
    records = [r for r in records if r.get("kind", "train") == "train"]
    keys = ("total", "multi_scale/0", "high_response", "context", "teacher", "confident_fraction", "unreliable_fraction")
    # The gradient-flow diagnostics (training.diagnostics) where the run logged them.
    extra = sorted({k for r in records for k in r if k.startswith(DIAGNOSTIC_PREFIXES) or k in DIAGNOSTIC_KEYS})
    return {
        "logged_records": len(records),
        "first_10pct": {k: _window_mean(records, k, True) for k in keys},
        "last_10pct": {k: _window_mean(records, k, False) for k in keys},
        "curve": [{k: r[k] for k in ("step", *keys, *extra) if k in r} for r in records],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=str(ROOT / "configs" / "synthetic.yaml"))
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--out", default="benchmarks/results/train_curve")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--device", default=None)
    parser.add_argument("--commit", default=None, help="commit to record when the checkout has no .git")
    parser.add_argument(
        "--from-metrics", default=None, help="summarise this metrics.jsonl instead of training"
    )
    parser.add_argument("--card", default=None, help="with --from-metrics: the card the run used")
    parser.add_argument("--note", default=None, help="with --from-metrics: how the run ended")
    args = parser.parse_args()

    overrides = [f"train.max_steps={args.steps}", "train.log_every=10", "train.checkpoint_every=100000", *args.overrides]
    cfg = load_config(args.config, overrides)
    out = Path(args.out)
    if args.from_metrics is not None:
        metrics = Path(args.from_metrics)
        records = [json.loads(line) for line in metrics.read_text().splitlines()]
        last = [r for r in records if r.get("kind", "train") == "train"][-1]  # a val line has no peak
        steps, seconds, peak, card = last["step"], None, last.get("peak_mem_gib"), args.card
    else:
        if torch.cuda.is_available():
            torch.cuda.reset_peak_memory_stats()
        start = time.perf_counter()
        steps = train(cfg, out / "run", device=args.device).step
        seconds = round(time.perf_counter() - start, 1)
        peak = torch.cuda.max_memory_allocated() / 2**30 if torch.cuda.is_available() else None
        metrics, card = out / "run" / "metrics.jsonl", _card()
    summary = {
        "card": card,
        "torch": torch.__version__ if args.from_metrics is None else None,
        "cuda": torch.version.cuda if args.from_metrics is None else None,
        "commit": args.commit or git_commit(),
        "config_file": args.config,
        "overrides": overrides,
        "model": config_to_dict(cfg.model),
        "batch_size": cfg.train.batch_size,
        "steps": steps,
        "wall_seconds": seconds,
        "peak_memory_gib": peak,
        **({"note": args.note} if args.note else {}),
        **summarise(metrics),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "train_curve.json").write_text(json.dumps(summary, indent=1))
    f, l = summary["first_10pct"], summary["last_10pct"]
    print(f"\n{summary['card']}: {steps} steps in {seconds} s, peak {summary['peak_memory_gib']} GiB")
    for key in ("total", "multi_scale/0", "high_response", "confident_fraction"):
        print(f"  {key:20s} first 10% {f[key]:.4f}  last 10% {l[key]:.4f}")


if __name__ == "__main__":
    main()

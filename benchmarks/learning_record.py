"""One learning record from a training run's ``metrics.jsonl`` and its final evaluation (issue 7).

The CPU and GPU learning records of ``benchmarks/results/tiny_*.json`` share one layout:

* ``validation``: every ``val`` line of the log (the trainer validates every ``train.val_every``
  steps) and, last, the evaluation of the final checkpoint (``depthformer evaluate --out``),
  each as ``{step, output: {abs_rel, a1}}`` for the outputs of the paper's Table 2;
* ``<key>_mean``: the mean of ``unreliable_fraction``, ``confident_fraction`` and the finest
  photometric loss (``multi_scale/0``) over the first, a middle and the last ``--window``
  logged training steps;
* ``median_scale_mean``: the evaluation's mean median-scaling factor per output (truth / prediction:
  100 means the prediction is 1/100 of the metric depth);
* the card, torch version, commit and command given on the command line.

    python benchmarks/learning_record.py RUN/metrics.jsonl EVAL.json --benchmark "what" \\
        --device "cpu (1 thread)" --commit SHA --command "depthformer train ..." --out RECORD.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

OUTPUTS = ("decoded_s0", "decoded_s1", "decoded_s2", "decoded_s3", "high_response", "context",
           "sad_argmin", "ssim_argmin", "teacher")  # fmt: skip
METRICS = ("abs_rel", "a1")
FRACTIONS = {"unreliable_fraction": "unreliable_fraction", "confident_fraction": "confident_fraction",
             "finest_photometric": "multi_scale/0"}  # fmt: skip


def read_log(path: Path) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The training and validation lines of a ``metrics.jsonl``."""
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    if not lines:
        raise ValueError(f"{path}: empty log")
    return [x for x in lines if x.get("kind") == "train"], [x for x in lines if x.get("kind") == "val"]


def window_means(train: list[dict[str, Any]], window: int) -> dict[str, dict[str, float]]:
    """Means of the logged fractions over the first, a middle and the last ``window`` steps."""
    if not train:
        raise ValueError("no training lines in the log")
    last = train[-1]["step"]
    middle = max(1, (last // 2 // window) * window + 1)
    spans = [(1, window), (middle, middle + window - 1), (last - window + 1, last)]
    out: dict[str, dict[str, float]] = {}
    for name, key in FRACTIONS.items():
        cells = {}
        for lo, hi in spans:
            values = [x[key] for x in train if lo <= x["step"] <= hi and key in x]
            if values:
                cells[f"steps_{lo}_{hi}"] = round(sum(values) / len(values), 4)
        out[f"{name}_mean"] = cells
    return out


def _outputs(metrics: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    return {k: {m: round(metrics[k][m], 4) for m in METRICS} for k in OUTPUTS if k in metrics}


def build_record(log: Path, evaluation: Path, window: int, **meta: Any) -> dict[str, Any]:
    train, val = read_log(log)
    report = json.loads(evaluation.read_text())
    validation = []
    for line in val:
        metrics = {k: {m: line[f"{k}/{m}"] for m in METRICS} for k in OUTPUTS if f"{k}/abs_rel" in line}
        validation.append({"step": line["step"], **_outputs(metrics)})
    final_step = report.get("step", train[-1]["step"])
    if not validation or validation[-1]["step"] != final_step:
        validation.append({"step": final_step, "note": "the evaluation of the last checkpoint",
                           **_outputs(report["metrics"])})  # fmt: skip
    return {
        **meta, "steps_done": train[-1]["step"], "protocol": report.get("protocol"),
        "validation": validation, **window_means(train, window),
        "median_scale_mean": {k: round(v, 2) for k, v in report.get("median_scale_mean", {}).items()},
    }  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("log", type=Path, help="the run's metrics.jsonl")
    parser.add_argument("evaluation", type=Path, help="depthformer evaluate --out JSON of the last checkpoint")
    parser.add_argument("--benchmark", required=True, help="what the run is")
    parser.add_argument("--device", required=True, help="card or CPU, threads, what ran beside it")
    parser.add_argument("--torch", default=None, help="torch version of the run (default: this one's)")
    parser.add_argument("--commit", required=True)
    parser.add_argument("--command", required=True, help="the commands that produced the run")
    parser.add_argument("--window", type=int, default=100, help="steps per mean window (default 100)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.torch is None:
        import torch

        args.torch = torch.__version__
    record = build_record(args.log, args.evaluation, args.window, benchmark=args.benchmark, device=args.device,
                          torch=args.torch, commit=args.commit, command=args.command)  # fmt: skip
    args.out.write_text(json.dumps(record, indent=1) + "\n")
    last = record["validation"][-1]
    print(f"{args.out}: step {last['step']}: " + ", ".join(
        f"{k} {v['abs_rel']:.3f}/{v['a1']:.3f}" for k, v in last.items() if isinstance(v, dict)))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())

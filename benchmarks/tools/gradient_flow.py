"""Where the training gradient goes: per-module gradient RMS, Adam step ratios, cost-volume stats.

For any config, on the CPU or a GPU, builds the model and trainer exactly as ``depthformer
train`` does, takes the first batch of the training data and reports, for one self-supervised
step:

* the matching parallax of the teacher's depth with the predicted motion (grid pixels);
* the cost volume: confidence ``max_i A_p[i]`` (max, mean, fraction ≥ λ_min, against 1/D),
  the last layer's logit spread over the bins;
* the gradient RMS of every module (and of every transformer layer), of the cost volume ``A``
  and of ``D̂_H``;
* the step ratio ``median |Δθ| / lr`` of the optimiser step per module;

then, with ``--steps N``, trains N − 1 more steps and reports the step ratios of the last one.

    python -m benchmarks.tools.gradient_flow --config configs/kitti.yaml \\
        --set data.root=KITTI data.split=FILE data.height=96 data.width=320 [--steps 1] [--out F.json]

Prints the table last; ``--out`` writes the numbers as JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import Subset

from benchmarks.tools.config_args import add_config_arguments, config_from_arguments
from depthformer.data.batch import collate_frames
from depthformer.data.factory import build_dataset
from depthformer.losses.objective import compute_objective
from depthformer.training.checkpoint import git_commit
from depthformer.training.diagnostics import (
    StepProbe,
    gradient_rms,
    matching_parallax,
    module_groups,
    volume_statistics,
)
from depthformer.device import resolve_device
from depthformer.training.trainer import Trainer


def _rms(tensor: torch.Tensor | None) -> float:
    return 0.0 if tensor is None else float(tensor.detach().float().pow(2).mean().sqrt())


def inspect_step(trainer: Trainer) -> dict[str, Any]:
    """Forward, backward and optimiser step of the trainer's first batch, with every statistic."""
    trainer.net.train()
    batch = collate_frames([trainer.dataset[i] for i in range(trainer.cfg.train.batch_size)]).to(trainer.device)
    torch.manual_seed(trainer.cfg.train.seed)
    output, weights = trainer.photometric_forward(batch)  # as a training step computes it
    attention, depth_hr = output.cost_volume.attention, output.high_response_depth
    for tensor in (attention, depth_hr):
        if tensor.requires_grad:
            tensor.retain_grad()
    terms = compute_objective(output, batch, weights)
    trainer.optimizer.zero_grad(set_to_none=True)
    terms.total.backward()
    groups = module_groups(trainer.model, layers=True)
    grads = gradient_rms(groups)
    probe = StepProbe(groups)
    trainer.optimizer.step()
    ratios = probe.ratios(trainer.optimizer.param_groups[0]["lr"])
    stats = volume_statistics(attention, output.cost_volume.logits, output.cost_volume.valid,
                              trainer.model.confidence_threshold)  # fmt: skip
    T_match = output.T_ctx_tgt[:, batch.context_index(trainer.model.matching_offset)]
    parallax = matching_parallax(output.teacher_depths[0], batch.K, T_match, tuple(attention.shape[-2:]))
    trainer.step += 1
    return {
        "volume": stats.__dict__,
        "matching_parallax_px": parallax,
        "grad_rms": grads,
        "step_ratio": ratios,
        "grad_rms_cost_volume": _rms(attention.grad),
        "grad_rms_high_response_depth": _rms(depth_hr.grad),
        "loss": terms.as_floats(),
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_config_arguments(parser)
    parser.add_argument("--steps", type=int, default=1, help="optimiser steps in all (the first is inspected)")
    parser.add_argument("--samples", type=int, default=0, help="use only the first N training samples (0: all)")
    parser.add_argument("--device", default=None)
    parser.add_argument("--out", default=None, help="JSON file for the numbers")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error("--steps: expected >= 1")
    cfg, overrides = config_from_arguments(args, ["train.log_every=1", "data.num_workers=0"])
    dataset = build_dataset(cfg.data, "train", cfg.train.seed)
    if args.samples:
        dataset = Subset(dataset, range(min(args.samples, len(dataset))))
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(cfg, run_dir, resolve_device(args.device), dataset)
        first = inspect_step(trainer)
        later: dict[str, float] = {}
        for batch in trainer._loader(0):
            if trainer.step >= args.steps:
                break
            later = trainer.train_step(batch)
            trainer.step += 1
    record = {
        "config": args.config, "overrides": overrides, "steps": args.steps, "first_step": first,
        "last_step_ratio": {k.split("/", 1)[1]: v for k, v in later.items() if k.startswith("step_ratio/")},
        "device": str(trainer.device), "torch": torch.__version__, "python": platform.python_version(),
        "commit": git_commit(),
    }
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(record, indent=1))
    _print(record)
    return record


def _print(record: dict[str, Any]) -> None:
    first = record["first_step"]
    v = first["volume"]
    print(f"confidence: max {v['confidence_max']:.3g}, mean {v['confidence_mean']:.3g} (uniform 1/D = "
          f"{v['uniform_confidence']:.3g}); {100 * v['confident_fraction']:.2f} % of pixels >= lambda_min; "
          f"logit spread (median std over bins) {v['logit_spread']:.3g}")
    print(f"matching parallax (median, grid px): {first['matching_parallax_px']:.3g}")
    print(f"gradient RMS of the cost volume A: {first['grad_rms_cost_volume']:.3g}; "
          f"of D_H: {first['grad_rms_high_response_depth']:.3g}")
    last = record["last_step_ratio"]
    header = "| module | grad RMS | step ratio, step 1 |" + (f" step ratio, step {record['steps']} |" if last else "")
    print(header)
    print("|" + " --- |" * (header.count("|") - 1))
    for name, rms in first["grad_rms"].items():
        row = f"| {name} | {rms:.3g} | {first['step_ratio'][name]:.3g} |"
        if last:
            row += f" {last[name]:.3g} |" if name in last else " |"
        print(row)


if __name__ == "__main__":
    main()

"""Does the objective pull the predicted motion toward the true one? Step by step, per loss term.

On data that carries the true motion (the synthetic scenes), builds the model and trainer as
``depthformer train`` does and trains ``--steps`` steps. Before each step it reports, on that
step's batch:

* ``cos``: the cosine between the predicted and the true translation (mean over the moving pairs);
* ``alpha``: the predicted motion's length on the depth network's own scale,
  ``(|t_pred| / |t_true|) / (median teacher depth / median true depth)``: 1 is the true motion
  for the depth the network predicts; far below 1 every warp moves pixels by a fraction of the
  true flow;
* per loss term (the decoded scales, the teacher, ``D̂_H``, ``D̂_C``, the consistency, the total),
  the *push*: minus the term's gradient with respect to the predicted translations, projected on
  the true direction and averaged over the batch's pairs (a pair of a camera pause adds 0). Positive: gradient descent moves the
  translation toward the truth; negative: away from it;
* ``depth_corr``: the correlation of the teacher's log depth with the true log depth (mean over
  the batch): 1 is the true layout up to scale, 0 none, below 0 an inverted one;
* ``loss_at``: the teacher's minimum reprojection error (no auto-masking, mean over the image)
  under the predicted motion (``pred``), under it without translation (``zero``) and under the
  predicted rotation with the true translation on the depth's scale (``true``): which motion the
  current depth can use.

    python -m benchmarks.tools.pose_gradient --config configs/tiny.yaml --steps 24 \\
        --set data.synthetic.speed_range=[3.0,5.0] train.seed=1 --out pose_gradient.json

Prints one line per step; ``--out`` writes them as JSON, rewritten after every step. CPU is enough.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
from pathlib import Path
from typing import Any

import torch

from benchmarks.tools.config_args import add_config_arguments, config_from_arguments
from depthformer.data.factory import build_dataset
from depthformer.device import resolve_device
from depthformer.losses.objective import LossTerms, LossWeights, compute_objective, scale_weights
from depthformer.losses.photometric import reprojection_losses
from depthformer.training.checkpoint import git_commit
from depthformer.training.diagnostics import MOVING_M
from depthformer.training.trainer import Trainer


def weighted_terms(terms: LossTerms, weights: LossWeights) -> dict[str, torch.Tensor]:
    """The parts of ``terms.total`` by loss term, each with its weight in the total."""
    multi = sum(w * m for w, m in zip(scale_weights(len(terms.multi_scale)), terms.multi_scale))
    return {
        "decoded": multi,
        "teacher": weights.teacher * terms.teacher,
        "high_response": weights.high_response * terms.high_response,
        "context": weights.context * terms.context,
        "consistency": terms.consistency,
        "total": terms.total,
    }


def translation_push(term: torch.Tensor, T_pred: torch.Tensor, T_true: torch.Tensor) -> float | None:
    """Minus ``d term / d t_pred`` along the unit true translation, mean over (B, N) (a static pair
    counts as 0); None: no path.

    Args:
        term: scalar loss.
        T_pred: (B, N, 4, 4) predicted ``T_ctx_tgt`` in the graph of ``term``.
        T_true: (B, N, 4, 4) true ``T_ctx_tgt``.
    """
    if not term.requires_grad:
        return None
    (grad,) = torch.autograd.grad(term, T_pred, retain_graph=True, allow_unused=True)
    if grad is None:
        return None
    direction = T_true[..., :3, 3] / T_true[..., :3, 3].norm(dim=-1, keepdim=True).clamp_min(MOVING_M)
    return float(-(grad[..., :3, 3] * direction).sum(-1).mean())


def inspect(trainer: Trainer, batch: Any) -> dict[str, Any]:
    """The step's ``cos``, ``alpha`` and per-term pushes over its moving pairs (None and no pushes
    where none moves); no parameter changes."""
    if batch.T_ctx_tgt_gt is None or batch.depth_gt is None:
        raise SystemExit("pose_gradient: the data carries no true motion or depth (use the synthetic scenes)")
    output, weights = trainer.photometric_forward(batch)
    terms = compute_objective(output, batch, weights)
    T_pred, T_true = output.T_ctx_tgt, batch.T_ctx_tgt_gt.to(output.T_ctx_tgt)
    t_pred, t_true = T_pred.detach()[..., :3, 3], T_true[..., :3, 3]
    moving = t_true.norm(dim=-1) > MOVING_M  # pairs of a static stretch have no direction
    if not moving.any():
        return {"cos": None, "alpha": None, "push": {}}
    t_pred, t_true = t_pred[moving], t_true[moving]
    cos = torch.nn.functional.cosine_similarity(t_pred, t_true, dim=-1).mean()
    length = (t_pred.norm(dim=-1) / t_true.norm(dim=-1)).median()
    depth = output.teacher_depths[0].detach()
    scale = depth_scale(depth, batch.depth_gt)
    pushes = {name: translation_push(term, T_pred, T_true) for name, term in weighted_terms(terms, weights).items()}
    return {"cos": float(cos), "alpha": float(length / scale.median()), "push": pushes,
            "depth_corr": depth_correlation(depth, batch.depth_gt),
            "loss_at": motion_losses(batch, depth, scale, T_pred.detach(), T_true)}


def depth_scale(depth: torch.Tensor, depth_gt: torch.Tensor) -> torch.Tensor:
    """(B,) the median of ``depth`` (B, 1, h, w) over the median of ``depth_gt`` (B, 1, H, W):
    the network's scale against the truth's."""
    return depth.flatten(1).median(1).values / depth_gt.to(depth).flatten(1).median(1).values


def depth_correlation(depth: torch.Tensor, depth_gt: torch.Tensor) -> float:
    """Mean over the batch of the Pearson correlation of log ``depth`` (B, 1, h, w) with log
    ``depth_gt`` (B, 1, H, W; 0 = invalid, nearest-resampled to h×w) over the valid pixels."""
    gt = torch.nn.functional.interpolate(depth_gt.to(depth), size=depth.shape[-2:], mode="nearest")
    values = []
    for pred_b, gt_b in zip(depth, gt):
        valid = gt_b > 0
        pair = torch.stack([pred_b[valid].log(), gt_b[valid].log()])
        values.append(float(torch.corrcoef(pair)[0, 1]))
    return sum(values) / len(values)


def motion_losses(
    batch: Any, depth: torch.Tensor, scale: torch.Tensor, T_pred: torch.Tensor, T_true: torch.Tensor
) -> dict[str, float]:
    """The mean minimum reprojection error of ``depth`` (B, 1, h, w) under the predicted motion,
    under it with zero translation, and under the predicted rotation with the true translation
    times ``scale`` ((B,), :func:`depth_scale`); all motions (B, N, 4, 4) ``T_ctx_tgt``."""
    motions = {"pred": T_pred, "zero": T_pred.clone(), "true": T_pred.clone()}
    motions["zero"][..., :3, 3] = 0
    motions["true"][..., :3, 3] = T_true[..., :3, 3] * scale.view(-1, 1, 1)
    with torch.no_grad():
        return {name: float(reprojection_losses(batch.target_photo, batch.contexts_photo, depth, batch.K, T,
                                                automask=False).loss.mean())
                for name, T in motions.items()}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_config_arguments(parser)
    parser.add_argument("--steps", type=int, default=24, help="training steps, each inspected first")
    parser.add_argument("--device", default=None)
    parser.add_argument("--out", default=None, help="JSON file for the numbers")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error("--steps: expected >= 1")
    cfg, overrides = config_from_arguments(args, ["data.num_workers=0"])
    torch.manual_seed(cfg.train.seed)
    device = resolve_device(args.device)
    record: dict[str, Any] = {
        "benchmark": "pose_gradient", "config": args.config, "overrides": overrides, "steps": [],
        "device": str(device), "torch": torch.__version__, "python": platform.python_version(),
        "commit": git_commit(),
    }
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(cfg, run_dir, device, build_dataset(cfg.data, "train", cfg.train.seed))
        batches = iter(trainer._loader(0))
        for step in range(args.steps):
            batch = trainer.step_batch(next(batches).to(trainer.device))
            record["steps"].append({"step": step, **inspect(trainer, batch)})
            _print_row(record["steps"][-1])
            if args.out:  # after every step: an interrupted run keeps what it measured
                Path(args.out).parent.mkdir(parents=True, exist_ok=True)
                Path(args.out).write_text(json.dumps(record, indent=1))
            trainer.train_step(batch)
            trainer.step += 1
    return record


def _print_row(row: dict[str, Any]) -> None:
    if row["cos"] is None:
        print(f"step {row['step']:3d}  no moving pair in the batch", flush=True)
        return
    pushes = " ".join(f"{k} {'-' if v is None else f'{v:+.2e}'}" for k, v in row["push"].items())
    losses = " ".join(f"{k} {v:.4f}" for k, v in row["loss_at"].items())
    print(f"step {row['step']:3d}  cos {row['cos']:+.2f}  alpha {row['alpha']:.3f}  depth_corr {row['depth_corr']:+.2f}"
          f"  loss_at: {losses}  push: {pushes}", flush=True)


if __name__ == "__main__":
    main()

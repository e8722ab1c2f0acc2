"""Every output of a checkpoint on the synthetic test split, with its own pose and with the true one.

Separates the two halves of the multi-frame problem (issue 7): with the **true** relative pose
in place of the pose network's (scaled to the run's own depth scale, so the bins mean what
they did in training), ``D̂_H``, SAD and SSIM arg-min show how well the matcher can match, and
the decoded depth what the depth network makes of a volume built from exact geometry. The
teacher does not see the pose; it is the same in both rows.

The pose network's scale is unknown to a self-supervised run: the true translation is
multiplied by ``|t̂| / |t|`` of the run's own prediction for that frame pair (``--scale
predicted``, default), or left metric (``--scale metric``, for a matcher trained with
``train.objective=matching_supervised``, which saw metric poses).

    python benchmarks/true_pose_eval.py RUN_DIR/checkpoints/last.pt [--scale predicted|metric]
        [--set key=value ...] [--out record.json] [--device cuda]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Self

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
if str(REPO) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(REPO))

import torch
from torch.utils.data import DataLoader

from depthformer.evaluation.evaluate import collate_evaluation, evaluate_model, evaluation_dataset
from depthformer.evaluation.loading import load_model
from depthformer.evaluation.protocol import eval_preset
from depthformer.training.trainer import STILL_TRANSLATION
from depthformer.viz.files import write_json

SCALES = ("predicted", "metric")


class TruePose:
    """Makes ``model.predict_poses`` return the batch's true poses (``T_ctx_tgt_gt``) while on.

    With ``scale="predicted"`` each true translation is rescaled to the length of the
    network's own prediction for that pair; a pair whose camera did not move (true translation
    under ``STILL_TRANSLATION`` metres) stays still.
    """

    def __init__(self, model, scale: str = "predicted") -> None:
        if scale not in SCALES:
            raise ValueError(f"scale: expected one of {SCALES}, got {scale!r}")
        self.model, self.scale = model, scale
        self._batch = None
        self._own = model.predict_poses
        self._hook = model.register_forward_pre_hook(self._remember)

    def _remember(self, _module, args):
        self._batch = args[0]

    def predict_poses(self, target, contexts, offsets):
        T_true = self._batch.T_ctx_tgt_gt
        if T_true is None:
            raise SystemExit("true_pose_eval: the test batches carry no true poses (synthetic data only)")
        T_true = T_true.to(target.device, target.dtype).clone()
        if self.scale == "predicted":
            predicted = self._own(target, contexts, offsets)
            length = predicted[..., :3, 3].norm(dim=-1, keepdim=True)
            true_length = T_true[..., :3, 3].norm(dim=-1, keepdim=True)
            moved = true_length > STILL_TRANSLATION
            T_true[..., :3, 3] *= length / true_length.clamp_min(STILL_TRANSLATION) * moved
        return T_true

    def __enter__(self) -> Self:
        self.model.predict_poses = self.predict_poses
        return self

    def __exit__(self, *exc) -> None:
        del self.model.predict_poses  # the instance attribute; the method shows through again
        self._hook.remove()


def _summary(result) -> dict:
    return {name: {"abs_rel": m.abs_rel, "a1": m.a1} for name, m in result.metrics.items()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--scale", choices=SCALES, default="predicted",
                        help="the true translation's length: the pose network's own (default) or metric")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--out", default=None, help="write the report as JSON here")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    args = parser.parse_args(argv)

    device = torch.device(args.device)
    loaded = load_model(args.checkpoint, device, None, args.overrides)
    model = loaded.model.eval()
    dataset = evaluation_dataset(loaded.config, "synthetic", None)
    loader = DataLoader(dataset, batch_size=args.batch_size, collate_fn=collate_evaluation)
    protocol = eval_preset("synthetic")
    own = _summary(evaluate_model(model, loader, protocol, device))
    with TruePose(model, args.scale):
        true = _summary(evaluate_model(model, loader, protocol, device))
    report = {"benchmark": "true_pose_eval", "checkpoint": str(args.checkpoint), "step": loaded.step,
              "frames": len(dataset), "true_pose_scale": args.scale, "own_pose": own, "true_pose": true}

    print(f"step {loaded.step}, {len(dataset)} frames, true pose scaled: {args.scale}")
    print(f"{'output':16s}{'own pose':>12s}{'true pose':>12s}   (AbsRel)")
    for name in own:
        print(f"{name:16s}{own[name]['abs_rel']:12.3f}{true[name]['abs_rel']:12.3f}")
    if args.out:
        write_json(args.out, report)
    return report


if __name__ == "__main__":
    main()

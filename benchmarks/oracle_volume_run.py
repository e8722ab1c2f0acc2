"""Can the multi-frame depth network learn to use a cost volume that holds the answer? (issue 7)

Trains the model as ``depthformer train`` does, except that the masked cost volume the depth
network receives is replaced by an **oracle**: one-hot at the depth bin nearest to the true
depth, converted to the run's own self-supervised scale (the true depth × ``|t̂| / |t|``, the
predicted over the true translation to the matching context of that sample; pixels without
ground truth, and samples whose camera did not move, get zero columns). Everything else — the
matcher, its losses, the teacher, the photometric objective of the decoded depth — is unchanged. Synthetic data only (it needs the
true depth and poses of the training frames). At the end the decoded depth of the last
checkpoint is evaluated on the test split with the oracle volume and with a uniform one.

If the decoded depth then beats its single-frame teacher and loses that lead with the uniform
volume, the network can learn to use a volume from this objective, and a learned volume that
is not used (``probe_volume_use.py``) is not informative enough yet; if not, the fault is in
the network or its objective. ``--supervised-weight W`` separates the two: it adds ``W`` × a
scale-invariant log-depth loss of the decoded depths against the true depth, so the network
is told the answer the oracle holds; if it still does not read the oracle, the network is at fault.
In the pose's scale most near depths can fall below the first bin (the bins follow the teacher's
depth range, whose scale the pose need not share), leaving the oracle little to tell:
``--scale-from teacher`` converts the true depth with the teacher's scale instead (its median
depth over the true median, per sample), the scale the bins are in.

    python benchmarks/oracle_volume_run.py --config configs/tiny.yaml --run-dir DIR [--set k=v ...]
        [--scale-from pose|teacher] [--supervised-weight W] [--out record.json] [--device cpu]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

BENCH = Path(__file__).resolve().parent
for _path in (str(BENCH.parent), str(BENCH)):
    if _path not in sys.path:
        sys.path.insert(0, _path)

from probe_geometry import MOVING_M as MIN_TRANSLATION_M  # noqa: E402  (the synthetic camera's pauses)

from depthformer.config import config_to_dict, load_config  # noqa: E402
from depthformer.data.batch import FrameBatch, collate_frames  # noqa: E402
from depthformer.evaluation.evaluate import evaluate_model, evaluation_dataset  # noqa: E402
from depthformer.evaluation.loading import load_model  # noqa: E402
from depthformer.evaluation.protocol import eval_preset  # noqa: E402
from depthformer.models.depthformer import DepthFormer  # noqa: E402
from depthformer.training import trainer as trainer_module  # noqa: E402
from depthformer.viz.files import write_json  # noqa: E402

SCALES_FROM = ("pose", "teacher")


def oracle_volume(
    depth_gt: torch.Tensor, scale: torch.Tensor, bins: torch.Tensor, size: tuple[int, int]
) -> torch.Tensor:
    """One-hot volume at the bin nearest (in log depth) to ``depth_gt × scale``.

    Args:
        depth_gt: (B, 1, H, W) true z-depth in metres, 0 where unknown.
        scale: (B,) the run's depth units per metre.
        bins: (D,) or (B, D) depth candidates in the run's units, increasing.
        size: (h, w) of the volume.

    Returns:
        (B, D, h, w) float volume, one 1 per column, zero columns where the depth is unknown.
    """
    gt = F.interpolate(depth_gt, size=size, mode="nearest")[:, 0]  # (B, h, w)
    B, D = gt.shape[0], bins.shape[-1]
    bins = bins.expand(B, D).to(gt)
    depth = gt * scale.to(gt)[:, None, None]
    log_gap = (depth.clamp_min(1e-9).log()[:, None] - bins.log()[:, :, None, None]).abs()  # (B, D, h, w)
    nearest = log_gap.argmin(dim=1, keepdim=True)
    volume = torch.zeros_like(log_gap).scatter_(1, nearest, 1.0)
    return volume * (gt > 0)[:, None]


class OracleHooks:
    """Installs the oracle on a model: remembers each forward's batch and predicted poses, and
    swaps the depth network's volume (``mode``: ``"oracle"``, ``"uniform"`` or ``"matcher"``, the volume as computed)."""

    def __init__(self, model: DepthFormer, mode: str = "oracle", scale_from: str = "pose") -> None:
        if scale_from not in SCALES_FROM:
            raise ValueError(f"scale_from: expected one of {SCALES_FROM}, got {scale_from!r}")
        self.model, self.mode, self.scale_from = model, mode, scale_from
        self.batch: FrameBatch | None = None
        self.poses: torch.Tensor | None = None
        forward, predict_poses = model.forward, model.predict_poses

        def remember_batch(batch, *args, **kwargs):
            self.batch = batch
            return forward(batch, *args, **kwargs)

        def remember_poses(*args, **kwargs):
            self.poses = predict_poses(*args, **kwargs)
            return self.poses

        model.forward, model.predict_poses = remember_batch, remember_poses
        model.depth_net.register_forward_pre_hook(self._swap)

    @torch.no_grad()
    def _teacher_scale(self, image: torch.Tensor, depth_gt: torch.Tensor) -> torch.Tensor:
        """(B,) median of the teacher's finest depth over the median true depth (valid pixels):
        the scale of the run's depth network, which the adaptive bins follow."""
        teacher = self.model.teacher
        training = teacher.training
        teacher.eval()  # no batch-norm statistics updated by this extra forward
        depth = teacher(image)[0]
        teacher.train(training)
        depth = F.interpolate(depth, size=depth_gt.shape[-2:], mode="bilinear", align_corners=False)
        scales = []
        for pred, gt in zip(depth, depth_gt):
            valid = gt > 0
            scales.append(pred[valid].median() / gt[valid].median() if valid.any() else pred.new_ones(()))
        return torch.stack(scales)

    def _swap(self, _module, args):
        image, volume = args
        if self.mode == "matcher":
            return None
        if self.mode == "uniform":
            return image, torch.full_like(volume, 1.0 / volume.shape[1])
        batch = self.batch
        if batch is None or batch.depth_gt is None or batch.T_ctx_tgt_gt is None:
            raise RuntimeError(
                "oracle volume: the batch carries no true depth and poses (synthetic data only)"
            )
        m = batch.context_index(self.model.matching_offset)
        t_pred = self.poses[:, m, :3, 3].detach().norm(dim=-1)
        t_true = batch.T_ctx_tgt_gt[:, m, :3, 3].to(t_pred).norm(dim=-1)
        # The synthetic sequences pause for a frame: without true motion there is no scale (and
        # no parallax for a matcher either), so such a sample gets zero columns.
        moving = t_true > MIN_TRANSLATION_M
        if self.scale_from == "teacher":
            scale = self._teacher_scale(image, batch.depth_gt.to(image.device))
        else:
            scale = t_pred / t_true.clamp_min(MIN_TRANSLATION_M)
        oracle = oracle_volume(batch.depth_gt.to(volume.device), scale, self.model.bins, volume.shape[-2:])
        return image, (oracle * moving[:, None, None, None].to(oracle)).to(volume.dtype)


def scale_invariant_log_loss(depths: list[torch.Tensor], depth_gt: torch.Tensor) -> torch.Tensor:
    """Mean over scales and samples of the variance of ``log d − log d_gt`` over valid pixels.

    Zero for any depth proportional to the truth, so it leaves the run's self-supervised scale free.

    Args:
        depths: per scale, (B, 1, h_i, w_i) predicted depths (> 0), upsampled bilinearly to the truth.
        depth_gt: (B, 1, H, W) true depth in metres, 0 where unknown.
    """
    valid = (depth_gt > 0).float()
    count = valid.sum(dim=(1, 2, 3)).clamp_min(1.0)
    log_gt = depth_gt.clamp_min(1e-6).log()
    losses = []
    for depth in depths:
        up = F.interpolate(depth, size=depth_gt.shape[-2:], mode="bilinear", align_corners=False)
        g = (up.clamp_min(1e-6).log() - log_gt) * valid
        mean = g.sum(dim=(1, 2, 3)) / count
        losses.append((g.square().sum(dim=(1, 2, 3)) / count - mean.square()).mean())
    return torch.stack(losses).mean()


def supervised_objective(compute_objective, weight: float):
    """``compute_objective`` with ``weight`` × :func:`scale_invariant_log_loss` of the decoded
    depths added to the total (the logged ``total`` includes it)."""

    def objective(output, batch, weights, *args, **kwargs):
        terms = compute_objective(output, batch, weights, *args, **kwargs)
        if batch.depth_gt is None:
            raise RuntimeError("supervised oracle run: the batch carries no true depth (synthetic data only)")
        extra = scale_invariant_log_loss(list(output.depths), batch.depth_gt.to(output.depths[0]))
        return replace(terms, total=terms.total + weight * extra)

    return objective


def _evaluate(checkpoint: Path, device: torch.device, scale_from: str = "pose") -> tuple[int, dict]:
    """The checkpoint's step, and every output's AbsRel / δ<1.25 with the depth network's volume
    swapped as each mode says (one load, the hooks' mode switched); for the oracle also where its
    one-hots fell: the fraction of the test columns at the first and at the last bin (depths the
    bins do not reach)."""
    loaded = load_model(checkpoint, device)
    hooks = OracleHooks(loaded.model, scale_from=scale_from)
    counts = torch.zeros(loaded.model.num_bins, dtype=torch.float64)

    def count(_module, args):
        counts.add_(args[1].sum(dim=(0, 2, 3)).double().cpu())

    loaded.model.depth_net.register_forward_pre_hook(count)  # after the swap: sees what the net sees
    dataset = evaluation_dataset(loaded.config, "synthetic", None)
    loader = DataLoader(dataset, batch_size=4, collate_fn=collate_frames)  # keeps depth_gt in the batch
    reports = {}
    for mode in ("oracle", "uniform", "matcher"):
        hooks.mode = mode
        counts.zero_()
        result = evaluate_model(hooks.model, loader, eval_preset("synthetic"), device)
        reports[mode] = {name: {"abs_rel": m.abs_rel, "a1": m.a1} for name, m in result.metrics.items()}
        if mode == "oracle":
            share = counts / counts.sum().clamp_min(1.0)
            reports[mode]["oracle_first_bin_share"] = float(share[0])
            reports[mode]["oracle_last_bin_share"] = float(share[-1])
    return loaded.step, reports


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, required=True)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=None, help="JSON record")
    parser.add_argument("--eval-only", action="store_true", help="evaluate RUN_DIR's last checkpoint only")
    parser.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        help="with --eval-only: evaluate this checkpoint instead of RUN_DIR's last",
    )
    parser.add_argument(
        "--scale-from",
        choices=SCALES_FROM,
        default="pose",
        help="the oracle's scale: the pose's (true depth × predicted / true translation) "
        "or the teacher depth's (× its median over the true median, the bins' scale)",
    )
    parser.add_argument(
        "--supervised-weight",
        type=float,
        default=0.0,
        help="add this × a scale-invariant log-depth loss of the decoded depths against the truth",
    )
    args = parser.parse_args(argv)

    cfg = load_config(args.config, args.overrides)
    if cfg.data.dataset != "synthetic":
        raise SystemExit("oracle_volume_run: needs data.dataset=synthetic (true depth and poses)")
    device = torch.device(args.device)
    if not args.eval_only:
        build = trainer_module.build_model

        def build_with_oracle(model_cfg):
            model = build(model_cfg)
            OracleHooks(model, "oracle", args.scale_from)
            return model

        objective = trainer_module.compute_objective
        trainer_module.build_model = build_with_oracle
        if args.supervised_weight > 0:
            trainer_module.compute_objective = supervised_objective(objective, args.supervised_weight)
        try:
            trainer_module.train(cfg, args.run_dir, device=str(device))
        finally:
            trainer_module.build_model, trainer_module.compute_objective = build, objective
    checkpoint = args.run_dir / "checkpoints" / "last.pt"
    if args.checkpoint is not None:
        if not args.eval_only:
            raise SystemExit("oracle_volume_run: --checkpoint goes with --eval-only")
        checkpoint = args.checkpoint
    step, evaluation = _evaluate(checkpoint, device, args.scale_from)
    record = {
        "benchmark": "oracle_volume_run", "command": ["python", "benchmarks/oracle_volume_run.py", *(argv or sys.argv[1:])],
        "step": step, "supervised_weight": args.supervised_weight, "scale_from": args.scale_from,
        "evaluation": evaluation,
        "config": config_to_dict(cfg),
    }  # fmt: skip
    oracle = record["evaluation"]["oracle"]
    print(
        f"oracle columns at the first bin {oracle['oracle_first_bin_share']:.1%}, "
        f"at the last {oracle['oracle_last_bin_share']:.1%}"
    )
    for mode, metrics in record["evaluation"].items():
        print(
            f"volume {mode:8s} decoded {metrics['decoded_s0']['abs_rel']:.3f} / {metrics['decoded_s0']['a1']:.3f}"
            f"  teacher {metrics['teacher']['abs_rel']:.3f} / {metrics['teacher']['a1']:.3f}"
        )
    if args.out is not None:
        write_json(args.out, record)
    return record


if __name__ == "__main__":
    main()

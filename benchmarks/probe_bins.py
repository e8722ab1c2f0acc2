"""Where a checkpoint's depths sit among its depth bins (issue 7 diagnosis).

Runs a few validation frames of the checkpoint's own data config through the model and prints
the bins, the predicted translation per frame, quantiles of the teacher, decoded and
high-response depths, the confident fraction, and the histogram of the cost volume's arg-max
bin. Where the frames carry ground truth (synthetic data) it also prints the scale against
the truth, per frame: predicted over true translation (the first context), and the teacher's
median depth over the true median (pixels with 0 < depth < 80 m), and the quantiles of the
true depth beside the teacher's. It also asks the photometric error itself which depth scale
fits the predicted pose: the per-frame factor ``k`` (a log grid over ¼…4) that minimises the
error of warping the contexts with the teacher depth × ``k`` (no auto-masking, over the pixels
seen at every ``k``); ``k ≈ 1`` means the teacher and the pose agree in scale, whatever the truth's.
From scratch the
self-supervised scale is arbitrary: when the scene occupies only the first few fixed bins, no
cost volume can resolve depth (``tiny_cpu_volume_mask_fast.json``).

    python benchmarks/probe_bins.py RUN_DIR/checkpoints/last.pt [--frames 6]
"""

from __future__ import annotations

import argparse

import torch

from depthformer.data.batch import collate_frames
from depthformer.data.factory import build_dataset
from depthformer.losses.photometric import reprojection_losses
from depthformer.models.factory import build_model
from depthformer.training.checkpoint import load_checkpoint


def _quantiles(values: torch.Tensor) -> list[float]:
    q = torch.quantile(values.flatten().float(), torch.tensor([0.05, 0.5, 0.95]))
    return [round(float(v), 3) for v in q]


def _scale_against_truth(samples, out) -> dict:
    """Per-frame ``|t̂| / |t|`` and ``median(teacher) / median(gt)``; frames without motion skipped."""
    translation, depth, gt_depths = [], [], []
    for n, sample in enumerate(samples):
        if sample.depth_gt is None or sample.T_ctx_tgt_gt is None:
            continue
        t_true = float(sample.T_ctx_tgt_gt[0, :3, 3].norm())
        gt = sample.depth_gt[0]
        teacher = torch.nn.functional.interpolate(
            out.teacher_depths[0][n : n + 1], size=gt.shape, mode="bilinear"
        )
        mask = (gt > 0) & (gt < 80)
        if t_true < 1e-6 or not mask.any():
            continue
        translation.append(round(float(out.T_ctx_tgt[n, 0, :3, 3].norm()) / t_true, 4))
        depth.append(round(float(teacher[0, 0][mask].median() / gt[mask].median()), 4))
        gt_depths.append(gt[mask])
    gt_q = _quantiles(torch.cat(gt_depths)) if gt_depths else None
    return {
        "translation_over_truth": translation,
        "teacher_median_over_truth": depth,
        "gt_q05_q50_q95_m": gt_q,
    }


SCALE_GRID = [2.0 ** (e / 4) for e in range(-8, 9)]  # ¼ … 4


def _photometric_scale(batch, out) -> dict:
    """Per frame, the factor ``k`` of :data:`SCALE_GRID` whose teacher depth × ``k`` warps the
    contexts with the predicted pose at the lowest photometric error (pixels seen at every ``k``)."""
    teacher = out.teacher_depths[0]
    losses, seen = [], None
    for k in SCALE_GRID:
        result = reprojection_losses(
            batch.target_photo, batch.contexts_photo, teacher * k, batch.K, out.T_ctx_tgt, automask=False
        )
        losses.append(result.loss)
        seen = result.mask if seen is None else seen & result.mask
    weight = seen.float()
    per_frame = torch.stack([(loss * weight).sum(dim=(1, 2, 3)) for loss in losses])  # (K, B)
    per_frame = per_frame / weight.sum(dim=(1, 2, 3)).clamp_min(1.0)
    best = per_frame.argmin(dim=0)
    return {
        "photometric_best_teacher_scale": [round(SCALE_GRID[int(i)], 3) for i in best],
        "photometric_error_by_scale": {
            round(k, 3): round(float(e), 5) for k, e in zip(SCALE_GRID, per_frame.mean(dim=1))
        },
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--frames", type=int, default=6, help="validation frames, spread over the set")
    args = parser.parse_args(argv)

    ckpt = load_checkpoint(args.checkpoint)
    model = build_model(ckpt.config.model)
    model.load_state_dict(ckpt.model)
    model.eval()
    dataset = build_dataset(ckpt.config.data, "val")
    stride = max(1, len(dataset) // args.frames)
    samples = [dataset[i] for i in range(0, len(dataset), stride)][: args.frames]
    batch = collate_frames(samples)
    with torch.no_grad():
        out = model(batch)
    bins = out.depth_bins[0]
    peak = out.cost_volume.attention.argmax(dim=1)
    report = {
        "step": ckpt.step,
        "bins_m": [round(float(b), 3) for b in bins],
        "translation_per_frame": [
            round(float(t), 4) for t in out.T_ctx_tgt[:, :, :3, 3].norm(dim=-1).flatten()
        ],
        "teacher_q05_q50_q95_m": _quantiles(out.teacher_depths[0]),
        "decoded_q05_q50_q95_m": _quantiles(out.depths[0]),
        "high_response_q05_q50_q95_m": _quantiles(out.high_response_depth),
        "confident_fraction": float((out.confidence >= model.confidence_threshold).float().mean()),
        "argmax_bin_counts": torch.bincount(peak.flatten(), minlength=len(bins)).tolist(),
        **_scale_against_truth(samples, out),
    }
    with torch.no_grad():
        report.update(_photometric_scale(batch, out))
    for key, value in report.items():
        print(f"{key}: {value}")
    return report


if __name__ == "__main__":
    main()

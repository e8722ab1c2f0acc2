"""Does the photometric loss, at a motion shorter than the true one, point toward the truth?

For frames that carry their true motion (synthetic scenes; KITTI with ``data.load_poses``), sets
the translation to ``eps`` times the true one (true rotation) and a depth (a constant at the
scene's median, or the true depth where the data has a dense one), and reports the cosine
between the descent direction ``-dL/dt`` of the minimum reprojection error (no auto-masking) and
the true translation, per context, with the images at full resolution and average-pooled by 2, 4
and 8. Near 1: gradient descent lengthens the motion along the truth; near 0 or negative: from
there the loss gives no direction. This is what a pose network sees at initialisation (short
motion, a nearly constant depth) and on its way to the true motion.

    python -m benchmarks.tools.motion_descent --config configs/synthetic_benchmark.yaml \\
        --eps 0.02 0.5 --samples 10 --out motion_descent.json

CPU is enough; no network is involved.
"""

from __future__ import annotations

import argparse
import json
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from benchmarks.tools.config_args import add_config_arguments, config_from_arguments
from depthformer.data.factory import build_dataset
from depthformer.data.transforms import resize_frames
from depthformer.losses.photometric import reprojection_losses
from depthformer.training.checkpoint import git_commit

POOLS = (1, 2, 4, 8)
MIN_TRANSLATION_M = 0.2  # pairs moving less are skipped: no direction to compare


def descent_cosines(
    sample: Any, eps_values: Sequence[float], depth_kind: str, constant_m: float | None
) -> dict[tuple[float, int], list[float]]:
    """Per ``(eps, image pooling factor)``, the cosine of ``-dL/dt`` with the true translation,
    one per context.

    Args:
        sample: a :class:`~depthformer.data.batch.FrameSample` with ``T_ctx_tgt_gt``.
        eps_values: the translation's lengths as fractions of the true one.
        depth_kind: ``"constant"`` (``constant_m``, or the median of the sample's true depth) or
            ``"true"`` (the sample's dense true depth, nearest-resampled).
        constant_m: the constant depth in metres; None: the median of the true depth.
    """
    T_true = sample.T_ctx_tgt_gt  # (N, 4, 4)
    if depth_kind == "constant" and constant_m is None:
        constant_m = float(sample.depth_gt[sample.depth_gt > 0].median())
    H, W = sample.target_photo.shape[-2:]
    out: dict[tuple[float, int], list[float]] = {}
    for pool in POOLS:  # the images and depth once per resolution, then every eps
        size = (H // pool, W // pool)
        target, K = resize_frames(sample.target_photo, sample.K, size)
        contexts, _ = resize_frames(sample.contexts_photo, sample.K, size)
        if depth_kind == "true":
            depth = F.interpolate(sample.depth_gt[None], size=size, mode="nearest").clamp_min(0.5)
        else:
            depth = torch.full((1, 1, *size), constant_m)
        for eps in eps_values:
            t = (eps * T_true[:, :3, 3]).clone().requires_grad_(True)
            T = torch.cat([torch.cat([T_true[:, :3, :3], t[:, :, None]], -1), T_true[:, 3:]], -2)
            loss = reprojection_losses(target[None], contexts[None], depth, K[None], T[None], automask=False).loss.mean()
            (grad,) = torch.autograd.grad(loss, t)
            out[eps, pool] = F.cosine_similarity(-grad, T_true[:, :3, 3], dim=-1).tolist()
    return out


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_config_arguments(parser)
    parser.add_argument("--eps", type=float, nargs="+", default=[0.02, 0.5], help="translation / true translation")
    parser.add_argument("--depth", choices=("constant", "true"), default="constant")
    parser.add_argument("--constant-m", type=float, default=None,
                        help="the constant depth, metres (default: each sample's true median)")
    parser.add_argument("--samples", type=int, default=10, help="moving samples, spread over the dataset")
    parser.add_argument("--out", default=None, help="JSON file for the numbers")
    args = parser.parse_args(argv)
    cfg, overrides = config_from_arguments(args, ["data.num_workers=0"])
    dataset = build_dataset(cfg.data, "train", cfg.train.seed)
    stride = max(1, len(dataset) // args.samples)
    samples = []
    for index in range(0, len(dataset), stride):
        sample = dataset[index]
        if sample.T_ctx_tgt_gt is None:
            raise SystemExit("motion_descent: the data carries no true motion (synthetic, or kitti with data.load_poses=true)")
        if args.depth == "true" and sample.depth_gt is None:
            raise SystemExit("motion_descent: --depth true needs data with true depth")
        if sample.T_ctx_tgt_gt[:, :3, 3].norm(dim=-1).min() >= MIN_TRANSLATION_M:
            samples.append(sample)
        if len(samples) == args.samples:
            break
    record: dict[str, Any] = {
        "benchmark": "motion_descent", "config": args.config, "overrides": overrides, "depth": args.depth,
        "constant_m": args.constant_m, "samples": len(samples), "results": [],
        "torch": torch.__version__, "python": platform.python_version(), "commit": git_commit(),
    }
    per_cell: dict[tuple[float, int], list[float]] = {(eps, pool): [] for eps in args.eps for pool in POOLS}
    for sample in samples:
        for cell, values in descent_cosines(sample, args.eps, args.depth, args.constant_m).items():
            per_cell[cell].extend(values)
    for (eps, pool), values in per_cell.items():
        row = {"eps": eps, "pool": pool, "mean_cos": sum(values) / len(values),
               "fraction_forward": sum(v > 0 for v in values) / len(values), "cos": values}
        record["results"].append(row)
        print(f"eps {eps:<5g} images 1/{pool}: mean cos {row['mean_cos']:+.2f}, forward in "
              f"{row['fraction_forward']:.0%} of {len(values)} pairs", flush=True)
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(record, indent=1))
    return record


if __name__ == "__main__":
    main()

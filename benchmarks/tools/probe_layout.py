"""How much of a test set's depth is layout, and whether each output sees more than the layout.

Street scenes share a layout: road below, sky above, walls to the sides. A depth map that only
knows this layout, without looking at the frame, already scores well under median scaling, and
a cost volume that learnt only the layout decodes the same whatever frame it came from. Two
numbers put the other scores in scale:

- **Layout baselines** (no model): the AbsRel of another test frame's *true* depth used as
  this frame's prediction (paired as :mod:`benchmarks.tools.probe_volume_use` pairs them for
  ``other_frame``, so it is the best that edit could ever score), and of a per-pixel layout
  prior, the median true depth over the test frames more than ``GAP`` frames away in time.
- **Frame-specific correlation** per output (decoded, teacher, ``D̂_C``, ``D̂_H`` and the SSIM
  plane sweep's arg-min, which is matching alone): each frame's
  log depth, less its median over the valid pixels (median scaling's freedom), less the per-pixel
  mean of that over the test frames (the layout), against the same for the truth; Pearson's r
  over every valid pixel of every frame. 1: the output explains how each frame differs from the
  layout as the truth does; 0: it knows the layout at best.

    python -m benchmarks.tools.probe_layout RUN_DIR/checkpoints/last.pt [--set key=value ...]
        [--out probe.json] [--device cuda]
    python -m benchmarks.tools.probe_layout CONFIG.yaml [--set key=value ...]   # the baselines alone
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from benchmarks.tools.probe_common import add_probe_arguments, probe_inputs
from benchmarks.tools.probe_volume_use import shuffled_loader
from depthformer.config import EvalConfig, load_config
from depthformer.evaluation.evaluate import evaluation_dataset, output_depths
from depthformer.evaluation.protocol import eval_preset
from depthformer.viz.files import write_json

GAP = 5  # frames nearer than this in time are left out of the layout prior
OUTPUTS = ("decoded_s0", "teacher", "context", "high_response", "ssim_argmin")  # as ``output_depths`` names them


def _valid(gt: np.ndarray, protocol: EvalConfig) -> np.ndarray:
    return (gt > protocol.min_depth) & (gt < protocol.max_depth)


def _abs_rel(pred: np.ndarray, gt: np.ndarray, protocol: EvalConfig) -> float:
    """The protocol's AbsRel of one (H, W) prediction (median scaling, depth caps)."""
    m = _valid(gt, protocol) & np.isfinite(pred) & (pred > 0)
    p, g = pred[m], gt[m]
    if protocol.median_scaling:
        p = p * np.median(g) / np.median(p)
    p = np.clip(p, protocol.min_depth, protocol.max_depth)
    return float(np.mean(np.abs(p - g) / g))


def layout_baselines(gts: np.ndarray, partner: list[int], protocol: EvalConfig, gap: int = GAP) -> dict[str, float]:
    """AbsRel of predictions that ignore the frame.

    Args:
        gts: (N, H, W) true depths in metres, in time order (0 = no measurement).
        partner: per frame, the index of the frame whose truth stands in for it (itself: skipped).
        protocol: the evaluation preset.
        gap: frames nearer than this in time are left out of the layout prior.

    Returns:
        ``{"other_frame_truth", "layout_prior"}``: mean AbsRel over the frames.
    """
    log_gt = np.where(_valid(gts, protocol), np.log(np.maximum(gts, protocol.min_depth)), np.nan)
    other, prior = [], []
    for i in range(len(gts)):
        if partner[i] != i:
            other.append(_abs_rel(gts[partner[i]], gts[i], protocol))
        far = [k for k in range(len(gts)) if abs(k - i) > gap] or [k for k in range(len(gts)) if k != i]
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # a pixel no frame measures: NaN
            layout = np.exp(np.nanmedian(log_gt[far], axis=0))
        prior.append(_abs_rel(layout, gts[i], protocol))
    return {"other_frame_truth": float(np.mean(other)) if other else float("nan"),
            "layout_prior": float(np.mean(prior))}  # fmt: skip


def frame_specific_r(preds: np.ndarray, gts: np.ndarray, protocol: EvalConfig) -> float:
    """Pearson's r between the frame-specific parts of predicted and true log depth.

    Args:
        preds: (N, H, W) predicted depths in metres (> 0), at the truth's resolution.
        gts: (N, H, W) true depths in metres (0 = no measurement).
        protocol: the evaluation preset (its depth caps pick the valid pixels).
    """
    valid = _valid(gts, protocol)
    log_p = np.where(valid, np.log(np.maximum(preds, protocol.min_depth)), np.nan).astype(np.float64)
    log_g = np.where(valid, np.log(np.maximum(gts, protocol.min_depth)), np.nan)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # a pixel no frame measures: NaN, dropped below
        for i in range(len(gts)):  # median scaling: each frame's own level is free
            log_p[i] -= np.nanmedian(log_p[i])
            log_g[i] -= np.nanmedian(log_g[i])
        # the layout: per pixel, the mean over the frames that measure it (the same for both)
        res_p = log_p - np.nanmean(log_p, axis=0)
        res_g = log_g - np.nanmean(log_g, axis=0)
    m = valid & np.isfinite(res_g)
    a, b = res_p[m], res_g[m]
    if a.size < 2 or a.std() == 0 or b.std() == 0:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


def _partners(order: list[int], batch_size: int) -> dict[int, int]:
    """Per dataset index, the frame whose volume ``other_frame`` hands it: its batch rolled by one."""
    partner = {}
    for start in range(0, len(order), batch_size):
        block = order[start:start + batch_size]
        for j, index in enumerate(block):
            partner[index] = block[(j - 1) % len(block)]
    return partner


def _collect(model, loader: DataLoader, device: torch.device) -> tuple[dict[str, list[np.ndarray]], list[np.ndarray], list[int]]:
    """Every output resized to the truth (bilinear), the truths, and each frame's dataset index."""
    outputs: dict[str, list[np.ndarray]] = {}
    gts: list[np.ndarray] = []
    order = list(loader.sampler)
    with torch.no_grad():
        for batch, maps in loader:
            if maps is None:
                raise SystemExit("probe_layout: the test set has no ground-truth depth")
            depths = output_depths(model(batch.to(device), compute_baselines=True))
            size = maps[0].shape
            for name in OUTPUTS:
                if name not in depths:
                    continue
                up = F.interpolate(depths[name].float(), size=size, mode="bilinear", align_corners=False)[:, 0]
                outputs.setdefault(name, []).extend(up.cpu().numpy())
            gts += list(maps)
    return outputs, gts, order


def layout_probe(model, loader: DataLoader, protocol: EvalConfig, device: torch.device) -> dict:
    """The layout baselines of ``loader``'s test set and each output's frame-specific r.

    Args:
        model: a :class:`~depthformer.models.depthformer.DepthFormer` on ``device``.
        loader: test batches (``collate_evaluation``) in time order; re-batched here in the
            volume-use probe's fixed random order, so that the partners are the ones its
            ``other_frame`` edit uses.
        protocol: the evaluation preset.
        device: where the model runs.

    Returns:
        ``{"layout_baselines": {...}, "frame_specific_r": {output: r}}``, or a ``"skipped"``
        reason where the truths differ in size (no per-pixel layout).
    """
    model.eval()
    shuffled = shuffled_loader(loader)
    outputs, gts, order = _collect(model, shuffled, device)
    if len({g.shape for g in gts}) > 1:
        return {"skipped": "the ground-truth maps differ in size"}
    position = {index: k for k, index in enumerate(order)}  # dataset index -> collected position
    time_order = [position[i] for i in range(len(order))]
    partner_of = _partners(order, shuffled.batch_size)
    truths = np.stack([gts[k] for k in time_order])
    partner = [partner_of[i] for i in range(len(order))]
    return {
        "layout_baselines": layout_baselines(truths, partner, protocol),
        "frame_specific_r": {name: frame_specific_r(np.stack([v[k] for k in time_order]), truths, protocol)
                             for name, v in outputs.items()},  # fmt: skip
    }


def split_baselines(config: str, overrides: list[str], batch_size: int = 4) -> dict:
    """The layout baselines of a config's synthetic test split, without a model.

    The partners are the volume-use probe's for ``batch_size`` frames per batch.
    """
    cfg = load_config(config, overrides)
    dataset = evaluation_dataset(cfg, "synthetic", None)
    truths = np.stack([dataset[i].depth_gt[0].numpy() for i in range(len(dataset))])
    order = list(shuffled_loader(DataLoader(dataset, batch_size=batch_size)).sampler)
    partner = _partners(order, batch_size)
    return {"config": str(config), "overrides": overrides, "frames": len(dataset),
            "layout_baselines": layout_baselines(truths, [partner[i] for i in range(len(order))],
                                                 eval_preset("synthetic"))}  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_probe_arguments(parser)
    args = parser.parse_args(argv)
    if str(args.checkpoint).endswith((".yaml", ".yml")):
        report = split_baselines(args.checkpoint, args.overrides, args.batch_size)
    else:
        inputs = probe_inputs(args)
        report = {"checkpoint": str(args.checkpoint), "step": inputs.loaded.step, "frames": inputs.frames,
                  **layout_probe(inputs.model, inputs.loader, inputs.protocol, inputs.device)}  # fmt: skip
    if "layout_baselines" in report:
        b = report["layout_baselines"]
        print(f"layout baselines ({report['frames']} frames): another frame's truth {b['other_frame_truth']:.3f}, "
              f"per-pixel layout prior {b['layout_prior']:.3f} AbsRel")
    if "frame_specific_r" in report:
        print("frame-specific r against the truth: "
              + ", ".join(f"{k} {v:.2f}" for k, v in report["frame_specific_r"].items()))
    if args.out:
        write_json(args.out, report)
    return report


if __name__ == "__main__":
    main()

"""Evaluate every output of a model on a dataset with ground truth (DESIGN §4, paper Table 2).

Each output — the decoded depth at every scale, high-response ``D̂_H``, context-adjusted
``D̂_C``, the SAD and SSIM arg-min depths, and the single-frame teacher — goes through the same
per-image protocol (:func:`~depthformer.evaluation.metrics.evaluate_image`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from depthformer.config import EvalConfig
from depthformer.evaluation.metrics import METRIC_NAMES, DepthMetrics, evaluate_image
from depthformer.models.depthformer import DepthFormer
from depthformer.models.outputs import DepthFormerOutput

logger = logging.getLogger(__name__)


def output_depths(output: DepthFormerOutput) -> dict[str, torch.Tensor]:
    """Every evaluable depth of an output, name → (B, 1, h, w) z-depth in metres."""
    depths = {f"decoded_s{i}": d for i, d in enumerate(output.depths)}
    depths["high_response"] = output.high_response_depth
    depths["context"] = output.context_depth
    if output.sad_depth is not None:
        depths["sad_argmin"] = output.sad_depth
    if output.ssim_depth is not None:
        depths["ssim_argmin"] = output.ssim_depth
    depths["teacher"] = output.teacher_depths[0]
    return depths


@dataclass(frozen=True)
class EvaluationResult:
    """Mean metrics per output over ``num_images`` images, and per-image median scales."""

    metrics: dict[str, DepthMetrics]
    num_images: int
    median_scales: dict[str, list[float]]

    def as_dict(self) -> dict:
        return {
            "num_images": self.num_images,
            "metrics": {k: m.as_dict() for k, m in self.metrics.items()},
            "median_scale_mean": {k: sum(v) / len(v) for k, v in self.median_scales.items() if v},
        }

    def table(self) -> str:
        """A text table in the layout of the paper's Tables 1–2."""
        header = f"{'output':16s}" + "".join(f"{n:>10s}" for n in METRIC_NAMES)
        rows = [header, "-" * len(header)]
        for name, m in self.metrics.items():
            rows.append(f"{name:16s}" + "".join(f"{getattr(m, n):10.4f}" for n in METRIC_NAMES))
        return "\n".join(rows)


@torch.no_grad()
def evaluate_model(
    model: DepthFormer, loader: DataLoader, cfg: EvalConfig, device: torch.device, backend: str | None = None
) -> EvaluationResult:
    """Run the model in eval mode over ``loader`` (batches must carry ``depth_gt``)."""
    model.eval()
    per_output: dict[str, list[DepthMetrics]] = {}
    scales: dict[str, list[float]] = {}
    images = 0
    for batch in tqdm(loader, desc="evaluate", dynamic_ncols=True, leave=False):
        if batch.depth_gt is None:
            raise ValueError("evaluate_model: the dataset has no ground-truth depth")
        output = model(batch.to(device), backend=backend, compute_baselines=True)
        gts = batch.depth_gt[:, 0].numpy()
        for name, depth in output_depths(output).items():
            preds = depth[:, 0].float().cpu()
            for gt, pred in zip(gts, preds):
                result = evaluate_image(gt, pred, cfg.min_depth, cfg.max_depth, cfg.garg_crop, cfg.median_scaling)
                if result is not None:
                    per_output.setdefault(name, []).append(result[0])
                    scales.setdefault(name, []).append(result[1])
        images += len(gts)
    metrics = {name: DepthMetrics.mean(items) for name, items in per_output.items()}
    return EvaluationResult(metrics, images, scales)

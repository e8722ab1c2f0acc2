"""Depth metrics and the per-image evaluation protocol (paper §4.3, Tables 1–3).

Per image: resize the prediction to the ground-truth size (bilinear), keep pixels with
``min_depth < gt < max_depth`` (inside the Garg crop for KITTI), scale the prediction by
``median(gt) / median(pred)`` over those pixels (self-supervised depth has no metric scale),
clamp to ``[min_depth, max_depth]``, compute the seven metrics; the dataset value is the mean
over images.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F

METRIC_NAMES = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")

# Garg et al.'s crop of the KITTI Eigen split, as fractions of the ground-truth image size.
GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)


@dataclass(frozen=True)
class DepthMetrics:
    """The seven standard metrics (lower is better for the first four, higher for δ)."""

    abs_rel: float
    sq_rel: float
    rmse: float
    rmse_log: float
    a1: float
    a2: float
    a3: float

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    @staticmethod
    def mean(items: list[DepthMetrics]) -> DepthMetrics:
        if not items:
            raise ValueError("DepthMetrics.mean: no images were evaluated")
        return DepthMetrics(**{k: float(np.mean([getattr(m, k) for m in items])) for k in METRIC_NAMES})


def compute_metrics(gt: np.ndarray, pred: np.ndarray) -> DepthMetrics:
    """Metrics between matching 1-D arrays of valid ground-truth and predicted depths (metres)."""
    if gt.shape != pred.shape or gt.size == 0:
        raise ValueError(f"compute_metrics: expected equal non-empty shapes, got {gt.shape} and {pred.shape}")
    gt = gt.astype(np.float64)
    pred = pred.astype(np.float64)
    thresh = np.maximum(gt / pred, pred / gt)
    return DepthMetrics(
        abs_rel=float(np.mean(np.abs(gt - pred) / gt)),
        sq_rel=float(np.mean((gt - pred) ** 2 / gt)),
        rmse=float(np.sqrt(np.mean((gt - pred) ** 2))),
        rmse_log=float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        a1=float(np.mean(thresh < 1.25)),
        a2=float(np.mean(thresh < 1.25**2)),
        a3=float(np.mean(thresh < 1.25**3)),
    )


def evaluation_mask(gt: np.ndarray, min_depth: float, max_depth: float, garg_crop: bool) -> np.ndarray:
    """Pixels that count: ``min_depth < gt < max_depth``, inside the Garg crop if asked.

    Args:
        gt: (H, W) ground-truth depth in metres, 0 (or anything ≤ min_depth) where invalid.
    """
    mask = (gt > min_depth) & (gt < max_depth)
    if garg_crop:
        H, W = gt.shape
        top, bottom, left, right = GARG_CROP
        crop = np.zeros_like(mask)
        crop[int(top * H) : int(bottom * H), int(left * W) : int(right * W)] = True
        mask &= crop
    return mask


def protocol_pixels(
    gt: np.ndarray,
    pred: np.ndarray | torch.Tensor,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    garg_crop: bool = True,
    median_scaling: bool = True,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float] | None:
    """The pixels the protocol scores in one image, and the prediction it scores there.

    Args: as :func:`evaluate_image`.

    Returns:
        ``(mask, g, p, scale)``: the (H, W) bool mask of :func:`evaluation_mask`, the truth and
        the prediction at its pixels (1-D, metres; the prediction resized bilinearly to H×W,
        times ``scale`` and clamped to ``[min_depth, max_depth]``) and the median-scaling factor
        (1 without median scaling); None when the image has no valid ground truth.
    """
    pred_t = torch.as_tensor(pred, dtype=torch.float32)
    if pred_t.shape != gt.shape:
        pred_t = F.interpolate(pred_t[None, None], size=gt.shape, mode="bilinear", align_corners=False)[0, 0]
    mask = evaluation_mask(gt, min_depth, max_depth, garg_crop)
    if not mask.any():
        return None
    g, p = gt[mask], pred_t.numpy()[mask]
    scale = float(np.median(g) / np.median(p)) if median_scaling else 1.0
    return mask, g, np.clip(p * scale, min_depth, max_depth), scale


def evaluate_image(
    gt: np.ndarray,
    pred: np.ndarray | torch.Tensor,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    garg_crop: bool = True,
    median_scaling: bool = True,
) -> tuple[DepthMetrics, float] | None:
    """The protocol for one image.

    Args:
        gt: (H, W) ground-truth depth in metres.
        pred: (h, w) predicted depth in metres (any resolution; resized bilinearly to H×W).
        min_depth, max_depth: validity range and clamp (KITTI: 1e-3, 80; DDAD: 200).
        garg_crop: apply the Garg crop (KITTI Eigen); off for DDAD and synthetic scenes.
        median_scaling: per-image median scaling.

    Returns:
        (metrics, scale) or None when the image has no valid ground truth.
    """
    pixels = protocol_pixels(gt, pred, min_depth, max_depth, garg_crop, median_scaling)
    if pixels is None:
        return None
    _mask, g, p, scale = pixels
    return compute_metrics(g, p), scale

"""Pictures of the cost volume: matching distributions (paper Fig. 3) and confidence (Fig. 5).

For chosen target pixels, the distribution over the depth bins of

* the cross-attention cost volume ``A_p`` of the epipolar transformer (paper §3.2: the
  head-averaged softmax of the last layer, zero on invalid candidates), and
* an SSIM matching distribution of the same matching features: per bin, the SSIM (3×3
  windows, reflection padding, averaged over channels — the similarity of the SSIM plane-sweep
  baseline of paper Table 2) between the target features and the context features warped at
  that depth, mapped from ``[−1, 1]`` to ``[0, 1]``, zero on invalid bins, normalised to sum 1,

drawn as curves over the bins (x axis by bin index, labelled in metres: SID bins make it a
log-depth axis), with the ground-truth depth marked when known. The confidence map is
``c_p = max_i A_p[i]`` (paper §3.3.1), colourised in ``[0, 1]``. Plots are drawn with OpenCV
(no plotting dependency) and written atomically as PNG.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from depthformer.data.batch import FrameBatch
from depthformer.geometry import scale_intrinsics
from depthformer.models.depthformer import DepthFormer
from depthformer.models.outputs import DepthFormerOutput
from depthformer.models.plane_sweep import ssim_volume
from depthformer.ops import EpipolarSource
from depthformer.viz.colormap import write_png

_ATTENTION_BGR, _SSIM_BGR, _GT_BGR = (0, 120, 255), (200, 90, 20), (40, 160, 40)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class MatchingCurves:
    """Matching distributions of chosen pixels of one sample.

    Attributes:
        pixels: the K pixels ``(u, v)`` at the input resolution H×W.
        grid_pixels: the same pixels on the h×w matching grid.
        depth_bins: (D,) bin depths in metres.
        attention: (K, D) cross-attention distribution (sums to 1, or 0 without valid bins).
        ssim: (K, D) normalised SSIM distribution.
        gt_depth: (K,) ground-truth depth in metres at the pixels (0 = unknown).
    """

    pixels: tuple[tuple[int, int], ...]
    grid_pixels: tuple[tuple[int, int], ...]
    depth_bins: np.ndarray
    attention: np.ndarray
    ssim: np.ndarray
    gt_depth: np.ndarray


def _normalise(similarity: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(..., D) SSIM in [−1, 1] → a distribution over valid bins (zeros if none)."""
    weights = np.where(valid, np.clip((similarity + 1.0) / 2.0, 0.0, None), 0.0)
    total = weights.sum(-1, keepdims=True)
    return np.divide(weights, total, out=np.zeros_like(weights), where=total > 0)


def _matching_source(model: DepthFormer, batch: FrameBatch, output: DepthFormerOutput) -> tuple[torch.Tensor, EpipolarSource]:
    """The matching features and source the model used for ``output`` (as in its forward)."""
    B, (H, W) = batch.batch_size, batch.target.shape[-2:]
    m = batch.context_index(output.matching_offset)
    features = model.matching(torch.cat([batch.target, batch.contexts[:, m]]))  # (2B, C, h, w)
    h, w = features.shape[-2:]
    K = scale_intrinsics(batch.K, w / W, h / H)
    return features[:B], EpipolarSource(features[B:], K, output.T_ctx_tgt[:, m], output.depth_bins)


@torch.no_grad()
def matching_curves(
    model: DepthFormer, batch: FrameBatch, pixels: Sequence[tuple[int, int]], index: int = 0,
    output: DepthFormerOutput | None = None,
) -> MatchingCurves:
    """Cross-attention and SSIM distributions at ``pixels`` of sample ``index``.

    Args:
        model: the model, in eval mode, on the batch's device.
        batch: the input batch (no matching augmentation).
        pixels: ``(u, v)`` at the input resolution H×W.
        index: which sample of the batch.
        output: ``model(batch)`` if already computed.
    """
    output = output if output is not None else model(batch)
    H, W = batch.target.shape[-2:]
    _, _, h, w = output.cost_volume.attention.shape
    for u, v in pixels:
        if not (0 <= u < W and 0 <= v < H):
            raise ValueError(f"pixels: ({u}, {v}) is outside the {W}x{H} input")
    # the matching-grid pixel whose footprint contains the input pixel's centre
    grid = tuple((min(int((u + 0.5) * w / W), w - 1), min(int((v + 0.5) * h / H), h - 1)) for u, v in pixels)
    target_features, source = _matching_source(model, batch, output)
    similarity, valid = ssim_volume(target_features, source)
    us, vs = [g[0] for g in grid], [g[1] for g in grid]
    attention = output.cost_volume.attention[index][:, vs, us].T.float().cpu().numpy()  # (D, K) → (K, D)
    ssim = _normalise(similarity[index][:, vs, us].T.cpu().numpy(), valid[index][:, vs, us].T.cpu().numpy())
    gt = np.zeros(len(pixels), np.float32)
    if batch.depth_gt is not None:
        depth = batch.depth_gt[index, 0].cpu().numpy()
        Hg, Wg = depth.shape
        gt = np.array([depth[min(int((v + 0.5) * Hg / H), Hg - 1), min(int((u + 0.5) * Wg / W), Wg - 1)]
                       for u, v in pixels], np.float32)
    bins = output.depth_bins[index].float().cpu().numpy()
    return MatchingCurves(tuple(map(tuple, pixels)), grid, bins, attention, ssim, gt)


def _text(canvas: np.ndarray, text: str, org: tuple[int, int], color=(0, 0, 0), scale: float = 0.4) -> None:
    cv2.putText(canvas, text, org, _FONT, scale, color, 1, cv2.LINE_AA)


def _plot(curves: MatchingCurves, k: int, width: int = 640, height: int = 220) -> np.ndarray:
    """(height, width, 3) BGR plot of pixel ``k``'s two distributions over the bins."""
    canvas = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 50, 15, 22, 35
    D = len(curves.depth_bins)
    peak = max(float(curves.attention[k].max()), float(curves.ssim[k].max()), 1e-6) * 1.1
    x = lambda i: int(round(left + (width - left - right) * (i / max(D - 1, 1))))  # noqa: E731
    y = lambda p: int(round(height - bottom - (height - top - bottom) * p / peak))  # noqa: E731
    cv2.rectangle(canvas, (left, top), (width - right, height - bottom), (0, 0, 0), 1)
    for i in np.unique(np.linspace(0, D - 1, min(D, 6)).round().astype(int)):
        cv2.line(canvas, (x(i), height - bottom), (x(i), height - bottom + 4), (0, 0, 0), 1)
        _text(canvas, f"{curves.depth_bins[i]:.3g}", (x(i) - 12, height - bottom + 16))
    _text(canvas, "depth bin (m)", (width // 2 - 40, height - 5))
    for p in (0.0, peak / 1.1 / 2, peak / 1.1):
        _text(canvas, f"{p:.2f}", (5, y(p) + 4))
    if curves.gt_depth[k] > 0:
        i = float(np.interp(np.log(curves.gt_depth[k]), np.log(curves.depth_bins), np.arange(D)))
        cv2.line(canvas, (x(i), top), (x(i), height - bottom), _GT_BGR, 1)
    for values, color in ((curves.ssim[k], _SSIM_BGR), (curves.attention[k], _ATTENTION_BGR)):
        points = np.array([[x(i), y(p)] for i, p in enumerate(values)], np.int32)
        cv2.polylines(canvas, [points], False, color, 2, cv2.LINE_AA)
    u, v = curves.pixels[k]
    _text(canvas, f"[{k}] pixel ({u}, {v})", (left, top - 7), scale=0.45)
    for j, (label, color) in enumerate((("cross-attention", _ATTENTION_BGR), ("SSIM", _SSIM_BGR), ("ground truth", _GT_BGR))):
        _text(canvas, label, (width - right - 115, top + 15 + 14 * j), color)
    return canvas


def plot_matching_curves(curves: MatchingCurves, image: np.ndarray, path: str | Path, width: int = 640) -> Path:
    """Write the figure: the target image with the numbered pixels, then one plot per pixel.

    Args:
        curves: from :func:`matching_curves`.
        image: (H, W, 3) uint8 RGB target image at the input resolution.
        path: output PNG.
        width: figure width in pixels.
    """
    H, W = image.shape[:2]
    scale = width / W
    top = cv2.resize(np.ascontiguousarray(image[..., ::-1]), (width, int(round(H * scale))), interpolation=cv2.INTER_LINEAR)
    for k, (u, v) in enumerate(curves.pixels):
        centre = (int(round((u + 0.5) * scale)), int(round((v + 0.5) * scale)))
        cv2.circle(top, centre, 5, (0, 255, 255), 2)
        _text(top, str(k), (centre[0] + 7, centre[1] - 5), (0, 255, 255), 0.5)
    figure = np.concatenate([top] + [_plot(curves, k, width) for k in range(len(curves.pixels))], axis=0)
    return write_png(path, figure[..., ::-1])


def colorize_confidence(confidence: np.ndarray) -> np.ndarray:
    """(h, w) confidence in [0, 1] → (h, w, 3) uint8 RGB (viridis, fixed range)."""
    norm = np.clip(np.nan_to_num(confidence, nan=0.0), 0.0, 1.0)
    bgr = cv2.applyColorMap((norm * 255).round().astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    return np.ascontiguousarray(bgr[..., ::-1])


def write_confidence_map(confidence: np.ndarray, path: str | Path, image: np.ndarray | None = None) -> Path:
    """Write the max-attention confidence as a colourised PNG, with a colour bar (Fig. 5).

    Args:
        confidence: (h, w) ``c_p = max_i A_p[i]`` in [0, 1].
        path: output PNG.
        image: (H, W, 3) uint8 RGB input; when given the map is resized to H×W and drawn below it.
    """
    rgb = colorize_confidence(confidence)
    if image is not None:
        H, W = image.shape[:2]
        rgb = np.concatenate([image, cv2.resize(rgb, (W, H), interpolation=cv2.INTER_NEAREST)], axis=0)
    width = rgb.shape[1]
    bar = colorize_confidence(np.tile(np.linspace(0.0, 1.0, width), (12, 1)))
    labels = np.full((16, width, 3), 255, np.uint8)
    for value, x in ((0.0, 2), (0.5, width // 2 - 10), (1.0, width - 24)):
        _text(labels, f"{value:.1f}", (x, 12))
    return write_png(path, np.concatenate([rgb, bar, labels], axis=0))


@torch.no_grad()
def write_cost_volume_figures(
    model: DepthFormer, batch: FrameBatch, pixels: Sequence[tuple[int, int]], out_dir: str | Path, index: int = 0
) -> tuple[Path, Path]:
    """Both figures for sample ``index``: ``matching_curves.png`` and ``confidence.png`` in ``out_dir``."""
    model.eval()
    output = model(batch)
    curves = matching_curves(model, batch, pixels, index, output)
    image = (batch.target[index].permute(1, 2, 0).clamp(0, 1).cpu().numpy() * 255).round().astype(np.uint8)
    out = Path(out_dir)
    curves_png = plot_matching_curves(curves, image, out / "matching_curves.png")
    confidence_png = write_confidence_map(output.confidence[index, 0].float().cpu().numpy(), out / "confidence.png", image)
    return curves_png, confidence_png

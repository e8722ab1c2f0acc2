"""Colourised depth maps (near = bright), written atomically as PNG."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from depthformer.viz.files import atomic_path


def colorize_depth(depth: np.ndarray, max_percentile: float = 95.0) -> np.ndarray:
    """Map z-depth to a magma-coloured image of inverse depth.

    Args:
        depth: (H, W) z-depth in metres (non-positive = invalid, drawn black).
        max_percentile: inverse depths are normalised by this percentile (robust to outliers).

    Returns:
        (H, W, 3) uint8 RGB.
    """
    valid = np.isfinite(depth) & (depth > 0)
    inv = np.zeros_like(depth, dtype=np.float64)
    inv[valid] = 1.0 / depth[valid]
    top = np.percentile(inv[valid], max_percentile) if valid.any() else 1.0
    norm = np.clip(inv / max(top, 1e-12), 0.0, 1.0)
    bgr = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)
    bgr[~valid] = 0
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB (or single-channel) uint8/uint16 image via a temporary name, then rename."""
    path = Path(path)
    image = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR) if rgb.ndim == 3 else rgb
    ok, data = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"{path}: PNG encoding failed")
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.tobytes())
    return path

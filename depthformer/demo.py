"""``depthformer demo``: the whole pipeline on the embedded default, on CPU in a few minutes.

Renders synthetic training and test sequences, trains the tiny configuration, evaluates every
output against the exact synthetic ground truth (median scaling, no crop, 80 m cap), writes
colourised depth PNGs and prints the metrics.
"""

from __future__ import annotations

import json
import logging
import time
from importlib import resources
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import DataLoader

from depthformer.config import Config, load_config
from depthformer.data.batch import collate_frames
from depthformer.data.factory import build_dataset
from depthformer.device import resolve_device
from depthformer.evaluation.evaluate import EvaluationResult, evaluate_model, predict_all_outputs
from depthformer.evaluation.protocol import eval_preset
from depthformer.models.depthformer import DepthFormer
from depthformer.models.factory import build_model
from depthformer.training.checkpoint import git_commit
from depthformer.training.trainer import train
from depthformer.viz.colormap import colorize_depth, write_png

logger = logging.getLogger(__name__)

PANEL_OUTPUTS = ("decoded_s0", "high_response", "teacher")
# Ground truth with fewer valid pixels than this fraction (projected LiDAR) is dilated for display.
SPARSE_GT_FRACTION = 0.5


def tiny_config_path() -> Path:
    """The embedded tiny configuration (installed with the package)."""
    return Path(str(resources.files("depthformer.configs") / "tiny.yaml"))


def _visible_ground_truth(gt: np.ndarray, radius: int = 2) -> np.ndarray:
    """(H, W) ground truth for display: a sparse map (LiDAR points) is dilated by ``radius``
    pixels, the nearest point winning; a dense map is returned as is. Metres, 0 = invalid."""
    valid = gt > 0
    if valid.mean() >= SPARSE_GT_FRACTION:
        return gt
    inverse = np.where(valid, 1.0 / np.maximum(gt, 1e-6), 0.0).astype(np.float32)
    inverse = cv2.dilate(inverse, np.ones((2 * radius + 1, 2 * radius + 1), np.uint8))
    return np.where(inverse > 0, 1.0 / np.maximum(inverse, 1e-12), 0.0).astype(np.float32)


def _panel(
    batch_index: int, image: torch.Tensor, gt: np.ndarray, depths: dict[str, torch.Tensor], outputs: tuple[str, ...]
) -> np.ndarray:
    """(rows·H, W, 3) uint8 at the ground truth's size H×W: the image, the ground truth, then
    each output (bilinearly resized), stacked vertically."""
    H, W = gt.shape
    rgb = (image.permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    if rgb.shape[:2] != (H, W):
        rgb = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_LINEAR)
    rows = [rgb, colorize_depth(_visible_ground_truth(gt))]
    for name in outputs:
        d = torch.nn.functional.interpolate(depths[name][batch_index : batch_index + 1], size=(H, W), mode="bilinear")
        rows.append(colorize_depth(d[0, 0].numpy()))
    return np.concatenate(rows, axis=0)


@torch.no_grad()
def write_depth_images(
    model: DepthFormer, loader: DataLoader, out_dir: Path, device: torch.device, count: int = 4,
    outputs: tuple[str, ...] = PANEL_OUTPUTS,
) -> list[Path]:
    """Colourised panels (image / ground truth / each of ``outputs``) of the first ``count`` samples.

    Args:
        loader: batches with ground truth: :class:`FrameBatch` with ``depth_gt``, or the
            ``(batch, maps)`` pairs of :func:`~depthformer.evaluation.evaluate.collate_evaluation`
            (maps at another size than the input, e.g. KITTI's raw size: panels take the maps' size).
        outputs: names of :func:`~depthformer.evaluation.evaluate.output_depths` to draw.

    Returns:
        The PNG paths ``out_dir/depth_00.png``, … (near = bright).
    """
    model.eval()
    written: list[Path] = []
    for item in loader:
        batch, maps = item if isinstance(item, tuple) else (item, None)
        gts = maps if maps is not None else list(batch.depth_gt[:, 0].numpy())
        depths = {k: v.float().cpu() for k, v in predict_all_outputs(model, batch.to(device)).items()}
        for b in range(batch.batch_size):
            if len(written) == count:
                return written
            panel = _panel(b, batch.target[b], gts[b], depths, outputs)
            written.append(write_png(out_dir / f"depth_{len(written):02d}.png", panel))
    return written


def run_demo(
    out_dir: str | Path = "demo_out",
    steps: int | None = None,
    device: str | None = "cpu",
    overrides: list[str] | tuple[str, ...] = (),
    config_path: str | Path | None = None,
) -> EvaluationResult:
    """Train the tiny model on synthetic scenes, evaluate, write PNGs and ``metrics.json``."""
    out = Path(out_dir)
    extra = [f"train.max_steps={steps}"] if steps is not None else []
    cfg: Config = load_config(config_path or tiny_config_path(), [*overrides, *extra])
    dev = resolve_device(device)
    t0 = time.perf_counter()
    result = train(cfg, run_dir=out / "run", device=str(dev))
    t_train = time.perf_counter() - t0

    model_state = torch.load(result.checkpoint, map_location=dev, weights_only=True)["model"]
    model = build_model(cfg.model).to(dev)
    model.load_state_dict(model_state)
    test_set = build_dataset(cfg.data, "val")
    loader = DataLoader(test_set, batch_size=cfg.train.batch_size, collate_fn=collate_frames)
    # Synthetic scenes: no Garg crop; the backdrop (~200 m) lies beyond the 80 m cap.
    evaluation = evaluate_model(model, loader, eval_preset("synthetic"), dev)
    images = write_depth_images(model, loader, out / "depth", dev)
    t_total = time.perf_counter() - t0

    report = {
        "steps": result.step, "interrupted": result.interrupted, "device": str(dev),
        "train_seconds": round(t_train, 1), "total_seconds": round(t_total, 1),
        "torch": torch.__version__, "commit": git_commit(), "protocol": "synthetic, median scaling, cap 80 m",
        **evaluation.as_dict(),
    }
    (out / "metrics.json").write_text(json.dumps(report, indent=2))
    print(f"\nDepthFormer demo: tiny model, {result.step} steps on {dev} in {t_train:.0f} s; "
          f"evaluated on {evaluation.num_images} synthetic test frames (median scaling, cap 80 m)\n")
    print(evaluation.table())
    print(f"\ndepth images: {', '.join(str(p) for p in images)}")
    print(f"metrics: {out / 'metrics.json'}; checkpoint: {result.checkpoint}")
    return evaluation

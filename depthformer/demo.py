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

import numpy as np
import torch
from torch.utils.data import DataLoader

from depthformer.config import Config, load_config
from depthformer.data.batch import collate_frames
from depthformer.data.factory import build_dataset
from depthformer.evaluation.evaluate import EvaluationResult, evaluate_model, output_depths
from depthformer.evaluation.protocol import eval_preset
from depthformer.models.depthformer import DepthFormer
from depthformer.training.checkpoint import git_commit
from depthformer.training.trainer import resolve_device, train
from depthformer.viz.colormap import colorize_depth, write_png

logger = logging.getLogger(__name__)

PANEL_OUTPUTS = ("decoded_s0", "high_response", "teacher")


def tiny_config_path() -> Path:
    """The embedded tiny configuration (installed with the package)."""
    return Path(str(resources.files("depthformer.configs") / "tiny.yaml"))


def _panel(batch_index: int, image: torch.Tensor, gt: np.ndarray, depths: dict[str, torch.Tensor]) -> np.ndarray:
    """(rows·H, W, 3) uint8: the image, the ground truth, then each output, stacked vertically."""
    H, W = gt.shape
    rows = [(image.permute(1, 2, 0).numpy() * 255).astype(np.uint8), colorize_depth(gt)]
    for name in PANEL_OUTPUTS:
        d = torch.nn.functional.interpolate(depths[name][batch_index : batch_index + 1], size=(H, W), mode="bilinear")
        rows.append(colorize_depth(d[0, 0].numpy()))
    return np.concatenate(rows, axis=0)


@torch.no_grad()
def write_depth_images(model: DepthFormer, loader: DataLoader, out_dir: Path, device: torch.device, count: int = 4) -> list[Path]:
    """Colourised panels (image / ground truth / decoded / high-response / teacher) of a few frames."""
    model.eval()
    written: list[Path] = []
    for batch in loader:
        output = model(batch.to(device))
        depths = {k: v.float().cpu() for k, v in output_depths(output).items()}
        for b in range(batch.batch_size):
            if len(written) == count:
                return written
            panel = _panel(b, batch.target[b], batch.depth_gt[b, 0].numpy(), depths)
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
    from depthformer.models.factory import build_model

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

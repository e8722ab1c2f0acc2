"""Shared fixtures of the evaluation tests: a briefly trained tiny model and synthetic frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.testing import short_synthetic, tiny_config
from depthformer.training.checkpoint import load_checkpoint, save_checkpoint
from depthformer.training.trainer import train

# 2 training steps on one 5-frame sequence; the test set is another 5-frame sequence (seed 7).
TINY = [
    *short_synthetic(5, val_seed=7),
    "train.max_steps=2",
    "train.checkpoint_every=2",
    "train.log_every=1",
]


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A checkpoint of the tiny config trained for 2 steps on synthetic scenes (CPU, ~8 s).

    Saved again without the optimiser state, as a model for inference: a third of the size,
    so each of the many loads below is faster; the full checkpoint is deleted.
    """
    cfg = tiny_config(*TINY)
    result = train(cfg, tmp_path_factory.mktemp("tiny_run"), device="cpu")
    ckpt = load_checkpoint(result.checkpoint)
    ckpt.optimizer = ckpt.scheduler = None
    model = save_checkpoint(result.checkpoint.with_name("model.pt"), ckpt)
    result.checkpoint.unlink()  # 0.5 GB that would stay on disk until the session ends
    return model


@pytest.fixture(scope="session")
def synthetic_frames(tmp_path_factory) -> tuple[Path, np.ndarray, np.ndarray, np.ndarray]:
    """A folder of 5 synthetic 240×80 PNG frames, their (3, 3) K, (5, 80, 240, 3) RGB images and
    (5, 80, 240) exact depths in metres."""
    seq = generate_sequence(3, SyntheticSceneSpec(height=80, width=240, num_frames=5, num_boxes=2))
    folder = tmp_path_factory.mktemp("frames")
    for i, image in enumerate(seq.images):
        cv2.imwrite(str(folder / f"frame_{i:03d}.png"), np.ascontiguousarray(image[..., ::-1]))
    return folder, seq.K, seq.images, seq.depths

"""Datasets from the data config: the one place ``DataConfig`` becomes dataset arguments."""

from __future__ import annotations

import logging

from torch.utils.data import Dataset

from depthformer.config import DataConfig
from depthformer.data.sequence import FrameSequence, SequenceDataset
from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.data.transforms import Augmentation
from depthformer.errors import InputError

logger = logging.getLogger(__name__)

SPLITS = ("train", "val")


def synthetic_sequences(cfg: DataConfig, split: str) -> list[FrameSequence]:
    """Render the synthetic sequences of a split (train or val seeds) at the config's size."""
    seeds = cfg.synthetic.train_seeds if split == "train" else cfg.synthetic.val_seeds
    spec = SyntheticSceneSpec(
        height=cfg.height, width=cfg.width, num_frames=cfg.synthetic.frames_per_sequence,
        num_boxes=cfg.synthetic.num_boxes,
    )
    sequences = []
    for seed in seeds:
        seq = generate_sequence(seed, spec)
        sequences.append(
            FrameSequence(images=seq.images, K=seq.K, depths=seq.depths, T_world_cam=seq.T_world_cam, name=f"synthetic_{seed}")
        )
    return sequences


def augmentation_from_config(cfg: DataConfig) -> Augmentation:
    return Augmentation(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue, cfg.flip_probability)


def build_dataset(cfg: DataConfig, split: str, seed: int = 0) -> Dataset:
    """The dataset of ``cfg.dataset`` for ``split`` ("train": augmented, "val": not).

    Raises:
        InputError: unknown split, or a dataset kind whose loader has not landed yet.
    """
    if split not in SPLITS:
        raise InputError(f"split: expected one of {SPLITS}, got {split!r}")
    augmentation = augmentation_from_config(cfg) if split == "train" else None
    if cfg.dataset == "synthetic":
        return SequenceDataset(
            synthetic_sequences(cfg, split), cfg.height, cfg.width, cfg.context_offsets, augmentation, seed
        )
    raise InputError(f"data.dataset={cfg.dataset!r}: loader not implemented yet (training issue); use 'synthetic'")

"""Datasets from the data config: the one place ``DataConfig`` becomes dataset arguments."""

from __future__ import annotations

import logging
from pathlib import Path

from torch.utils.data import Dataset

from depthformer.config import DataConfig
from depthformer.data.ddad import DDADDataset
from depthformer.data.folder import FolderDataset
from depthformer.data.kitti import KittiRawDataset, PrecomputedDepths, split_path
from depthformer.data.sequence import FrameSequence, SequenceDataset
from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.data.synthetic_cache import cached_sequence
from depthformer.data.transforms import Augmentation
from depthformer.errors import InputError

logger = logging.getLogger(__name__)

SPLITS = ("train", "val")
# The folder dataset takes its intrinsics from this file in the frame folder (or beside
# the video) unless data.intrinsics is "kitti_average".
FOLDER_INTRINSICS_FILE = "intrinsics.txt"
# Monodepth2's averaged KITTI K, normalised (see depthformer.data.folder for the reading).
_KITTI_AVERAGE_SPEC = "0.58,1.92,0.5,0.5"


def synthetic_spec(cfg: DataConfig) -> SyntheticSceneSpec:
    """The scene knobs of the synthetic sequences: the config's size, frames and boxes."""
    return SyntheticSceneSpec(
        height=cfg.height,
        width=cfg.width,
        num_frames=cfg.synthetic.frames_per_sequence,
        num_boxes=cfg.synthetic.num_boxes,
        speed_range=tuple(cfg.synthetic.speed_range),
    )


def synthetic_sequences(cfg: DataConfig, split: str) -> list[FrameSequence]:
    """Render the synthetic sequences of a split (train or val seeds) at the config's size
    (once per ``cfg.synthetic.cache_dir`` when it is set, see :mod:`depthformer.data.synthetic_cache`)."""
    seeds = cfg.synthetic.train_seeds if split == "train" else cfg.synthetic.val_seeds
    spec = synthetic_spec(cfg)
    sequences = []
    for seed in seeds:
        cache = cfg.synthetic.cache_dir
        seq = cached_sequence(seed, spec, cache) if cache else generate_sequence(seed, spec)
        sequences.append(
            FrameSequence(
                images=seq.images,
                K=seq.K,
                depths=seq.depths,
                T_world_cam=seq.T_world_cam,
                name=f"synthetic_{seed}",
            )
        )
    return sequences


def augmentation_from_config(cfg: DataConfig) -> Augmentation:
    return Augmentation(cfg.brightness, cfg.contrast, cfg.saturation, cfg.hue, cfg.flip_probability)


def _root(cfg: DataConfig) -> Path:
    if not cfg.root:
        raise InputError(f"data.root: required for data.dataset={cfg.dataset!r} (the dataset folder or file)")
    return Path(cfg.root).expanduser()


def _kitti(cfg: DataConfig, split_file: Path, **kwargs) -> KittiRawDataset:
    return KittiRawDataset(
        _root(cfg),
        split_file,
        height=cfg.height,
        width=cfg.width,
        intrinsics=cfg.intrinsics,
        image_ext=cfg.image_ext,
        skip_bad_samples=cfg.skip_bad_samples,
        load_poses=cfg.load_poses,
        **kwargs,
    )


def _folder_intrinsics(cfg: DataConfig, root: Path) -> str:
    if cfg.intrinsics == "kitti_average":
        return _KITTI_AVERAGE_SPEC
    spec = (root if root.is_dir() else root.parent) / FOLDER_INTRINSICS_FILE
    if not spec.is_file():
        raise InputError(
            f"data.dataset='folder' needs intrinsics: write {spec} (a 3x3 K or fx fy cx cy, "
            "pixels or normalised) or set data.intrinsics=kitti_average"
        )
    return str(spec)


def build_dataset(cfg: DataConfig, split: str, seed: int = 0) -> Dataset:
    """The dataset of ``cfg.dataset`` for ``split`` ("train": augmented, "val": not).

    * ``kitti``: ``cfg.root`` is the KITTI raw root; the list is ``split_path(cfg.split, split)``
      — for the default ``eigen_zhou``, ``train_files.txt`` / ``val_files.txt``; ``cfg.split``
      may also name a folder of ``<split>_files.txt`` or one file used for both.
    * ``ddad``: ``cfg.root`` is the DGP scene dataset JSON or its folder; DGP split ``split``,
      front camera; ``cfg.split`` is not used.
    * ``folder``: ``cfg.root`` is a frame folder or a video; its intrinsics come from
      ``intrinsics.txt`` beside the frames, or the averaged KITTI K with
      ``data.intrinsics=kitti_average``. "val" is the same frames, not augmented.
    * ``synthetic``: rendered sequences (train or val seeds).

    Raises:
        InputError: unknown split, missing root, or any bad input of the dataset itself.
    """
    if split not in SPLITS:
        raise InputError(f"split: expected one of {SPLITS}, got {split!r}")
    augmentation = augmentation_from_config(cfg) if split == "train" else None
    common = {"context_offsets": cfg.context_offsets, "augmentation": augmentation, "seed": seed}
    if cfg.dataset == "synthetic":
        return SequenceDataset(synthetic_sequences(cfg, split), cfg.height, cfg.width, **common)
    if cfg.dataset == "kitti":
        return _kitti(cfg, split_path(cfg.split, split), **common)
    if cfg.dataset == "ddad":
        return DDADDataset(
            _root(cfg),
            split,
            height=cfg.height,
            width=cfg.width,
            skip_bad_samples=cfg.skip_bad_samples,
            **common,
        )
    if cfg.dataset == "folder":
        if cfg.load_poses:
            raise InputError("data.load_poses: a frame folder carries no camera motion (kitti, ddad or synthetic)")
        root = _root(cfg)
        return FolderDataset(
            root,
            _folder_intrinsics(cfg, root),
            cfg.height,
            cfg.width,
            skip_bad_samples=cfg.skip_bad_samples,
            **common,
        )
    raise InputError(f"data.dataset={cfg.dataset!r}: expected kitti, ddad, folder or synthetic")


def build_eval_dataset(
    cfg: DataConfig,
    split: str | None = None,
    gt_depths: str | Path | None = None,
    context_offsets: tuple[int, ...] = (-1,),
    keep_without_context: bool = False,
) -> Dataset:
    """The test set of ``cfg.dataset``, with ground-truth depth and no augmentation.

    Only ``t − 1`` is loaded by default: the cost volume needs no more, and asking for ``t + 1``
    would drop test frames at the end of drives.

    Args:
        cfg: the data config (root, size, intrinsics, image_ext, skip_bad_samples).
        split: KITTI: a split name or file, its ``test`` part (default ``"eigen"``; the
            improved ground truth is ``"eigen_benchmark"``); DDAD: a DGP split (default
            ``"val"``, the usual protocol); unused for synthetic data.
        gt_depths: KITTI: an ``export-gt`` ``.npz`` (one map per split line, key ``data``).
            Without it, KITTI ground truth is read from the annotated PNGs in the raw layout.
        context_offsets: context offsets of the samples.
        keep_without_context: KITTI: keep split lines whose context frames are missing, the
            target standing in for them (``KittiRawDataset(keep_without_context=True)``).

    Raises:
        InputError: a dataset kind without ground truth (folder), or missing files.
    """
    if cfg.dataset == "synthetic":
        return SequenceDataset(synthetic_sequences(cfg, "val"), cfg.height, cfg.width, context_offsets)
    if cfg.dataset == "kitti":
        if gt_depths is not None:
            depth = {"load_depth": "velodyne", "depth_fn": PrecomputedDepths.from_npz(gt_depths)}
        else:
            depth = {"load_depth": "annotated"}
        return _kitti(cfg, split_path(split or "eigen", "test"), context_offsets=context_offsets,
                      keep_without_context=keep_without_context, **depth)
    if cfg.dataset == "ddad":
        return DDADDataset(
            _root(cfg),
            split or "val",
            height=cfg.height,
            width=cfg.width,
            context_offsets=context_offsets,
            load_depth=True,
            skip_bad_samples=cfg.skip_bad_samples,
        )
    raise InputError(f"data.dataset={cfg.dataset!r} has no ground-truth depth to evaluate against")

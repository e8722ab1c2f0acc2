"""A dataset of target frames with their neighbours, over in-memory frame sequences.

Shared by every source that can hold its frames in memory (synthetic scenes, small folders of
frames). A sample is frame ``t`` with the contexts ``t + offset`` for each offset (by default
``(-1, 1)``); frames without all neighbours are not samples.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from depthformer.data.batch import FrameSample
from depthformer.data.transforms import Augmentation, augment_sample, resize_frames
from depthformer.geometry import invert_se3

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class FrameSequence:
    """Consecutive frames of one camera.

    Attributes:
        images: (N, H, W, 3) uint8 RGB.
        K: (3, 3) intrinsics in pixels at H×W.
        depths: (N, H, W) float32 ground-truth z-depth in metres (0 = invalid), or None.
        T_world_cam: (N, 4, 4) camera-to-world poses, or None.
        name: identifier used in sample names.
    """

    images: np.ndarray
    K: np.ndarray
    depths: np.ndarray | None = None
    T_world_cam: np.ndarray | None = None
    name: str = "sequence"

    def __len__(self) -> int:
        return len(self.images)


class SequenceDataset(Dataset):
    """Samples ``(t, t + offsets)`` from in-memory sequences, resized to ``(height, width)``.

    Args:
        sequences: the frame sequences.
        height, width: network input size; intrinsics are rescaled accordingly.
        context_offsets: context frame offsets, e.g. ``(-1, 1)``.
        augmentation: applied when given (training); None for evaluation.
        seed: base seed of the per-sample augmentation draws (sample ``i`` of epoch ``e`` uses
            ``seed + i`` mixed with :meth:`set_epoch`'s value), so runs are reproducible.
    """

    def __init__(
        self,
        sequences: list[FrameSequence],
        height: int,
        width: int,
        context_offsets: tuple[int, ...] = (-1, 1),
        augmentation: Augmentation | None = None,
        seed: int = 0,
    ) -> None:
        if not context_offsets or 0 in context_offsets:
            raise ValueError(f"context_offsets: expected non-zero offsets, got {context_offsets}")
        self.sequences = sequences
        self.size = (height, width)
        self.context_offsets = tuple(context_offsets)
        self.augmentation = augmentation
        self.seed = seed
        self.epoch = 0
        lo, hi = min(min(context_offsets), 0), max(max(context_offsets), 0)
        self.index = [(s, t) for s, seq in enumerate(sequences) for t in range(-lo, len(seq) - hi)]
        skipped = sum(len(seq) for seq in sequences) - len(self.index)
        logger.info("%d samples from %d sequences (%d frames without all neighbours skipped)",
                    len(self.index), len(sequences), skipped)

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draws (call once per epoch)."""
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.index)

    def _frames(self, seq: FrameSequence, ids: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
        images = torch.from_numpy(np.ascontiguousarray(seq.images[ids])).permute(0, 3, 1, 2).float() / 255.0
        K = torch.as_tensor(seq.K, dtype=torch.float32)
        return resize_frames(images, K, self.size)

    def __getitem__(self, i: int) -> FrameSample:
        s, t = self.index[i]
        seq = self.sequences[s]
        ids = [t] + [t + o for o in self.context_offsets]
        frames, K = self._frames(seq, ids)  # (1 + N, 3, h, w)
        depth_gt = None
        if seq.depths is not None:
            depth_gt = torch.from_numpy(np.ascontiguousarray(seq.depths[t]))[None].float()  # (1, H, W)
        T_gt = None
        if seq.T_world_cam is not None:
            T_wc = torch.as_tensor(seq.T_world_cam, dtype=torch.float64)
            # T_ctx_tgt = inv(T_world_ctx) @ T_world_tgt, one per context.
            T_gt = torch.stack([invert_se3(T_wc[c]) @ T_wc[t] for c in ids[1:]]).float()
        sample = FrameSample(
            target=frames[0], contexts=frames[1:], target_photo=frames[0], contexts_photo=frames[1:],
            K=K, context_offsets=self.context_offsets, depth_gt=depth_gt, T_ctx_tgt_gt=T_gt,
            name=f"{seq.name} {t:06d}",
        )
        if self.augmentation is not None:
            rng = np.random.default_rng((self.seed, self.epoch, i))
            sample = augment_sample(sample, rng, self.augmentation)
        return sample

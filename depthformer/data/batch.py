"""The sample and batch records that cross from the data loaders into the models and losses.

A sample is one target frame with its context frames: ``t−1`` builds the cost volume, ``t−1``
and ``t+1`` feed the photometric loss (docs/design.md: losses). Images are float RGB in ``[0, 1]``. Two copies
travel: the colour-augmented network inputs and the un-augmented images for the loss.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch


@dataclass(frozen=True)
class FrameSample:
    """One training or evaluation sample (no batch dimension).

    Attributes:
        target: (3, H, W) network input of frame ``t``, in [0, 1], colour-augmented.
        contexts: (N, 3, H, W) network inputs of the context frames, ordered as ``context_offsets``.
        target_photo: (3, H, W) un-augmented target for the photometric loss.
        contexts_photo: (N, 3, H, W) un-augmented context frames.
        K: (3, 3) intrinsics in pixels at H×W.
        context_offsets: frame offsets of the contexts relative to ``t``, e.g. ``(-1, 1)``.
        depth_gt: (1, H_gt, W_gt) ground-truth z-depth in metres (0 = invalid), or None.
        T_ctx_tgt_gt: (N, 4, 4) ground-truth target → context transforms, or None.
        matching_augmented: the context used for matching was replaced by the target itself
            (static-frame augmentation, docs/design.md: losses); matching must then be ignored by the loss.
        name: an identifier of the sample (e.g. ``"2011_09_26/..._sync 0000000100 l"``).
    """

    target: torch.Tensor
    contexts: torch.Tensor
    target_photo: torch.Tensor
    contexts_photo: torch.Tensor
    K: torch.Tensor
    context_offsets: tuple[int, ...] = (-1, 1)
    depth_gt: torch.Tensor | None = None
    T_ctx_tgt_gt: torch.Tensor | None = None
    matching_augmented: bool = False
    name: str = ""


@dataclass(frozen=True)
class FrameBatch:
    """A batch of :class:`FrameSample` (same fields with a leading batch dimension B).

    ``context_offsets`` is shared by the batch; ``matching_augmented`` is a (B,) bool tensor,
    ``names`` a tuple of B strings.
    """

    target: torch.Tensor
    contexts: torch.Tensor
    target_photo: torch.Tensor
    contexts_photo: torch.Tensor
    K: torch.Tensor
    context_offsets: tuple[int, ...]
    matching_augmented: torch.Tensor
    depth_gt: torch.Tensor | None = None
    T_ctx_tgt_gt: torch.Tensor | None = None
    names: tuple[str, ...] = ()

    @property
    def batch_size(self) -> int:
        return self.target.shape[0]

    def context_index(self, offset: int) -> int:
        """Position of the context frame at ``offset`` in ``contexts``."""
        if offset not in self.context_offsets:
            raise ValueError(f"no context frame at offset {offset}; batch has {self.context_offsets}")
        return self.context_offsets.index(offset)

    def to(self, device: torch.device | str, non_blocking: bool = False) -> FrameBatch:
        """A copy with every tensor moved to ``device``."""
        moved = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, torch.Tensor):
                moved[f.name] = value.to(device, non_blocking=non_blocking)
        return replace(self, **moved)


def collate_frames(samples: list[FrameSample]) -> FrameBatch:
    """Stack samples into a batch (``DataLoader(collate_fn=collate_frames)``).

    Raises:
        ValueError: if samples disagree on context offsets or on the presence of ground truth.
    """
    if not samples:
        raise ValueError("collate_frames: empty sample list")
    offsets = samples[0].context_offsets
    if any(s.context_offsets != offsets for s in samples):
        raise ValueError("collate_frames: samples have different context offsets")

    def stack_optional(name: str) -> torch.Tensor | None:
        values = [getattr(s, name) for s in samples]
        if all(v is None for v in values):
            return None
        if any(v is None for v in values):
            raise ValueError(f"collate_frames: some samples have {name} and some do not")
        return torch.stack(values)

    return FrameBatch(
        target=torch.stack([s.target for s in samples]),
        contexts=torch.stack([s.contexts for s in samples]),
        target_photo=torch.stack([s.target_photo for s in samples]),
        contexts_photo=torch.stack([s.contexts_photo for s in samples]),
        K=torch.stack([s.K for s in samples]),
        context_offsets=offsets,
        matching_augmented=torch.tensor([s.matching_augmented for s in samples], dtype=torch.bool),
        depth_gt=stack_optional("depth_gt"),
        T_ctx_tgt_gt=stack_optional("T_ctx_tgt_gt"),
        names=tuple(s.name for s in samples),
    )

"""Typed outputs of the DepthFormer networks (docs/design.md: model)."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Self

import torch

from depthformer.geometry.precision import promote_half


def _as_float32(value):
    if isinstance(value, list):
        return [_as_float32(v) for v in value]
    if isinstance(value, (CostVolumeOutput, MatchingOutput, DepthFormerOutput)):
        return value.float32()
    return promote_half(value)


class _Float32:
    """``float32()``: the same record with every bf16/fp16 tensor cast to float32 (the loss of a
    mixed-precision step is computed in full precision; other tensors are kept as they are)."""

    def float32(self) -> Self:
        return replace(self, **{f.name: _as_float32(getattr(self, f.name)) for f in fields(self)})


@dataclass(frozen=True)
class CostVolumeOutput(_Float32):
    """Output of the epipolar transformer (paper §3.2) at the matching resolution h×w.

    Attributes:
        attention: (B, D, h, w) cross-attention cost volume ``A``: head-averaged softmax of the
            last layer over valid candidates; zero for invalid candidates and for pixels
            without any valid candidate.
        logits: (B, D, h, w) head-summed pre-softmax logits of the last layer (invalid = 0).
        valid: (B, D, h, w) bool candidate validity (in view, in front of the camera).
        tokens: (B, C, h, w) refined target tokens after the last layer.
    """

    attention: torch.Tensor
    logits: torch.Tensor
    valid: torch.Tensor
    tokens: torch.Tensor


@dataclass(frozen=True)
class MatchingOutput(_Float32):
    """The matching module's outputs for one batch (paper §3.2–3.3.2), at h×w = H/4×W/4.

    Attributes:
        high_response_depth: (B, 1, h, w) ``D̂_H`` in metres.
        context_depth: (B, 1, h, w) ``D̂_C`` in metres.
        confidence: (B, 1, h, w) ``c_p = max_i A_p[i]`` in [0, 1].
        cost_volume: the transformer's :class:`CostVolumeOutput`.
        depth_bins: (B, D) depth candidates in metres.
    """

    high_response_depth: torch.Tensor
    context_depth: torch.Tensor
    confidence: torch.Tensor
    cost_volume: CostVolumeOutput
    depth_bins: torch.Tensor


@dataclass(frozen=True)
class DepthFormerOutput(_Float32):
    """Every output of :class:`~depthformer.models.depthformer.DepthFormer` for one batch.

    Resolutions: H×W is the input size, h×w = H/4×W/4 the matching resolution.

    Attributes:
        depths: multi-frame decoded z-depths in metres, finest first:
            [(B,1,H,W), (B,1,H/2,W/2), (B,1,H/4,W/4), (B,1,H/8,W/8)] (paper §3.3.3).
        teacher_depths: single-frame teacher depths, same layout (docs/design.md: model).
        high_response_depth: (B, 1, h, w) ``D̂_H`` in metres (paper §3.3.1).
        context_depth: (B, 1, h, w) ``D̂_C`` in metres (paper §3.3.2).
        confidence: (B, 1, h, w) ``c_p = max_i A_p[i]`` in [0, 1].
        cost_volume: the transformer's :class:`CostVolumeOutput` (unmasked).
        depth_bins: (B, D) depth candidates in metres.
        T_ctx_tgt: (B, N, 4, 4) predicted target → context transforms, one per context frame,
            ordered as the batch's ``context_offsets``.
        matching_offset: the context offset used to build the cost volume (``-1``).
        sad_depth: (B, 1, h, w) arg-min depth of a SAD cost volume of the same features, or
            None when not requested (no gradient).
        ssim_depth: (B, 1, h, w) arg-min depth of an SSIM cost volume, or None (no gradient).
    """

    depths: list[torch.Tensor]
    teacher_depths: list[torch.Tensor]
    high_response_depth: torch.Tensor
    context_depth: torch.Tensor
    confidence: torch.Tensor
    cost_volume: CostVolumeOutput
    depth_bins: torch.Tensor
    T_ctx_tgt: torch.Tensor
    matching_offset: int = -1
    sad_depth: torch.Tensor | None = None
    ssim_depth: torch.Tensor | None = None


# Pytree nodes, so that tools which walk a module's outputs (DistributedDataParallel's gradient
# synchronisation, torch.compile, torch.export) find the tensors inside these records.
for _cls in (CostVolumeOutput, MatchingOutput, DepthFormerOutput):
    torch.export.register_dataclass(_cls, serialized_type_name=f"depthformer.{_cls.__name__}")

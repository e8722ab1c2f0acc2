"""Epipolar cross-attention, the public op (paper §3.2).

:func:`epipolar_cross_attention` checks its inputs, applies autocast and runs the backend that
:mod:`depthformer.ops._dispatch` selects; :func:`~depthformer.ops.reference.epipolar_cross_attention_reference`
is the specification every backend matches (docs/design.md: backends).
The shared types and the reference functions are re-exported here, where users import them from.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from depthformer.ops import _dispatch
from depthformer.ops.common import (
    PARAM_TENSOR_NAMES,
    AttentionParams,
    BackendUnavailableError,
    CandidateVolume,
    EpipolarSource,
    expect_tensor,
)
from depthformer.ops.reference import (
    epipolar_coordinates,
    epipolar_cross_attention_reference,
    epipolar_sample,
)

__all__ = [
    "PARAM_TENSOR_NAMES",
    "AttentionParams",
    "BackendUnavailableError",
    "CandidateVolume",
    "EpipolarSource",
    "epipolar_coordinates",
    "epipolar_cross_attention",
    "epipolar_cross_attention_reference",
    "epipolar_sample",
]


def _check_inputs(t: torch.Tensor, source: EpipolarSource | CandidateVolume, params: AttentionParams) -> None:
    expect_tensor("t", t, (None, None, None), "(B, P, C)")
    if not t.is_floating_point():
        raise ValueError(f"t: expected a floating dtype, got {t.dtype}")
    if isinstance(source, EpipolarSource):
        Bs, Cs, h, w = source.context.shape
        Ps, device = h * w, source.context.device
    elif isinstance(source, CandidateVolume):
        (Bs, Ps, _, Cs), device = source.x.shape, source.x.device
    else:
        raise TypeError(f"source: expected EpipolarSource or CandidateVolume, got {type(source).__name__}")
    if tuple(t.shape) != (Bs, Ps, Cs):
        raise ValueError(
            f"t: expected shape (B, P, C) = {(Bs, Ps, Cs)} to match the source, got {tuple(t.shape)}"
        )
    if t.device != device:
        raise ValueError(f"t: on {t.device}, expected the source's device {device}")
    params.validate(Cs)


def _autocast_inputs(
    t: torch.Tensor, source: EpipolarSource | CandidateVolume, params: AttentionParams
) -> tuple[torch.Tensor, EpipolarSource | CandidateVolume, AttentionParams]:
    """Under ``torch.autocast`` the layer runs like an op of autocast's low-precision list: the
    tokens, candidate features and parameters are cast to the autocast dtype (the geometry —
    ``K``, ``T_ctx_tgt``, bins — stays as it is). Without autocast the inputs are unchanged."""
    device = t.device.type
    if not torch.is_autocast_enabled(device):
        return t, source, params
    dtype = torch.get_autocast_dtype(device)
    if isinstance(source, EpipolarSource):
        source = replace(source, context=source.context.to(dtype))
    else:
        source = replace(source, x=source.x.to(dtype))
    cast = {name: getattr(params, name).to(dtype) for name in PARAM_TENSOR_NAMES}
    return t.to(dtype), source, replace(params, **cast)


def epipolar_cross_attention(
    t: torch.Tensor,
    source: EpipolarSource | CandidateVolume,
    params: AttentionParams,
    backend: str | None = None,
    return_logits: bool = False,
    need_attention: bool = True,
) -> tuple[torch.Tensor, torch.Tensor | None] | tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """One epipolar cross-attention layer on the selected backend (docs/design.md: backends).

    Args:
        t: (B, P, C) target tokens, P = h·w pixels of the matching grid, row-major.
        source: :class:`EpipolarSource` (candidates sampled on the fly) or
            :class:`CandidateVolume` (after candidate self-attention).
        params: the layer's tensors, C divisible by ``params.heads``.
        backend: ``"torch"``, ``"triton"``, ``"cuda"``, ``"auto"``, or ``None`` (then
            ``DEPTHFORMER_BACKEND``, then ``"auto"``).
        return_logits: also return the head-summed logits.
        need_attention: False when the caller reads only ``t_out`` (every layer of a stack but
            the last): ``attn`` and ``logits`` are then ``None``, and the fused backends neither
            compute nor keep them.

    Returns:
        t_out: (B, P, C) updated tokens; attn: (B, P, D) head-averaged attention;
        logits: (B, P, D), only with ``return_logits``. See
        :func:`epipolar_cross_attention_reference`.

    Raises:
        ValueError: bad shapes or unknown backend name.
        BackendUnavailableError: the named backend cannot run these inputs (with reasons).
    """
    _check_inputs(t, source, params)
    t, source, params = _autocast_inputs(t, source, params)
    implementation = _dispatch.select_backend(t, source, params, backend).load()
    t_out, attn, logits = implementation(t, source, params, need_attention)
    return (t_out, attn, logits) if return_logits else (t_out, attn)

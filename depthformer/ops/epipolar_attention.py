"""Epipolar cross-attention: candidate sampling and the reference layer (DESIGN §1, §2.2, §5).

For each target pixel ``p = (u, v)`` of the ``h × w`` matching grid (``P = h·w`` pixels,
row-major, ``p = v·w + u``) and each depth bin ``d_i``, the point ``X = d_i K⁻¹ [u, v, 1]ᵀ`` is
moved into the context camera, ``x' = K (R X + t)``, and the context feature map is sampled
bilinearly (zero padding) at ``(u', v') = x'[:2] / x'[2]``. A candidate is valid iff
``0 ≤ u' ≤ w−1``, ``0 ≤ v' ≤ h−1`` and ``x'[2] > 1e-3`` (paper §3.2).

One cross-attention layer (paper §3.2, DESIGN §2.2), per head ``h`` of ``C_h = C / N_h``:
``q = W_q LN_t(t) + b_q``, ``k_i = W_k LN_x(X_i) + b_k``, ``v_i = W_v LN_x(X_i) + b_v``,
``α_h = softmax_i(q_h·k_{h,i} / √C_h)`` over the valid candidates only,
``t ← t + W_o concat_h(Σ_i α_{h,i} v_{h,i}) + b_o``; a pixel without any valid candidate gets
``α = 0`` and keeps ``t`` unchanged.

:func:`epipolar_cross_attention_reference` is the specification (materialises every tensor,
runs on any device and dtype, float64 for ``gradcheck``); :func:`epipolar_cross_attention` is
the public op, which picks a backend through :mod:`depthformer.ops._dispatch`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch
import torch.nn.functional as F

from depthformer.geometry.projection import (
    backproject,
    in_view_mask,
    pixel_to_grid,
    project,
    transform_points,
)
from depthformer.ops import _dispatch


def _expect(name: str, tensor: object, shape: tuple[int | None, ...], spec: str) -> None:
    """Raise ``ValueError`` unless ``tensor`` is a tensor of ``shape`` (``None`` = any size)."""
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name}: expected a tensor of shape {spec}, got {type(tensor).__name__}")
    ok = tensor.dim() == len(shape) and all(s is None or s == n for s, n in zip(shape, tensor.shape))
    if not ok:
        raise ValueError(f"{name}: expected shape {spec}, got {tuple(tensor.shape)}")


@dataclass(frozen=True)
class EpipolarSource:
    """A context view from which candidates are sampled on the fly.

    Attributes:
        context: (B, C, h, w) context feature map (any floating dtype).
        K: (B, 3, 3) intrinsics in pixels of the h×w grid, shared by target and context.
        T_ctx_tgt: (B, 4, 4) rigid transform, target camera frame → context camera frame (m).
        depth_bins: (B, D) positive z-depths in metres, target camera.
    """

    context: torch.Tensor
    K: torch.Tensor
    T_ctx_tgt: torch.Tensor
    depth_bins: torch.Tensor

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check shapes, devices and dtypes; raise ``ValueError`` naming the field."""
        _expect("EpipolarSource.context", self.context, (None, None, None, None), "(B, C, h, w)")
        B = self.context.shape[0]
        _expect("EpipolarSource.K", self.K, (B, 3, 3), f"(B={B}, 3, 3)")
        _expect("EpipolarSource.T_ctx_tgt", self.T_ctx_tgt, (B, 4, 4), f"(B={B}, 4, 4)")
        _expect("EpipolarSource.depth_bins", self.depth_bins, (B, None), f"(B={B}, D)")
        for name in ("context", "K", "T_ctx_tgt", "depth_bins"):
            value = getattr(self, name)
            if not value.is_floating_point():
                raise ValueError(f"EpipolarSource.{name}: expected a floating dtype, got {value.dtype}")
            if value.device != self.context.device:
                raise ValueError(
                    f"EpipolarSource.{name}: on {value.device}, expected {self.context.device} (context's device)"
                )
        if self.depth_bins.shape[1] < 1:
            raise ValueError("EpipolarSource.depth_bins: expected at least one bin (D >= 1)")

    @property
    def num_bins(self) -> int:
        """D, the number of depth candidates per pixel."""
        return self.depth_bins.shape[1]


@dataclass(frozen=True)
class CandidateVolume:
    """Materialised candidates (after candidate self-attention, DESIGN §2.2).

    Attributes:
        x: (B, P, D, C) candidate features, P = h·w target pixels (row-major), D depth bins.
        valid: (B, P, D) bool candidate validity (in view and in front of the context camera).
    """

    x: torch.Tensor
    valid: torch.Tensor

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check shapes, devices and dtypes; raise ``ValueError`` naming the field."""
        _expect("CandidateVolume.x", self.x, (None, None, None, None), "(B, P, D, C)")
        B, P, D, _ = self.x.shape
        _expect("CandidateVolume.valid", self.valid, (B, P, D), f"(B={B}, P={P}, D={D})")
        if not self.x.is_floating_point():
            raise ValueError(f"CandidateVolume.x: expected a floating dtype, got {self.x.dtype}")
        if self.valid.dtype != torch.bool:
            raise ValueError(f"CandidateVolume.valid: expected dtype torch.bool, got {self.valid.dtype}")
        if self.valid.device != self.x.device:
            raise ValueError(
                f"CandidateVolume.valid: on {self.valid.device}, expected {self.x.device} (x's device)"
            )


@dataclass(frozen=True)
class AttentionParams:
    """The tensors of one cross-attention layer (``nn.Linear`` layout: weight is out × in).

    Attributes:
        ln_t_weight, ln_t_bias: (C,) LayerNorm of the target token.
        ln_x_weight, ln_x_bias: (C,) LayerNorm of the candidates.
        w_q, w_k, w_v, w_o: (C, C) query, key, value and output projections.
        b_q, b_k, b_v, b_o: (C,) their biases.
        heads: N_h, dividing C.
        eps: LayerNorm epsilon (both norms).
    """

    ln_t_weight: torch.Tensor
    ln_t_bias: torch.Tensor
    ln_x_weight: torch.Tensor
    ln_x_bias: torch.Tensor
    w_q: torch.Tensor
    w_k: torch.Tensor
    w_v: torch.Tensor
    w_o: torch.Tensor
    b_q: torch.Tensor
    b_k: torch.Tensor
    b_v: torch.Tensor
    b_o: torch.Tensor
    heads: int
    eps: float = 1e-5

    def validate(self, channels: int) -> None:
        """Check every tensor against ``channels`` = C and that ``heads`` divides C."""
        if self.heads < 1 or channels % self.heads != 0:
            raise ValueError(f"AttentionParams.heads: expected a divisor of C={channels}, got {self.heads}")
        for name in ("ln_t_weight", "ln_t_bias", "ln_x_weight", "ln_x_bias", "b_q", "b_k", "b_v", "b_o"):
            _expect(f"AttentionParams.{name}", getattr(self, name), (channels,), f"(C={channels},)")
        for name in ("w_q", "w_k", "w_v", "w_o"):
            _expect(
                f"AttentionParams.{name}", getattr(self, name), (channels, channels), f"(C={channels}, C)"
            )


# The tensor fields of AttentionParams, in declaration order. Code that runs under torch.compile
# iterates over these names: ``vars(params).items()`` broke the graph in every layer on the GPU
# machine's torch 2.11 (the compiled 6-layer stack ran as 16 graphs, its host time above its
# kernels' time: ``benchmarks/results/compiled_timeline_80cbc28_nvidia_h100.json``).
PARAM_TENSOR_NAMES = tuple(
    f.name for f in fields(AttentionParams) if f.type in ("torch.Tensor", torch.Tensor)
)


def epipolar_coordinates(source: EpipolarSource) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each target pixel's depth candidates land in the context map (DESIGN §1).

    No gradient flows to ``K``, ``T_ctx_tgt`` or ``depth_bins`` (the pose used for matching
    is detached, DESIGN §2.7).

    Args:
        source: the context view; its K, T_ctx_tgt and depth_bins are used.

    Returns:
        uv: (B, P, D, 2) continuous pixel coordinates ``(u', v')`` in the context map, in the
            dtype of K promoted to at least float32; finite even for invalid candidates.
        valid: (B, P, D) bool, ``0 ≤ u' ≤ w−1``, ``0 ≤ v' ≤ h−1`` and projected depth > 1e-3.
    """
    B, _, h, w = source.context.shape
    dtype = torch.promote_types(source.K.dtype, torch.float32)
    K = source.K.detach().to(dtype)
    T = source.T_ctx_tgt.detach().to(dtype)
    bins = source.depth_bins.detach().to(dtype)
    unit = torch.ones(B, 1, h, w, dtype=dtype, device=K.device)
    rays = backproject(unit, K).reshape(B, 3, h * w, 1)  # (B, 3, P, 1) = K⁻¹ [u, v, 1]ᵀ
    points = rays * bins[:, None, None, :]  # (B, 3, P, D), target frame, metres
    uv, z = project(transform_points(T, points), K)  # (B, 2, P, D), (B, 1, P, D)
    valid = in_view_mask(uv, z, h, w)[:, 0]  # (B, P, D)
    return uv.permute(0, 2, 3, 1), valid  # (B, P, D, 2)


def epipolar_sample(source: EpipolarSource) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear candidates ``X_p[i] = F(I_c)⟨u'_i, v'_i⟩`` with zero padding (DESIGN §1, §2.2).

    Invalid candidates are still sampled (they are masked by the attention). Gradients flow
    to ``source.context`` only.

    Args:
        source: the context view.

    Returns:
        x: (B, P, D, C) candidates, dtype of ``source.context``.
        valid: (B, P, D) bool validity, as :func:`epipolar_coordinates`.
    """
    context = source.context
    _, C, h, w = context.shape
    uv, valid = epipolar_coordinates(source)
    # Far-outside coordinates are clamped to just beyond the edge: same all-zero taps, no
    # float → int overflow inside grid_sample for nearly-singular projections.
    grid = pixel_to_grid(uv.permute(0, 3, 1, 2), h, w).clamp(-2.0, 2.0)  # (B, P, D, 2)
    work = torch.promote_types(context.dtype, torch.float32)  # sample low precision in fp32
    x = F.grid_sample(
        context.to(work), grid.to(work), mode="bilinear", padding_mode="zeros", align_corners=False
    )  # (B, C, P, D)
    return x.permute(0, 2, 3, 1).to(context.dtype), valid  # (B, P, D, C)


def _candidates(source: EpipolarSource | CandidateVolume) -> tuple[torch.Tensor, torch.Tensor]:
    if isinstance(source, EpipolarSource):
        return epipolar_sample(source)
    return source.x, source.valid


def epipolar_cross_attention_reference(
    t: torch.Tensor, source: EpipolarSource | CandidateVolume, params: AttentionParams
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One epipolar cross-attention layer, materialising everything (the specification, §2.2).

    Args:
        t: (B, P, C) target tokens, P = h·w pixels in row-major order.
        source: the context view (candidates sampled here) or a candidate volume.
        params: the layer's norms and projections.

    Returns:
        t_out: (B, P, C) ``t + W_o concat_h(Σ_i α_{h,i} v_{h,i}) + b_o``; exactly ``t`` at
            pixels without any valid candidate.
        attn: (B, P, D) head-mean of ``α`` (sums to 1 over the valid candidates, 0 elsewhere).
        logits: (B, P, D) head-sum of ``q_h·k_{h,i}/√C_h``, 0 at invalid candidates.
    """
    x, valid = _candidates(source)  # (B, P, D, C), (B, P, D)
    B, P, C = t.shape
    D, H = x.shape[2], params.heads
    Ch = C // H
    t_norm = F.layer_norm(t, (C,), params.ln_t_weight, params.ln_t_bias, params.eps)
    x_norm = F.layer_norm(x, (C,), params.ln_x_weight, params.ln_x_bias, params.eps)
    q = F.linear(t_norm, params.w_q, params.b_q).reshape(B, P, H, Ch)
    k = F.linear(x_norm, params.w_k, params.b_k).reshape(B, P, D, H, Ch)
    v = F.linear(x_norm, params.w_v, params.b_v).reshape(B, P, D, H, Ch)
    logits = torch.einsum("bphc,bpdhc->bphd", q, k) / math.sqrt(Ch)  # (B, P, H, D)

    mask = valid[:, :, None, :]  # (B, P, 1, D)
    any_valid = valid.any(dim=-1)  # (B, P)
    # -inf at invalid candidates gives them weight exactly 0; rows without any valid candidate
    # get finite logits (no NaN from softmax) and are zeroed right after.
    masked = logits.masked_fill(~mask, float("-inf")).masked_fill(~any_valid[:, :, None, None], 0.0)
    alpha = torch.softmax(masked, dim=-1).masked_fill(~mask, 0.0)  # (B, P, H, D)

    mixed = torch.einsum("bphd,bpdhc->bphc", alpha, v).reshape(B, P, C)  # concat over heads
    update = F.linear(mixed, params.w_o, params.b_o)  # (B, P, C)
    t_out = torch.where(any_valid[..., None], t + update, t)
    attn = alpha.mean(dim=2)  # (B, P, D)
    logits_sum = logits.masked_fill(~mask, 0.0).sum(dim=2)  # (B, P, D)
    return t_out, attn, logits_sum


def _check_inputs(t: torch.Tensor, source: EpipolarSource | CandidateVolume, params: AttentionParams) -> None:
    _expect("t", t, (None, None, None), "(B, P, C)")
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
    """One epipolar cross-attention layer on the selected backend (DESIGN §5).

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

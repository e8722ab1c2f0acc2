"""The PyTorch reference of the epipolar cross-attention layer: the ``"torch"`` backend.

For each target pixel ``p = (u, v)`` of the ``h × w`` matching grid (``P = h·w`` pixels,
row-major, ``p = v·w + u``) and each depth bin ``d_i``, the point ``X = d_i K⁻¹ [u, v, 1]ᵀ`` is
moved into the context camera, ``x' = K (R X + t)``, and the context feature map is sampled
bilinearly (zero padding) at ``(u', v') = x'[:2] / x'[2]``. A candidate is valid iff
``0 ≤ u' ≤ w−1``, ``0 ≤ v' ≤ h−1`` and ``x'[2] > 1e-3`` (paper §3.2).

One cross-attention layer (paper §3.2), per head ``h`` of ``C_h = C / N_h``:
``q = W_q LN_t(t) + b_q``, ``k_i = W_k LN_x(X_i) + b_k``, ``v_i = W_v LN_x(X_i) + b_v``,
``α_h = softmax_i(q_h·k_{h,i} / √C_h)`` over the valid candidates only,
``t ← t + W_o concat_h(Σ_i α_{h,i} v_{h,i}) + b_o``; a pixel without any valid candidate gets
``α = 0`` and keeps ``t`` unchanged.

:func:`epipolar_cross_attention_reference` is the specification: it materialises every tensor,
runs on any device and dtype (float64 for ``gradcheck``), and every fast backend is tested
against it.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from depthformer.geometry.projection import (
    backproject,
    in_view_mask,
    pixel_to_grid,
    project,
    transform_points,
)
from depthformer.ops.common import AttentionParams, CandidateVolume, EpipolarSource


def epipolar_coordinates(source: EpipolarSource) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each target pixel's depth candidates land in the context map (docs/design.md: geometry).

    No gradient flows to ``K``, ``T_ctx_tgt`` or ``depth_bins`` (the pose used for matching
    is detached: the pose network learns from the photometric loss alone).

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
    """Bilinear candidates ``X_p[i] = F(I_c)⟨u'_i, v'_i⟩`` with zero padding (paper §3.2).

    Invalid candidates are still sampled (they are masked by the attention). Gradients flow
    to ``source.context`` only.

    Args:
        source: the context view.

    Returns:
        x: (B, P, D, C) candidates, dtype of ``source.context``.
        valid: (B, P, D) bool validity, as :func:`epipolar_coordinates`.
    """
    uv, valid = epipolar_coordinates(source)
    return sample_candidates(source.context, uv), valid


def sample_candidates(context: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of ``context`` at continuous pixel coordinates, zero outside the map.

    The sampling step of :func:`epipolar_sample`, for any subset of pixels (the transformer
    samples the candidates of one chunk of pixels at a time).

    Args:
        context: (B, C, h, w) feature map.
        uv: (B, N, D, 2) pixel coordinates ``(u', v')`` in ``context`` (N pixels, D each).

    Returns:
        (B, N, D, C) samples in the dtype of ``context`` (low precision is sampled in fp32).
    """
    h, w = context.shape[-2:]
    # Far-outside coordinates are clamped to just beyond the edge: same all-zero taps, no
    # float → int overflow inside grid_sample for nearly-singular projections.
    grid = pixel_to_grid(uv.permute(0, 3, 1, 2), h, w).clamp(-2.0, 2.0)  # (B, N, D, 2)
    work = torch.promote_types(context.dtype, torch.float32)  # sample low precision in fp32
    x = F.grid_sample(
        context.to(work), grid.to(work), mode="bilinear", padding_mode="zeros", align_corners=False
    )  # (B, C, N, D)
    return x.permute(0, 2, 3, 1).to(context.dtype)  # (B, N, D, C)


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

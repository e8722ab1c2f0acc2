"""Backward kernel of the fused epipolar cross-attention layer (paper §3.2; docs/design.md: backends).

Reference: the autograd of
:func:`depthformer.ops.reference.epipolar_cross_attention_reference` restricted to the
attention core of :mod:`depthformer.kernels.attention_fwd`; the host differentiates the dense
projections around it.
"""

from __future__ import annotations

import triton
import triton.language as tl
from depthformer.kernels.candidates import (
    first_taps,
    layer_norm_rows,
    load_candidates,
    scatter_bilinear,
    scatter_bilinear_fixed,
    scatter_bilinear_merged,
)

SCATTER_FLOAT = 0  # fp32 atomics into dctx (default; the sum's rounding depends on their order)
SCATTER_MAX = 1  # no scatter: max |dX| over the program's candidates into dmax (first pass)
SCATTER_FIXED = 2  # int64 fixed-point atomics at the scale in scale_ptr (bitwise reproducible)


@triton.jit
def epipolar_attention_bwd_kernel(
    ctx_ptr, corner_ptr, weights_ptr,  # EpipolarSource: (B, h, w, C), its tap table (B, P, D), (B, P, 4, D)
    x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,  # CandidateVolume
    qt_ptr, c_ptr, s_ptr, lse_ptr,  # saved: (B, P, H, C) fp32, (B, P, H) fp32, (B, P, H, C), (B, P, H) fp32
    ds_ptr, dattn_ptr, adot_ptr, dlogits_ptr,  # incoming: (B, P, H, C), (B, P, D), (B, P, H) fp32, (B, P, D)
    dctx_ptr, dx_ptr, dqt_ptr, dc_ptr,  # outgoing: (B, h, w, C) fp32 / int64 | (B, P, D, C); (B, P, H, C); (B, P, H)
    dmax_ptr, scale_ptr,  # SCATTER_MAX: (1,) fp32 max |dX|; SCATTER_FIXED: (1,) fp32 power-of-two scale
    BP, P, D, C, H_img, W_img, eps,
    SOURCE: tl.constexpr, HEADS: tl.constexpr, HAS_DATTN: tl.constexpr, HAS_DLOGITS: tl.constexpr,
    NEED_DX: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_H: tl.constexpr,
    PRECISION: tl.constexpr, MERGE_TAPS: tl.constexpr, FUSE_DOTS: tl.constexpr, PIXELS: tl.constexpr,
    SCATTER: tl.constexpr, PREFETCH: tl.constexpr,
):  # fmt: skip
    """Gradients of one target pixel's attention: ``dq̃``, ``dc`` and the candidates' ``dX``.

    Maths (per pixel, head ``h``, valid candidate ``i``; ``α`` recomputed from ``lse``):

    * ``dα_{h,i} = ds_h·x̂_i + dattn_i / H`` and
      ``δ_h = Σ_j α_{h,j} dα_{h,j} = ds_h·s_h + a_h``, where the host computes
      ``a_h = (1/H) Σ_j α_{h,j} dattn_j`` from the forward's saved per-head ``α`` (``adot``),
      so no sweep over the bins has to come first;
    * ``dℓ_{h,i} = α_{h,i} (dα_{h,i} − δ_h) + m_i dlogits_i`` (softmax and the head-summed
      logits);
    * ``dq̃_h = Σ_i dℓ_{h,i} x̂_i``, ``dc_h = Σ_i dℓ_{h,i}``;
    * ``dx̂_i = Σ_h α_{h,i} ds_h + Σ_h dℓ_{h,i} q̃_h``; LayerNorm backward analytically,
      ``dX_i = (dx̂_i − mean(dx̂_i) − x̂_i mean(dx̂_i ⊙ x̂_i)) / σ_i``;
    * ``dX_i`` goes to the four bilinear taps (the tap table's) of the fp32 channels-last buffer with relaxed
      ``tl.atomic_add`` (``SOURCE``; with ``MERGE_TAPS`` consecutive bins on one bilinear
      corner are summed in registers first and issue one set of atomics), or is stored into
      ``dx`` (B, P, D, C) (volume). ``SCATTER`` picks the context gradient's accumulation:
      fp32 atomics (``SCATTER_FLOAT``), or the two passes of the deterministic mode, first the
      largest ``|dX|`` (``SCATTER_MAX``, one ``atomic_max`` per program; no scatter, no ``dq̃``,
      ``dc``), then
      int64 fixed-point atomics at the host's scale (``SCATTER_FIXED``).

    Programs: one per ``PIXELS`` consecutive (sample, pixel) rows, ``grid = (⌈B·P / PIXELS⌉,)``,
    done one after the other (as in the forward kernel). The pixel's ``q̃``, ``ds`` (H, C) are
    loaded once (with ``HAS_DATTN`` also ``a``); one sweep over the D bins recomputes the gather
    and ``α`` and produces every gradient.
    Per tile the products are five ``tl.dot`` (``PRECISION`` as in the forward): ``ℓ = x̂ q̃ᵀ``,
    ``ds·x̂ = x̂ dsᵀ``, ``dq̃ += dℓᵀ x̂``, ``dx̂ = α ds + dℓ q̃`` (heads padded to
    ``BLOCK_H ≥ 16`` with zero rows). With ``FUSE_DOTS`` the two products that share an operand
    run as one of twice the width: ``[ℓ | ds·x̂] = x̂ [q̃ | ds]ᵀ`` and
    ``dx̂ = [α | dℓ] [ds ; q̃]`` (columns / rows of the two interleaved per head by
    ``tl.join``), three ``tl.dot`` per tile instead of five; same sums, other rounding order
    inside each product. Nothing of size ``D·C`` per pixel is stored. Invalid
    candidates contribute nothing and get ``dX = 0``; no gradient reaches the geometry.
    Per-pixel state: ``q̃``, ``ds``, ``dq̃`` (H, C), a tile ``X`` (BLOCK_D, C) and its ``dX``.
    """
    pid = tl.program_id(0)
    for j in range(PIXELS):
        r = pid * PIXELS + j
        if r < BP:
            _pixel_gradients(
                ctx_ptr, corner_ptr, weights_ptr, x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,
                qt_ptr, c_ptr, s_ptr, lse_ptr, ds_ptr, dattn_ptr, adot_ptr, dlogits_ptr, dctx_ptr, dx_ptr, dqt_ptr,
                dc_ptr, dmax_ptr, scale_ptr, r // P, r % P, r.to(tl.int64), D, C, H_img, W_img,
                eps, SOURCE, HEADS, HAS_DATTN, HAS_DLOGITS, NEED_DX, BLOCK_D, BLOCK_C, BLOCK_H, PRECISION,
                MERGE_TAPS, FUSE_DOTS, SCATTER, PREFETCH,
            )  # fmt: skip


@triton.jit
def _pixel_gradients(
    ctx_ptr, corner_ptr, weights_ptr, x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,
    qt_ptr, c_ptr, s_ptr, lse_ptr, ds_ptr, dattn_ptr, adot_ptr, dlogits_ptr, dctx_ptr, dx_ptr, dqt_ptr, dc_ptr,
    dmax_ptr, scale_ptr, b, p, row, D, C, H_img, W_img, eps,
    SOURCE: tl.constexpr, HEADS: tl.constexpr, HAS_DATTN: tl.constexpr, HAS_DLOGITS: tl.constexpr,
    NEED_DX: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_H: tl.constexpr,
    PRECISION: tl.constexpr, MERGE_TAPS: tl.constexpr, FUSE_DOTS: tl.constexpr, SCATTER: tl.constexpr,
    PREFETCH: tl.constexpr,
):  # fmt: skip
    """The gradients of one (sample ``b``, pixel ``p``) row (``row = b·P + p``, int64); see
    :func:`epipolar_attention_bwd_kernel`."""
    c_offs = tl.arange(0, BLOCK_C)
    c_mask = c_offs < C
    h_offs = tl.arange(0, BLOCK_H)
    h_mask = h_offs < HEADS
    hc_offs = (row * HEADS + h_offs[:, None]) * C + c_offs[None, :]
    hc_mask = h_mask[:, None] & c_mask[None, :]
    q_h = tl.load(qt_ptr + hc_offs, mask=hc_mask, other=0.0)  # (BLOCK_H, BLOCK_C) fp32
    q_t = tl.trans(q_h)  # (BLOCK_C, BLOCK_H)
    ds_h = tl.load(ds_ptr + hc_offs, mask=hc_mask, other=0.0).to(tl.float32)
    ds_t = tl.trans(ds_h)
    s_h = tl.load(s_ptr + hc_offs, mask=hc_mask, other=0.0).to(tl.float32)
    c_h = tl.load(c_ptr + row * HEADS + h_offs, mask=h_mask, other=0.0)
    lse = tl.load(lse_ptr + row * HEADS + h_offs, mask=h_mask, other=float("inf"))
    delta = tl.sum(ds_h * s_h, axis=1)  # (BLOCK_H,) ds_h·s_h
    if FUSE_DOTS:
        # column 2h: q̃_h, column 2h + 1: ds_h — (BLOCK_C, 2·BLOCK_H)
        qd_t = tl.reshape(tl.join(q_t, ds_t), (BLOCK_C, 2 * BLOCK_H))
        # row 2h: ds_h, row 2h + 1: q̃_h — (2·BLOCK_H, BLOCK_C)
        dq_rows = tl.reshape(tl.permute(tl.join(ds_h, q_h), (0, 2, 1)), (2 * BLOCK_H, BLOCK_C))

    if HAS_DATTN:
        delta += tl.load(adot_ptr + row * HEADS + h_offs, mask=h_mask, other=0.0)  # (1/H) Σ_j α_{h,j} dattn_j

    dqt = tl.zeros([BLOCK_H, BLOCK_C], tl.float32)
    dc = tl.zeros([BLOCK_H], tl.float32)
    dmax = tl.zeros([1], tl.float32)  # SCATTER_MAX: the largest |dX| so far
    if SCATTER == 2:
        scale = tl.load(scale_ptr)
    taps = first_taps(corner_ptr, weights_ptr, row, D, BLOCK_D, SOURCE, PREFETCH)
    for k in range(tl.cdiv(D, BLOCK_D)):
        d_offs = k * BLOCK_D + tl.arange(0, BLOCK_D)
        x, valid, corner, w00, w01, w10, w11, taps = load_candidates(
            ctx_ptr, corner_ptr, weights_ptr, x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,
            b, p, row, d_offs, D, c_offs, c_mask, C, H_img, W_img, taps, SOURCE, PREFETCH,
        )  # fmt: skip
        x_hat, rstd = layer_norm_rows(x, c_mask, C, eps)
        keep = valid[:, None] & h_mask[None, :]
        if FUSE_DOTS:
            both = tl.dot(x_hat, qd_t, input_precision=PRECISION)  # (BLOCK_D, 2·BLOCK_H)
            ell, d_alpha = tl.split(tl.reshape(both, (BLOCK_D, BLOCK_H, 2)))
            ell += c_h[None, :]
        else:
            ell = tl.dot(x_hat, q_t, input_precision=PRECISION) + c_h[None, :]  # (BLOCK_D, BLOCK_H)
            d_alpha = tl.dot(x_hat, ds_t, input_precision=PRECISION)  # (BLOCK_D, BLOCK_H)
        alpha = tl.where(keep, tl.exp(ell - lse[None, :]), 0.0)
        if HAS_DATTN:
            g_attn = tl.load(dattn_ptr + row * D + d_offs, mask=d_offs < D, other=0.0).to(tl.float32)
            d_alpha += g_attn[:, None] * (1.0 / HEADS)
        d_ell = alpha * (d_alpha - delta[None, :])
        if HAS_DLOGITS:
            g_logit = tl.load(dlogits_ptr + row * D + d_offs, mask=valid, other=0.0).to(tl.float32)
            d_ell += g_logit[:, None]
        d_ell = tl.where(keep, d_ell, 0.0)
        if SCATTER != 1:  # the max pass leaves dq̃ and dc to the fixed-point pass
            dc += tl.sum(d_ell, axis=0)
            dqt += tl.dot(tl.trans(d_ell), x_hat, input_precision=PRECISION)
        if NEED_DX:
            if FUSE_DOTS:
                weights = tl.reshape(tl.join(alpha, d_ell), (BLOCK_D, 2 * BLOCK_H))
                d_xhat = tl.dot(weights, dq_rows, input_precision=PRECISION)  # (BLOCK_D, BLOCK_C)
            else:
                d_xhat = tl.dot(alpha, ds_h, input_precision=PRECISION)
                d_xhat = tl.dot(d_ell, q_h, d_xhat, input_precision=PRECISION)  # (BLOCK_D, BLOCK_C)
            mean_g = tl.sum(d_xhat, axis=1) / C
            mean_gx = tl.sum(d_xhat * x_hat, axis=1) / C
            dx = rstd[:, None] * (d_xhat - mean_g[:, None] - x_hat * mean_gx[:, None])
            dx = tl.where(valid[:, None] & c_mask[None, :], dx, 0.0)
            if SOURCE and SCATTER == 1:
                dmax = tl.maximum(dmax, tl.max(tl.max(tl.abs(dx), axis=1), axis=0))
            elif SOURCE and SCATTER == 2:
                scatter_bilinear_fixed(
                    dctx_ptr, b, corner, w00, w01, w10, w11, dx, scale, c_offs, c_mask, C, H_img, W_img
                )
            elif SOURCE and MERGE_TAPS:
                scatter_bilinear_merged(
                    dctx_ptr, corner_ptr, b, row, d_offs, D, corner, w00, w01, w10, w11, dx, c_offs, c_mask, C,
                    H_img, W_img,
                )  # fmt: skip
            elif SOURCE:
                scatter_bilinear(dctx_ptr, b, corner, w00, w01, w10, w11, dx, c_offs, c_mask, C, H_img, W_img)
            else:
                dx_offs = (row * D + d_offs[:, None].to(tl.int64)) * C + c_offs[None, :]
                dx_mask = (d_offs < D)[:, None] & c_mask[None, :]
                tl.store(dx_ptr + dx_offs, dx.to(dx_ptr.dtype.element_ty), mask=dx_mask)
    if SCATTER == 1:
        tl.atomic_max(dmax_ptr + tl.arange(0, 1), dmax, sem="relaxed")
    else:
        tl.store(dqt_ptr + hc_offs, dqt, mask=hc_mask)
        tl.store(dc_ptr + row * HEADS + h_offs, dc, mask=h_mask)

"""Backward kernel of the fused epipolar cross-attention layer (paper §3.2, DESIGN §5).

Reference: the autograd of
:func:`depthformer.ops.epipolar_attention.epipolar_cross_attention_reference` restricted to the
attention core of :mod:`depthformer.kernels.attention_fwd`; the host differentiates the dense
projections around it.
"""

from __future__ import annotations

import triton
import triton.language as tl
from depthformer.kernels.candidates import layer_norm_rows, load_candidates, scatter_bilinear


@triton.jit
def epipolar_attention_bwd_kernel(
    ctx_ptr, geo_ptr, bins_ptr,  # EpipolarSource: (B, h, w, C), (B, 30), (B, D)
    x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,  # CandidateVolume
    qt_ptr, c_ptr, s_ptr, lse_ptr,  # saved: (B, P, H, C) fp32, (B, P, H) fp32, (B, P, H, C), (B, P, H) fp32
    ds_ptr, dattn_ptr, dlogits_ptr,  # incoming: (B, P, H, C), (B, P, D), (B, P, D)
    dctx_ptr, dx_ptr, dqt_ptr, dc_ptr,  # outgoing: (B, h, w, C) fp32 | (B, P, D, C); (B, P, H, C); (B, P, H)
    P, D, C, H_img, W_img, min_depth, lo, u_hi, v_hi, eps,
    SOURCE: tl.constexpr, HEADS: tl.constexpr, HAS_DATTN: tl.constexpr, HAS_DLOGITS: tl.constexpr,
    NEED_DX: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_C: tl.constexpr, BLOCK_H: tl.constexpr,
):  # fmt: skip
    """Gradients of one target pixel's attention: ``dq̃``, ``dc`` and the candidates' ``dX``.

    Maths (per pixel, head ``h``, valid candidate ``i``; ``α`` recomputed from ``lse``):

    * ``dα_{h,i} = ds_h·x̂_i + dattn_i / H`` and
      ``δ_h = Σ_j α_{h,j} dα_{h,j} = ds_h·s_h + (1/H) Σ_j α_{h,j} dattn_j``;
    * ``dℓ_{h,i} = α_{h,i} (dα_{h,i} − δ_h) + m_i dlogits_i`` (softmax and the head-summed
      logits);
    * ``dq̃_h = Σ_i dℓ_{h,i} x̂_i``, ``dc_h = Σ_i dℓ_{h,i}``;
    * ``dx̂_i = Σ_h α_{h,i} ds_h + Σ_h dℓ_{h,i} q̃_h``; LayerNorm backward analytically,
      ``dX_i = (dx̂_i − mean(dx̂_i) − x̂_i mean(dx̂_i ⊙ x̂_i)) / σ_i``;
    * ``dX_i`` goes to the four bilinear taps of the fp32 channels-last buffer with
      ``tl.atomic_add`` (``SOURCE``), or is stored into ``dx`` (B, P, D, C) (volume).

    Programs: one per (sample, pixel), ``grid = (B·P,)``. With ``HAS_DATTN`` a first sweep over
    the D bins recomputes the gather and ``α`` to finish ``δ``; the second sweep recomputes
    them again and produces every gradient, head by head (fp32 FMAs and reductions; the
    per-head rows of ``q̃``, ``ds``, ``s`` are re-read from L1 rather than held in registers),
    so nothing of size ``D·C`` per pixel is stored. Invalid candidates contribute nothing and
    get ``dX = 0``; no gradient reaches the geometry. Per-pixel state: ``dq̃`` (H, C), a tile
    ``X`` (BLOCK_D, C) and its ``dX``, a few (H,) vectors.
    """
    pid = tl.program_id(0)
    b = pid // P
    p = pid % P
    row = pid.to(tl.int64)
    c_offs = tl.arange(0, BLOCK_C)
    c_mask = c_offs < C
    h_offs = tl.arange(0, BLOCK_H)
    h_mask = h_offs < HEADS

    attn_part = tl.zeros([BLOCK_H], tl.float32)  # Σ_j α_{h,j} dattn_j
    if HAS_DATTN:
        for k in range(tl.cdiv(D, BLOCK_D)):
            d_offs = k * BLOCK_D + tl.arange(0, BLOCK_D)
            x, valid, u_ctx, v_ctx = load_candidates(
                ctx_ptr,
                geo_ptr,
                bins_ptr,
                x_ptr,
                valid_ptr,
                sx_b,
                sx_p,
                sx_d,
                sx_c,
                sv_b,
                sv_p,
                sv_d,
                b,
                p,
                d_offs,
                D,
                c_offs,
                c_mask,
                C,
                H_img,
                W_img,
                min_depth,
                lo,
                u_hi,
                v_hi,
                SOURCE,
            )
            x_hat, _ = layer_norm_rows(x, c_mask, C, eps)
            g_attn = tl.load(dattn_ptr + row * D + d_offs, mask=d_offs < D, other=0.0).to(tl.float32)
            for h in tl.static_range(HEADS):
                qt_h = tl.load(qt_ptr + (row * HEADS + h) * C + c_offs, mask=c_mask, other=0.0)
                ell_h = tl.sum(x_hat * qt_h[None, :], axis=1) + tl.load(c_ptr + row * HEADS + h)
                alpha_h = tl.where(valid, tl.exp(ell_h - tl.load(lse_ptr + row * HEADS + h)), 0.0)
                attn_part = tl.where(h_offs == h, attn_part + tl.sum(alpha_h * g_attn), attn_part)

    dqt = tl.zeros([BLOCK_H, BLOCK_C], tl.float32)
    dc = tl.zeros([BLOCK_H], tl.float32)
    for k in range(tl.cdiv(D, BLOCK_D)):
        d_offs = k * BLOCK_D + tl.arange(0, BLOCK_D)
        x, valid, u_ctx, v_ctx = load_candidates(
            ctx_ptr,
            geo_ptr,
            bins_ptr,
            x_ptr,
            valid_ptr,
            sx_b,
            sx_p,
            sx_d,
            sx_c,
            sv_b,
            sv_p,
            sv_d,
            b,
            p,
            d_offs,
            D,
            c_offs,
            c_mask,
            C,
            H_img,
            W_img,
            min_depth,
            lo,
            u_hi,
            v_hi,
            SOURCE,
        )
        x_hat, rstd = layer_norm_rows(x, c_mask, C, eps)
        g_attn = tl.zeros([BLOCK_D], tl.float32)
        if HAS_DATTN:
            g_attn = tl.load(dattn_ptr + row * D + d_offs, mask=d_offs < D, other=0.0).to(tl.float32)
        g_logit = tl.zeros([BLOCK_D], tl.float32)
        if HAS_DLOGITS:
            g_logit = tl.load(dlogits_ptr + row * D + d_offs, mask=valid, other=0.0).to(tl.float32)
        d_xhat = tl.zeros([BLOCK_D, BLOCK_C], tl.float32)
        for h in tl.static_range(HEADS):
            hc = (row * HEADS + h) * C + c_offs
            qt_h = tl.load(qt_ptr + hc, mask=c_mask, other=0.0)  # (BLOCK_C,)
            ds_h = tl.load(ds_ptr + hc, mask=c_mask, other=0.0).to(tl.float32)
            s_h = tl.load(s_ptr + hc, mask=c_mask, other=0.0).to(tl.float32)
            delta_h = tl.sum(ds_h * s_h) + tl.sum(tl.where(h_offs == h, attn_part, 0.0)) * (1.0 / HEADS)
            ell_h = tl.sum(x_hat * qt_h[None, :], axis=1) + tl.load(c_ptr + row * HEADS + h)  # (BLOCK_D,)
            alpha_h = tl.where(valid, tl.exp(ell_h - tl.load(lse_ptr + row * HEADS + h)), 0.0)
            d_alpha_h = tl.sum(x_hat * ds_h[None, :], axis=1) + g_attn * (1.0 / HEADS)
            d_ell_h = alpha_h * (d_alpha_h - delta_h) + g_logit
            dc = tl.where(h_offs == h, dc + tl.sum(d_ell_h), dc)
            dqt = tl.where(h_offs[:, None] == h, dqt + tl.sum(d_ell_h[:, None] * x_hat, axis=0)[None, :], dqt)
            d_xhat += alpha_h[:, None] * ds_h[None, :] + d_ell_h[:, None] * qt_h[None, :]
        if NEED_DX:
            mean_g = tl.sum(d_xhat, axis=1) / C
            mean_gx = tl.sum(d_xhat * x_hat, axis=1) / C
            dx = rstd[:, None] * (d_xhat - mean_g[:, None] - x_hat * mean_gx[:, None])
            dx = tl.where(valid[:, None] & c_mask[None, :], dx, 0.0)
            if SOURCE:
                scatter_bilinear(dctx_ptr, b, u_ctx, v_ctx, valid, dx, c_offs, c_mask, C, H_img, W_img)
            else:
                dx_offs = (row * D + d_offs[:, None].to(tl.int64)) * C + c_offs[None, :]
                dx_mask = (d_offs < D)[:, None] & c_mask[None, :]
                tl.store(dx_ptr + dx_offs, dx.to(dx_ptr.dtype.element_ty), mask=dx_mask)
    hc_offs = (row * HEADS + h_offs[:, None]) * C + c_offs[None, :]
    tl.store(dqt_ptr + hc_offs, dqt, mask=h_mask[:, None] & c_mask[None, :])
    tl.store(dc_ptr + row * HEADS + h_offs, dc, mask=h_mask)

"""Forward kernel of the fused epipolar cross-attention layer (paper §3.2; docs/design.md: backends).

Reference: :func:`depthformer.ops.reference.epipolar_cross_attention_reference`; this
kernel computes its attention core, the host (:mod:`depthformer.ops.triton_backend`) the dense
projections around it.
"""

from __future__ import annotations

import triton
import triton.language as tl
from depthformer.kernels.candidates import first_taps, layer_norm_rows, load_candidates


@triton.jit
def epipolar_attention_fwd_kernel(
    ctx_ptr, corner_ptr, weights_ptr,  # EpipolarSource: (B, h, w, C), its tap table (B, P, D), (B, P, 4, D)
    x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,  # CandidateVolume
    qt_ptr, c_ptr,  # (B, P, H, C) fp32 effective queries, (B, P, H) fp32 logit offsets
    s_ptr, attn_ptr, logits_ptr, lse_ptr, alpha_ptr,  # outputs
    BP, P, D, C, H_img, W_img, eps,
    SOURCE: tl.constexpr, HEADS: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_C: tl.constexpr,
    BLOCK_H: tl.constexpr, NUM_DBLK: tl.constexpr, PRECISION: tl.constexpr, PIXELS: tl.constexpr,
    PREFETCH: tl.constexpr, NEED_ATTN: tl.constexpr,
):  # fmt: skip
    """Attention of one target pixel over its D candidates, online softmax per head.

    Maths (per pixel; ``h`` head, ``i`` candidate, ``m_i`` validity): the host folds the key
    projection and the LayerNorm gain into ``q̃_h = γ ⊙ W_k,hᵀ q_h / √C_h`` and the key bias
    into ``c_h = q_h·(W_k,h β + b_k,h) / √C_h``, so the logit is
    ``ℓ_{h,i} = q̃_h·x̂_i + c_h`` with ``x̂_i = (X_i − μ_i) / σ_i`` — exactly
    ``q_h·k_{h,i} / √C_h`` of the reference. Softmax over valid ``i`` per head, then

    * ``s_h = Σ_i α_{h,i} x̂_i``  (B, P, H, C), storage dtype; the host applies
      ``W_v diag(γ)``, the value bias and ``W_o`` (valid because ``Σ_i α_{h,i} = 1``);
    * ``attn_i = (1/H) Σ_h α_{h,i}`` and ``logits_i = m_i Σ_h ℓ_{h,i}``  (B, P, D), and the
      per-head ``α_{h,i}`` (B, P, H, D) fp32, which the backward reads back;
    * ``lse_h = log Σ_i m_i exp ℓ_{h,i}`` (B, P, H) fp32, ``+inf`` when no candidate is valid
      (then ``α = 0``, ``s = 0``); the backward kernel recomputes ``α`` from it.

    Memory layout: ``q̃``, ``s`` contiguous (B, P, H, C); ``attn``, ``logits`` (B, P, D); ``α`` (B, P, H, D);
    candidates from the channels-last context at the taps of the tap table
    (``SOURCE``; :func:`~depthformer.kernels.candidates.epipolar_taps_kernel`) or a strided
    (B, P, D, C) volume.

    Programs: one per ``PIXELS`` consecutive (sample, pixel) rows, ``grid = (⌈B·P / PIXELS⌉,)``;
    the rows are done one after the other, so a row's gathers can hit the L1 lines its
    neighbour's epipolar line left (neighbouring pixels' lines lie about a pixel apart). Per
    row, the program loads its ``q̃`` once as a (C, H) matrix and walks its D bins in tiles of
    ``BLOCK_D``: gather (or read) the tile
    ``X`` (BLOCK_D, C), LayerNorm statistics in fp32, the logits of every head as one matrix
    product ``ℓ = x̂ q̃ᵀ`` (BLOCK_D, H), and ``s += αᵀ x̂`` (H, C) with flash-style rescaling.
    Both products are ``tl.dot`` with ``PRECISION`` (``"ieee"``: exact fp32 FMAs; ``"tf32"``:
    tensor cores, used with bf16 storage); heads are padded to ``BLOCK_H ≥ 16`` (zero rows of
    ``q̃``). The per-head logits of all bins stay in registers (NUM_DBLK, BLOCK_D, BLOCK_H) so
    ``attn`` and ``α`` are written after the last tile without a second gather. Without
    ``NEED_ATTN`` (a layer whose attention nobody reads: all but the last of a stack) ``attn``,
    ``logits`` and ``α`` are neither computed nor stored, nor are the logits kept. Per-pixel
    state: ``O(H·C + H·D)``.
    """
    pid = tl.program_id(0)
    for j in range(PIXELS):
        r = pid * PIXELS + j
        if r < BP:
            _attend_pixel(
                ctx_ptr, corner_ptr, weights_ptr, x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,
                qt_ptr, c_ptr, s_ptr, attn_ptr, logits_ptr, lse_ptr, alpha_ptr,
                r // P, r % P, r.to(tl.int64), D, C, H_img, W_img, eps,
                SOURCE, HEADS, BLOCK_D, BLOCK_C, BLOCK_H, NUM_DBLK, PRECISION, PREFETCH, NEED_ATTN,
            )  # fmt: skip


@triton.jit
def _attend_pixel(
    ctx_ptr, corner_ptr, weights_ptr, x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,
    qt_ptr, c_ptr, s_ptr, attn_ptr, logits_ptr, lse_ptr, alpha_ptr,
    b, p, row, D, C, H_img, W_img, eps,
    SOURCE: tl.constexpr, HEADS: tl.constexpr, BLOCK_D: tl.constexpr, BLOCK_C: tl.constexpr,
    BLOCK_H: tl.constexpr, NUM_DBLK: tl.constexpr, PRECISION: tl.constexpr, PREFETCH: tl.constexpr,
    NEED_ATTN: tl.constexpr,
):  # fmt: skip
    """The forward of one (sample ``b``, pixel ``p``) row (``row = b·P + p``, int64); see
    :func:`epipolar_attention_fwd_kernel`."""
    c_offs = tl.arange(0, BLOCK_C)
    c_mask = c_offs < C
    h_offs = tl.arange(0, BLOCK_H)
    h_mask = h_offs < HEADS
    c_h = tl.load(c_ptr + row * HEADS + h_offs, mask=h_mask, other=0.0)
    qt_offs = (row * HEADS + h_offs[None, :]) * C + c_offs[:, None]
    q_t = tl.load(qt_ptr + qt_offs, mask=c_mask[:, None] & h_mask[None, :], other=0.0)  # (BLOCK_C, BLOCK_H)

    m_run = tl.full([BLOCK_H], float("-inf"), tl.float32)
    l_run = tl.zeros([BLOCK_H], tl.float32)
    acc = tl.zeros([BLOCK_H, BLOCK_C], tl.float32)
    ell_all = tl.full([NUM_DBLK, BLOCK_D, BLOCK_H], float("-inf"), tl.float32)
    blk = tl.arange(0, NUM_DBLK)
    taps = first_taps(corner_ptr, weights_ptr, row, D, BLOCK_D, SOURCE, PREFETCH)
    for k in range(tl.cdiv(D, BLOCK_D)):
        d_offs = k * BLOCK_D + tl.arange(0, BLOCK_D)
        x, valid, _, _, _, _, _, taps = load_candidates(
            ctx_ptr, corner_ptr, weights_ptr, x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,
            b, p, row, d_offs, D, c_offs, c_mask, C, H_img, W_img, taps, SOURCE, PREFETCH,
        )  # fmt: skip
        x_hat, _ = layer_norm_rows(x, c_mask, C, eps)
        keep = valid[:, None] & h_mask[None, :]
        ell = tl.dot(x_hat, q_t, input_precision=PRECISION) + c_h[None, :]  # (BLOCK_D, BLOCK_H)
        ell = tl.where(keep, ell, float("-inf"))
        if NEED_ATTN:
            logit_sum = tl.sum(tl.where(keep, ell, 0.0), axis=1)
            tl.store(logits_ptr + row * D + d_offs, logit_sum.to(logits_ptr.dtype.element_ty), mask=d_offs < D)

        m_new = tl.maximum(m_run, tl.max(ell, axis=0))
        m_safe = tl.where(m_new == float("-inf"), 0.0, m_new)  # all-invalid so far: avoid inf − inf
        weights = tl.exp(ell - m_safe[None, :])  # exactly 0 at invalid candidates
        rescale = tl.exp(m_run - m_safe)
        l_run = l_run * rescale + tl.sum(weights, axis=0)
        acc = acc * rescale[:, None] + tl.dot(tl.trans(weights), x_hat, input_precision=PRECISION)
        m_run = m_new
        if NEED_ATTN:
            ell_all = tl.where((blk == k)[:, None, None], ell[None, :, :], ell_all)

    has_valid = l_run > 0.0
    lse = tl.where(has_valid, m_run + tl.log(tl.where(has_valid, l_run, 1.0)), float("inf"))
    inv_l = tl.where(has_valid, 1.0 / tl.where(has_valid, l_run, 1.0), 0.0)
    s = acc * inv_l[:, None]
    s_offs = (row * HEADS + h_offs[:, None]) * C + c_offs[None, :]
    tl.store(s_ptr + s_offs, s.to(s_ptr.dtype.element_ty), mask=h_mask[:, None] & c_mask[None, :])
    tl.store(lse_ptr + row * HEADS + h_offs, lse, mask=h_mask)

    if NEED_ATTN:
        alpha_all = tl.exp(ell_all - lse[None, None, :])  # (NUM_DBLK, BLOCK_D, BLOCK_H); 0 where invalid
        attn = tl.sum(alpha_all, axis=2) * (1.0 / HEADS)  # (NUM_DBLK, BLOCK_D)
        d_all = blk[:, None] * BLOCK_D + tl.arange(0, BLOCK_D)[None, :]
        tl.store(attn_ptr + row * D + d_all, attn.to(attn_ptr.dtype.element_ty), mask=d_all < D)
        alpha_row = alpha_ptr + row * HEADS * D  # this pixel's (H, D) block of the (B, P, H, D) tensor
        alpha_offs = h_offs[None, None, :] * D + d_all[:, :, None]  # int32: H·D is small
        tl.store(alpha_row + alpha_offs, alpha_all, mask=(d_all < D)[:, :, None] & h_mask[None, None, :])

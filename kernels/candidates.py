"""Triton helpers that produce one tile of epipolar candidates (DESIGN §1, §2.2).

Shared by the forward and the backward kernel of :mod:`depthformer.kernels.attention_fwd` and
:mod:`depthformer.kernels.attention_bwd`. A *tile* is ``BLOCK_D`` depth bins ``d_offs`` of one
target pixel ``p`` of batch ``b``, over all ``BLOCK_C`` (padded) channels.

References (the PyTorch specification these helpers reproduce, fp32):

* :func:`project_bins` ↔ :func:`depthformer.ops.epipolar_attention.epipolar_coordinates`
  (``backproject`` → ``transform_points`` → ``project`` → ``in_view_mask``), evaluated in the
  same order: ``ray = K⁻¹ [u, v, 1]ᵀ``, ``X = ray · d``, ``X' = R X + t``, ``x' = K X'``,
  ``(u', v') = x'[:2] / max(x'[2], 1e-3)`` with a correctly rounded division; validity
  ``lo ≤ u' ≤ u_hi``, ``lo ≤ v' ≤ v_hi``, ``x'[2] > 1e-3`` with the bounds widened by
  ``VALIDITY_TOLERANCE_PX`` on the host.
* :func:`gather_bilinear` ↔ ``F.grid_sample(..., mode="bilinear", padding_mode="zeros",
  align_corners=False)`` at those coordinates (four integer neighbours, zero outside).
* :func:`layer_norm_rows` ↔ the statistics of ``F.layer_norm`` (biased variance); the gain and
  bias are folded into the projections by the host, so only ``x̂ = (X − μ) / σ`` is formed.

Memory layout: the context map is read channels-last, ``(B, h, w, C)`` contiguous, so the
``C`` values of one tap are one contiguous (coalesced) row. The geometry is a ``(B, 30)`` fp32
row per sample: ``K⁻¹`` (9, row-major), ``T_ctx_tgt[:3, :4]`` (12, row-major), ``K`` (9).
"""

from __future__ import annotations

import triton
import triton.language as tl


@triton.jit
def project_bins(geo_ptr, bins_ptr, b, p, d_offs, D, W_img, min_depth, lo, u_hi, v_hi):
    """Context-image coordinates and validity of the bins ``d_offs`` of target pixel ``p``.

    Args (device values):
        geo_ptr: (B, 30) fp32 geometry rows; bins_ptr: (B, D) fp32 depth bins in metres.
        b, p: sample and row-major pixel index (``u = p % w``, ``v = p // w``).
        d_offs: (BLOCK_D,) bin indices; entries outside ``[0, D)`` come back invalid.
        min_depth, lo, u_hi, v_hi: fp32 scalars ``1e-3``, ``−tol``, ``w − 1 + tol``, ``h − 1 + tol``.

    Returns:
        u', v': (BLOCK_D,) fp32 continuous pixel coordinates (finite); valid: (BLOCK_D,) bool.
    """
    g = geo_ptr + b * 30
    u = (p % W_img).to(tl.float32)
    v = (p // W_img).to(tl.float32)
    ray_x = tl.load(g + 0) * u + tl.load(g + 1) * v + tl.load(g + 2)
    ray_y = tl.load(g + 3) * u + tl.load(g + 4) * v + tl.load(g + 5)
    ray_z = tl.load(g + 6) * u + tl.load(g + 7) * v + tl.load(g + 8)
    d_mask = (d_offs >= 0) & (d_offs < D)
    depth = tl.load(bins_ptr + b * D + d_offs, mask=d_mask, other=1.0)
    px = ray_x * depth
    py = ray_y * depth
    pz = ray_z * depth
    cx = tl.load(g + 9) * px + tl.load(g + 10) * py + tl.load(g + 11) * pz + tl.load(g + 12)
    cy = tl.load(g + 13) * px + tl.load(g + 14) * py + tl.load(g + 15) * pz + tl.load(g + 16)
    cz = tl.load(g + 17) * px + tl.load(g + 18) * py + tl.load(g + 19) * pz + tl.load(g + 20)
    fx = tl.load(g + 21) * cx + tl.load(g + 22) * cy + tl.load(g + 23) * cz
    fy = tl.load(g + 24) * cx + tl.load(g + 25) * cy + tl.load(g + 26) * cz
    fz = tl.load(g + 27) * cx + tl.load(g + 28) * cy + tl.load(g + 29) * cz
    z_safe = tl.maximum(fz, min_depth)
    u_ctx = tl.math.div_rn(fx, z_safe)
    v_ctx = tl.math.div_rn(fy, z_safe)
    valid = d_mask & (fz > min_depth) & (u_ctx >= lo) & (u_ctx <= u_hi) & (v_ctx >= lo) & (v_ctx <= v_hi)
    return u_ctx, v_ctx, valid


@triton.jit
def bilinear_taps(u_ctx, v_ctx, valid, H_img, W_img, C):
    """The four bilinear taps of each candidate: offsets, weights and in-image masks.

    Corner ``(x0, y0) = ⌊(u', v')⌋`` and grid_sample's weights ``(x0 + 1 − u', u' − x0)``
    (``align_corners=False``, zero padding). Invalid candidates are moved to ``(0, 0)`` (their
    taps are masked by ``valid``), which keeps the float → int conversion in range for far-away
    projections.

    Returns:
        row00: (BLOCK_D, 1) int64 element offset of tap ``(x0, y0)`` in a (h, w, C) map; the
            other taps are ``+ C`` (x0 + 1), ``+ w·C`` (y0 + 1), ``+ (w + 1)·C``;
        w00, w01, w10, w11: (BLOCK_D,) fp32 weights of taps (x0, y0), (x0+1, y0), (x0, y0+1),
            (x0+1, y0+1); m00 … m11: (BLOCK_D,) bool, the tap is inside the map and valid.
    """
    u_ctx = tl.where(valid, u_ctx, 0.0)
    v_ctx = tl.where(valid, v_ctx, 0.0)
    x0f = tl.floor(u_ctx)
    y0f = tl.floor(v_ctx)
    wx0 = (x0f + 1.0) - u_ctx
    wx1 = u_ctx - x0f
    wy0 = (y0f + 1.0) - v_ctx
    wy1 = v_ctx - y0f
    x0 = x0f.to(tl.int32)
    y0 = y0f.to(tl.int32)
    in_x0 = (x0 >= 0) & (x0 < W_img)
    in_x1 = (x0 + 1 >= 0) & (x0 + 1 < W_img)
    in_y0 = valid & (y0 >= 0) & (y0 < H_img)
    in_y1 = valid & (y0 + 1 >= 0) & (y0 + 1 < H_img)
    row00 = (y0 * W_img + x0).to(tl.int64)[:, None] * C
    return (
        row00, wy0 * wx0, wy0 * wx1, wy1 * wx0, wy1 * wx1,
        in_y0 & in_x0, in_y0 & in_x1, in_y1 & in_x0, in_y1 & in_x1,
    )  # fmt: skip


@triton.jit
def gather_bilinear(ctx_ptr, b, u_ctx, v_ctx, valid, c_offs, c_mask, C, H_img, W_img):
    """Bilinear samples of the channels-last context map at ``(u', v')`` (:func:`bilinear_taps`).

    Args:
        ctx_ptr: (B, h, w, C) contiguous context map (fp32 or bf16).

    Returns:
        X: (BLOCK_D, BLOCK_C) fp32 samples, 0 at invalid rows and padded channels.
    """
    row00, w00, w01, w10, w11, m00, m01, m10, m11 = bilinear_taps(u_ctx, v_ctx, valid, H_img, W_img, C)
    base = ctx_ptr + b.to(tl.int64) * H_img * W_img * C + c_offs[None, :] + row00
    cm = c_mask[None, :]
    down = W_img * C
    x = w00[:, None] * tl.load(base, mask=m00[:, None] & cm, other=0.0).to(tl.float32)
    x += w01[:, None] * tl.load(base + C, mask=m01[:, None] & cm, other=0.0).to(tl.float32)
    x += w10[:, None] * tl.load(base + down, mask=m10[:, None] & cm, other=0.0).to(tl.float32)
    x += w11[:, None] * tl.load(base + down + C, mask=m11[:, None] & cm, other=0.0).to(tl.float32)
    return x


@triton.jit
def _scatter_taps(
    dctx_ptr, b, row00, g00, g01, g10, g11, m00, m01, m10, m11, c_offs, c_mask, C, H_img, W_img
):
    """``dctx[tap] += g_tap`` for the four taps, relaxed atomics (fp32, or int64 for the fixed-point
    buffer; nothing reads the buffer before the kernel ends, so no ordering is needed; the
    default ``acq_rel`` fences each one)."""
    base = dctx_ptr + b.to(tl.int64) * H_img * W_img * C + c_offs[None, :] + row00
    cm = c_mask[None, :]
    down = W_img * C
    tl.atomic_add(base, g00, mask=m00[:, None] & cm, sem="relaxed")
    tl.atomic_add(base + C, g01, mask=m01[:, None] & cm, sem="relaxed")
    tl.atomic_add(base + down, g10, mask=m10[:, None] & cm, sem="relaxed")
    tl.atomic_add(base + down + C, g11, mask=m11[:, None] & cm, sem="relaxed")


@triton.jit
def scatter_bilinear(dctx_ptr, b, u_ctx, v_ctx, valid, grad, c_offs, c_mask, C, H_img, W_img):
    """Adjoint of :func:`gather_bilinear`: ``dctx[tap] += weight · grad`` with fp32 atomics.

    Args:
        dctx_ptr: (B, h, w, C) contiguous fp32 accumulation buffer.
        grad: (BLOCK_D, BLOCK_C) fp32 gradient of the samples (0 at invalid rows).
    """
    row00, w00, w01, w10, w11, m00, m01, m10, m11 = bilinear_taps(u_ctx, v_ctx, valid, H_img, W_img, C)
    _scatter_taps(
        dctx_ptr, b, row00, w00[:, None] * grad, w01[:, None] * grad, w10[:, None] * grad, w11[:, None] * grad,
        m00, m01, m10, m11, c_offs, c_mask, C, H_img, W_img,
    )  # fmt: skip


@triton.jit
def scatter_bilinear_fixed(dctx_ptr, b, u_ctx, v_ctx, valid, grad, scale, c_offs, c_mask, C, H_img, W_img):
    """:func:`scatter_bilinear` into an int64 fixed-point buffer: ``dctx[tap] += round(weight ·
    grad · scale)`` with integer atomics, whose sum does not depend on their order (bitwise
    reproducible). ``scale`` is a power of two (fp32), chosen by the host so no sum overflows;
    each term keeps fp32's relative precision, the sum is exact.

    Args:
        dctx_ptr: (B, h, w, C) contiguous int64 accumulation buffer.
        grad: (BLOCK_D, BLOCK_C) fp32 gradient of the samples (0 at invalid rows).
    """
    row00, w00, w01, w10, w11, m00, m01, m10, m11 = bilinear_taps(u_ctx, v_ctx, valid, H_img, W_img, C)
    g = grad * scale
    _scatter_taps(
        dctx_ptr, b, row00, tl.floor(w00[:, None] * g + 0.5).to(tl.int64), tl.floor(w01[:, None] * g + 0.5).to(tl.int64),
        tl.floor(w10[:, None] * g + 0.5).to(tl.int64), tl.floor(w11[:, None] * g + 0.5).to(tl.int64),
        m00, m01, m10, m11, c_offs, c_mask, C, H_img, W_img,
    )  # fmt: skip


@triton.jit
def load_volume(x_ptr, valid_ptr, b, p, d_offs, D, c_offs, c_mask, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d):
    """One tile of a given candidate volume (any strides), read directly.

    Args:
        x_ptr: (B, P, D, C) candidates; valid_ptr: (B, P, D) validity as uint8.

    Returns:
        X: (BLOCK_D, BLOCK_C) fp32, 0 at invalid rows; valid: (BLOCK_D,) bool.
    """
    d_mask = d_offs < D
    b64 = b.to(tl.int64)
    p64 = p.to(tl.int64)
    d64 = d_offs.to(tl.int64)
    flag = tl.load(valid_ptr + b64 * sv_b + p64 * sv_p + d64 * sv_d, mask=d_mask, other=0)
    valid = d_mask & (flag != 0)
    offs = b64 * sx_b + p64 * sx_p + d64[:, None] * sx_d + c_offs[None, :].to(tl.int64) * sx_c
    x = tl.load(x_ptr + offs, mask=valid[:, None] & c_mask[None, :], other=0.0)
    return x.to(tl.float32), valid


@triton.jit
def layer_norm_rows(x, c_mask, C, eps):
    """Per-row LayerNorm statistics over the ``C`` real channels.

    Returns:
        x_hat: (BLOCK_D, BLOCK_C) fp32 ``(X − μ) / sqrt(var + eps)``, 0 at padded channels;
        rstd: (BLOCK_D,) fp32 ``1 / sqrt(var + eps)``.
    """
    mean = tl.sum(x, axis=1) / C
    centred = tl.where(c_mask[None, :], x - mean[:, None], 0.0)
    var = tl.sum(centred * centred, axis=1) / C
    rstd = 1.0 / tl.sqrt(var + eps)
    return centred * rstd[:, None], rstd


@triton.jit
def load_candidates(
    ctx_ptr, geo_ptr, bins_ptr, x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,
    b, p, d_offs, D, c_offs, c_mask, C, H_img, W_img, min_depth, lo, u_hi, v_hi, SOURCE: tl.constexpr,
):  # fmt: skip
    """One candidate tile from either source (``SOURCE``: sampled; else: a given volume).

    Returns:
        X: (BLOCK_D, BLOCK_C) fp32, 0 at invalid rows; valid: (BLOCK_D,) bool;
        u', v': (BLOCK_D,) fp32 context coordinates for the backward scatter (0 for a volume).
    """
    if SOURCE:
        u_ctx, v_ctx, valid = project_bins(
            geo_ptr, bins_ptr, b, p, d_offs, D, W_img, min_depth, lo, u_hi, v_hi
        )
        x = gather_bilinear(ctx_ptr, b, u_ctx, v_ctx, valid, c_offs, c_mask, C, H_img, W_img)
    else:
        x, valid = load_volume(
            x_ptr, valid_ptr, b, p, d_offs, D, c_offs, c_mask, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d
        )
        u_ctx = tl.zeros([d_offs.shape[0]], tl.float32)
        v_ctx = u_ctx
    return x, valid, u_ctx, v_ctx


@triton.jit
def _segmented_add(f1, a1, b1, c1, d1, f2, a2, b2, c2, d2):
    """Combine of a segmented inclusive sum: a set flag ``f2`` starts a new segment at the right."""
    return (
        f1 | f2,
        tl.where(f2, a2, a1 + a2),
        tl.where(f2, b2, b1 + b2),
        tl.where(f2, c2, c1 + c2),
        tl.where(f2, d2, d1 + d2),
    )


@triton.jit
def scatter_bilinear_merged(
    dctx_ptr, geo_ptr, bins_ptr, b, p, d_offs, D, u_ctx, v_ctx, valid, grad, c_offs, c_mask, C, H_img, W_img,
    min_depth, lo, u_hi, v_hi,
):  # fmt: skip
    """:func:`scatter_bilinear` with the atomics of consecutive bins on one corner merged.

    Consecutive bins of a pixel walk along its epipolar line, and far bins (SID spacing) often
    share the bilinear corner ``(x0, y0)``: their four tap contributions go to the same four
    addresses. A segmented inclusive sum over the tile's rows (a segment = a run of valid rows
    with one corner) adds them in registers; only the last row of a run issues the atomics.
    The corners of the neighbouring bins ``d ± 1`` are recomputed by :func:`project_bins`
    (cheap next to the gathers), so runs are found without moving data between rows; a row
    whose corner equals its neighbour's but is invalid, or sits at a tile edge, starts or ends
    a run by itself. Summation order differs from :func:`scatter_bilinear` (fp32 rounding only).

    Args:
        as :func:`scatter_bilinear`, plus the projection arguments of :func:`project_bins`
        for the tile's bins ``d_offs`` of pixel ``p``.
    """
    BLOCK_D: tl.constexpr = d_offs.shape[0]
    u_prev, v_prev, valid_prev = project_bins(
        geo_ptr, bins_ptr, b, p, d_offs - 1, D, W_img, min_depth, lo, u_hi, v_hi
    )
    u_next, v_next, valid_next = project_bins(
        geo_ptr, bins_ptr, b, p, d_offs + 1, D, W_img, min_depth, lo, u_hi, v_hi
    )
    corner = tl.floor(tl.where(valid, v_ctx, 0.0)) * W_img + tl.floor(tl.where(valid, u_ctx, 0.0))
    prev = tl.floor(tl.where(valid_prev, v_prev, 0.0)) * W_img + tl.floor(tl.where(valid_prev, u_prev, 0.0))
    nxt = tl.floor(tl.where(valid_next, v_next, 0.0)) * W_img + tl.floor(tl.where(valid_next, u_next, 0.0))
    row = tl.arange(0, BLOCK_D)
    start = ~(valid & valid_prev & (corner == prev)) | (row == 0)
    end = ~(valid & valid_next & (corner == nxt)) | (row == BLOCK_D - 1)

    row00, w00, w01, w10, w11, m00, m01, m10, m11 = bilinear_taps(u_ctx, v_ctx, valid, H_img, W_img, C)
    flags = tl.broadcast_to(start[:, None], grad.shape)
    _, g00, g01, g10, g11 = tl.associative_scan(
        (flags, w00[:, None] * grad, w01[:, None] * grad, w10[:, None] * grad, w11[:, None] * grad),
        0, _segmented_add,
    )  # fmt: skip
    last = end  # only the last row of a run writes; its masks are the run's (one corner)
    _scatter_taps(
        dctx_ptr, b, row00, g00, g01, g10, g11, m00 & last, m01 & last, m10 & last, m11 & last,
        c_offs, c_mask, C, H_img, W_img,
    )  # fmt: skip

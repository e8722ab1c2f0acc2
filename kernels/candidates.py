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
def gather_bilinear(ctx_ptr, b, u_ctx, v_ctx, valid, c_offs, c_mask, C, H_img, W_img):
    """Bilinear samples of the channels-last context map at ``(u', v')``, zero padding.

    Corner ``(x0, y0) = ⌊(u', v')⌋`` and grid_sample's weights ``(x0 + 1 − u', u' − x0)``.
    Invalid candidates are moved to ``(0, 0)`` (their taps are masked by ``valid``), which keeps
    the float → int conversion in range for far-away projections. The four taps are written
    out (no helper call per tap: each device-function call is costly in the interpreter).

    Args:
        ctx_ptr: (B, h, w, C) contiguous context map (fp32 or bf16).

    Returns:
        X: (BLOCK_D, BLOCK_C) fp32 samples, 0 at invalid rows and padded channels.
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
    x1 = x0 + 1
    y1 = y0 + 1
    in_x0 = (x0 >= 0) & (x0 < W_img)
    in_x1 = (x1 >= 0) & (x1 < W_img)
    in_y0 = valid & (y0 >= 0) & (y0 < H_img)
    in_y1 = valid & (y1 >= 0) & (y1 < H_img)
    base = ctx_ptr + b.to(tl.int64) * H_img * W_img * C + c_offs[None, :]
    row00 = (y0 * W_img + x0).to(tl.int64)[:, None] * C
    cm = c_mask[None, :]
    x = (wy0 * wx0)[:, None] * tl.load(base + row00, mask=(in_y0 & in_x0)[:, None] & cm, other=0.0).to(
        tl.float32
    )
    x += (wy0 * wx1)[:, None] * tl.load(base + row00 + C, mask=(in_y0 & in_x1)[:, None] & cm, other=0.0).to(
        tl.float32
    )
    row10 = row00 + W_img * C
    x += (wy1 * wx0)[:, None] * tl.load(base + row10, mask=(in_y1 & in_x0)[:, None] & cm, other=0.0).to(
        tl.float32
    )
    x += (wy1 * wx1)[:, None] * tl.load(base + row10 + C, mask=(in_y1 & in_x1)[:, None] & cm, other=0.0).to(
        tl.float32
    )
    return x


@triton.jit
def scatter_bilinear(dctx_ptr, b, u_ctx, v_ctx, valid, grad, c_offs, c_mask, C, H_img, W_img):
    """Adjoint of :func:`gather_bilinear`: ``dctx[tap] += weight · grad`` with fp32 atomics.

    The atomics are ``relaxed``: nothing reads the buffer before the kernel ends, so no
    ordering is needed (the default ``acq_rel`` would fence every one of them).

    Args:
        dctx_ptr: (B, h, w, C) contiguous fp32 accumulation buffer.
        grad: (BLOCK_D, BLOCK_C) fp32 gradient of the samples (0 at invalid rows).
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
    x1 = x0 + 1
    y1 = y0 + 1
    in_x0 = (x0 >= 0) & (x0 < W_img)
    in_x1 = (x1 >= 0) & (x1 < W_img)
    in_y0 = valid & (y0 >= 0) & (y0 < H_img)
    in_y1 = valid & (y1 >= 0) & (y1 < H_img)
    base = dctx_ptr + b.to(tl.int64) * H_img * W_img * C + c_offs[None, :]
    row00 = (y0 * W_img + x0).to(tl.int64)[:, None] * C
    row10 = row00 + W_img * C
    cm = c_mask[None, :]
    tl.atomic_add(
        base + row00, (wy0 * wx0)[:, None] * grad, mask=(in_y0 & in_x0)[:, None] & cm, sem="relaxed"
    )
    tl.atomic_add(
        base + row00 + C, (wy0 * wx1)[:, None] * grad, mask=(in_y0 & in_x1)[:, None] & cm, sem="relaxed"
    )
    tl.atomic_add(
        base + row10, (wy1 * wx0)[:, None] * grad, mask=(in_y1 & in_x0)[:, None] & cm, sem="relaxed"
    )
    tl.atomic_add(
        base + row10 + C, (wy1 * wx1)[:, None] * grad, mask=(in_y1 & in_x1)[:, None] & cm, sem="relaxed"
    )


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

    u_ctx = tl.where(valid, u_ctx, 0.0)
    v_ctx = tl.where(valid, v_ctx, 0.0)
    x0f = tl.floor(u_ctx)
    y0f = tl.floor(v_ctx)
    wx0 = (x0f + 1.0) - u_ctx
    wx1 = u_ctx - x0f
    wy0 = (y0f + 1.0) - v_ctx
    wy1 = v_ctx - y0f
    flags = tl.broadcast_to(start[:, None], grad.shape)
    _, g00, g01, g10, g11 = tl.associative_scan(
        (flags, (wy0 * wx0)[:, None] * grad, (wy0 * wx1)[:, None] * grad, (wy1 * wx0)[:, None] * grad,
         (wy1 * wx1)[:, None] * grad),
        0, _segmented_add,
    )  # fmt: skip
    x0 = x0f.to(tl.int32)
    y0 = y0f.to(tl.int32)
    x1 = x0 + 1
    y1 = y0 + 1
    last = valid & end
    in_x0 = (x0 >= 0) & (x0 < W_img)
    in_x1 = (x1 >= 0) & (x1 < W_img)
    in_y0 = last & (y0 >= 0) & (y0 < H_img)
    in_y1 = last & (y1 >= 0) & (y1 < H_img)
    base = dctx_ptr + b.to(tl.int64) * H_img * W_img * C + c_offs[None, :]
    row00 = (y0 * W_img + x0).to(tl.int64)[:, None] * C
    row10 = row00 + W_img * C
    cm = c_mask[None, :]
    tl.atomic_add(base + row00, g00, mask=(in_y0 & in_x0)[:, None] & cm, sem="relaxed")
    tl.atomic_add(base + row00 + C, g01, mask=(in_y0 & in_x1)[:, None] & cm, sem="relaxed")
    tl.atomic_add(base + row10, g10, mask=(in_y1 & in_x0)[:, None] & cm, sem="relaxed")
    tl.atomic_add(base + row10 + C, g11, mask=(in_y1 & in_x1)[:, None] & cm, sem="relaxed")

"""Triton helpers that produce one tile of epipolar candidates (paper §3.2).

Shared by the forward and the backward kernel of :mod:`depthformer.kernels.attention_fwd` and
:mod:`depthformer.kernels.attention_bwd`. A *tile* is ``BLOCK_D`` depth bins ``d_offs`` of one
target pixel ``p`` of batch ``b``, over all ``BLOCK_C`` (padded) channels.

A source's geometry is done once per launch, by :func:`epipolar_taps_kernel`: every
candidate's projection and bilinear taps go into a *tap table* (a clamped corner and
four weights, 20 bytes per candidate). The attention kernels read a tile's rows of it. Inside
them a (BLOCK_D,) row value lives in every thread that holds a channel of the tile, so the
projection computed there was repeated by each of those threads, and a second time in the
layout of the products (the bf16 forward's loop body: about 3100 SASS instructions per tile).

References (the PyTorch specification these helpers reproduce, fp32):

* :func:`project_bins` ↔ :func:`depthformer.ops.reference.epipolar_coordinates`
  (``backproject`` → ``transform_points`` → ``project`` → ``in_view_mask``), evaluated in the
  same order: ``ray = K⁻¹ [u, v, 1]ᵀ``, ``X = ray · d``, ``X' = R X + t``, ``x' = K X'``,
  ``(u', v') = x'[:2] / max(x'[2], 1e-3)`` with a correctly rounded division; validity
  ``lo ≤ u' ≤ u_hi``, ``lo ≤ v' ≤ v_hi``, ``x'[2] > 1e-3`` with the bounds widened by
  ``VALIDITY_TOLERANCE_PX`` on the host.
* :func:`corner_taps` and :func:`gather_bilinear` ↔ ``F.grid_sample(..., mode="bilinear",
  padding_mode="zeros", align_corners=False)`` at those coordinates (four integer
  neighbours, zero outside).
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
def corner_taps(u_ctx, v_ctx, valid, H_img, W_img):
    """The bilinear taps of each candidate as one clamped corner and four weights.

    grid_sample's corner is ``(x0, y0) = ⌊(u', v')⌋`` with weights ``(x0 + 1 − u', u' − x0)``
    per axis (``align_corners=False``, zero padding: a tap outside the map weighs 0). Here the
    corner is clamped into ``[0, w − 2] × [0, h − 2]`` (maps of at least 2×2), so all four taps
    of every candidate lie inside the map and need no per-tap mask; a tap the clamp moved off
    its pixel takes its weight along (it is the other tap of that axis), one outside the map
    weighs 0. Invalid candidates get the corner ``−1`` and zero weights.

    Returns:
        corner: (BLOCK_D,) int32 pixel index ``y0·w + x0`` of tap ``(x0, y0)``, ``−1`` where
            invalid; the other taps are ``+ 1`` (x0 + 1), ``+ w`` (y0 + 1), ``+ w + 1``. The
            kernels multiply it by ``C`` themselves: a ``C`` divisible by 16 then tells the
            compiler that a tap's channels are aligned, so it vectorises their loads and atomics;
        w00, w01, w10, w11: (BLOCK_D,) fp32 weights of taps (x0, y0), (x0+1, y0), (x0, y0+1),
            (x0+1, y0+1).
    """
    u_ctx = tl.where(valid, u_ctx, 0.0)  # keeps the float → int conversion in range
    v_ctx = tl.where(valid, v_ctx, 0.0)
    x0f = tl.floor(u_ctx)
    y0f = tl.floor(v_ctx)
    x0 = x0f.to(tl.int32)
    y0 = y0f.to(tl.int32)
    # grid_sample's weights, 0 for a tap outside the map (a0: column x0, a1: column x0 + 1).
    a0 = tl.where((x0 >= 0) & (x0 < W_img), (x0f + 1.0) - u_ctx, 0.0)
    a1 = tl.where((x0 + 1 >= 0) & (x0 + 1 < W_img), u_ctx - x0f, 0.0)
    b0 = tl.where(valid & (y0 >= 0) & (y0 < H_img), (y0f + 1.0) - v_ctx, 0.0)
    b1 = tl.where(valid & (y0 + 1 >= 0) & (y0 + 1 < H_img), v_ctx - y0f, 0.0)
    xc = tl.minimum(tl.maximum(x0, 0), W_img - 2)  # x0 − 1, x0 or x0 + 1
    yc = tl.minimum(tl.maximum(y0, 0), H_img - 2)
    e0 = tl.where(xc == x0, a0, tl.where(xc == x0 + 1, a1, 0.0))  # column xc
    e1 = tl.where(xc == x0, a1, tl.where(xc + 1 == x0, a0, 0.0))  # column xc + 1
    f0 = tl.where(yc == y0, b0, tl.where(yc == y0 + 1, b1, 0.0))
    f1 = tl.where(yc == y0, b1, tl.where(yc + 1 == y0, b0, 0.0))
    corner = tl.where(valid, yc * W_img + xc, -1)
    return corner, f0 * e0, f0 * e1, f1 * e0, f1 * e1


@triton.jit
def epipolar_taps_kernel(
    geo_ptr, bins_ptr, corner_ptr, weights_ptr, P, D, H_img, W_img, min_depth, lo, u_hi, v_hi,
    BLOCK: tl.constexpr,
):  # fmt: skip
    """The tap table of a source: every candidate's projection (:func:`project_bins`) and
    bilinear taps (:func:`corner_taps`), computed once per launch of the attention kernels.

    Outputs: ``corner`` (B, P, D) int32 pixel indices and ``weights`` (B, P, 4, D) fp32 (the four tap
    weights of a pixel, each a contiguous run of D). That is 20 bytes per candidate, no
    ``P·D·C`` tensor; the attention kernels read a pixel's row of it instead of recomputing
    the projection in every thread that holds a channel of the tile.

    Programs: ``grid = (⌈P·D / BLOCK⌉, B)``, ``BLOCK`` consecutive (pixel, bin) pairs each.
    """
    b = tl.program_id(1)
    idx = tl.program_id(0) * BLOCK + tl.arange(0, BLOCK)
    inside = idx < P * D
    p = idx // D
    d = tl.where(inside, idx % D, -1)  # project_bins marks d < 0 invalid
    u_ctx, v_ctx, valid = project_bins(geo_ptr, bins_ptr, b, p, d, D, W_img, min_depth, lo, u_hi, v_hi)
    corner, w00, w01, w10, w11 = corner_taps(u_ctx, v_ctx, valid, H_img, W_img)
    b64 = b.to(tl.int64)
    tl.store(corner_ptr + b64 * P * D + idx, corner, mask=inside)
    w_offs = b64 * P * 4 * D + p.to(tl.int64) * 4 * D + d
    tl.store(weights_ptr + w_offs, w00, mask=inside)
    tl.store(weights_ptr + w_offs + D, w01, mask=inside)
    tl.store(weights_ptr + w_offs + 2 * D, w10, mask=inside)
    tl.store(weights_ptr + w_offs + 3 * D, w11, mask=inside)


@triton.jit
def load_taps(corner_ptr, weights_ptr, row, d_offs, D):
    """A tile's rows of the tap table (:func:`epipolar_taps_kernel`) of pixel ``row = b·P + p``.

    Returns:
        corner: (BLOCK_D,) int32 pixel index, ``−1`` where invalid or ``d ∉ [0, D)``; w00 … w11:
        (BLOCK_D,) fp32 weights, 0 there.
    """
    d_mask = (d_offs >= 0) & (d_offs < D)
    corner = tl.load(corner_ptr + row * D + d_offs, mask=d_mask, other=-1)
    w = weights_ptr + row * 4 * D + d_offs
    w00 = tl.load(w, mask=d_mask, other=0.0)
    w01 = tl.load(w + D, mask=d_mask, other=0.0)
    w10 = tl.load(w + 2 * D, mask=d_mask, other=0.0)
    w11 = tl.load(w + 3 * D, mask=d_mask, other=0.0)
    return corner, w00, w01, w10, w11


@triton.jit
def gather_bilinear(ctx_ptr, b, corner, w00, w01, w10, w11, c_offs, c_mask, C, H_img, W_img):
    """Bilinear samples of the channels-last context map at the taps of :func:`load_taps`.

    Args:
        ctx_ptr: (B, h, w, C) contiguous context map (fp32 or bf16).

    Returns:
        X: (BLOCK_D, BLOCK_C) fp32 samples, 0 at invalid rows and padded channels.
    """
    base = ctx_ptr + b.to(tl.int64) * H_img * W_img * C + (tl.maximum(corner, 0) * C)[:, None] + c_offs[None, :]
    m = (corner >= 0)[:, None] & c_mask[None, :]
    down = W_img * C
    x = w00[:, None] * tl.load(base, mask=m, other=0.0).to(tl.float32)
    x += w01[:, None] * tl.load(base + C, mask=m, other=0.0).to(tl.float32)
    x += w10[:, None] * tl.load(base + down, mask=m, other=0.0).to(tl.float32)
    x += w11[:, None] * tl.load(base + down + C, mask=m, other=0.0).to(tl.float32)
    return x


@triton.jit
def _scatter_taps(dctx_ptr, b, corner, g00, g01, g10, g11, keep, c_offs, c_mask, C, H_img, W_img):
    """``dctx[tap] += g_tap`` for the four taps of the rows ``keep``, relaxed atomics (fp32, or
    int64 for the fixed-point buffer; nothing reads the buffer before the kernel ends, so no
    ordering is needed; the default ``acq_rel`` fences each one)."""
    base = dctx_ptr + b.to(tl.int64) * H_img * W_img * C + (tl.maximum(corner, 0) * C)[:, None] + c_offs[None, :]
    m = (keep & (corner >= 0))[:, None] & c_mask[None, :]
    down = W_img * C
    tl.atomic_add(base, g00, mask=m, sem="relaxed")
    tl.atomic_add(base + C, g01, mask=m, sem="relaxed")
    tl.atomic_add(base + down, g10, mask=m, sem="relaxed")
    tl.atomic_add(base + down + C, g11, mask=m, sem="relaxed")


@triton.jit
def scatter_bilinear(dctx_ptr, b, corner, w00, w01, w10, w11, grad, c_offs, c_mask, C, H_img, W_img):
    """Adjoint of :func:`gather_bilinear`: ``dctx[tap] += weight · grad`` with fp32 atomics.

    Args:
        dctx_ptr: (B, h, w, C) contiguous fp32 accumulation buffer.
        grad: (BLOCK_D, BLOCK_C) fp32 gradient of the samples (0 at invalid rows).
    """
    _scatter_taps(
        dctx_ptr, b, corner, w00[:, None] * grad, w01[:, None] * grad, w10[:, None] * grad, w11[:, None] * grad,
        corner >= 0, c_offs, c_mask, C, H_img, W_img,
    )  # fmt: skip


@triton.jit
def scatter_bilinear_fixed(dctx_ptr, b, corner, w00, w01, w10, w11, grad, scale, c_offs, c_mask, C, H_img, W_img):
    """:func:`scatter_bilinear` into an int64 fixed-point buffer: ``dctx[tap] += round(weight ·
    grad · scale)`` with integer atomics, whose sum does not depend on their order (bitwise
    reproducible). ``scale`` is a power of two (fp32), chosen by the host so no sum overflows;
    each term keeps fp32's relative precision, the sum is exact.

    Args:
        dctx_ptr: (B, h, w, C) contiguous int64 accumulation buffer.
        grad: (BLOCK_D, BLOCK_C) fp32 gradient of the samples (0 at invalid rows).
    """
    g = grad * scale
    _scatter_taps(
        dctx_ptr, b, corner, tl.floor(w00[:, None] * g + 0.5).to(tl.int64), tl.floor(w01[:, None] * g + 0.5).to(tl.int64),
        tl.floor(w10[:, None] * g + 0.5).to(tl.int64), tl.floor(w11[:, None] * g + 0.5).to(tl.int64),
        corner >= 0, c_offs, c_mask, C, H_img, W_img,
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
def first_taps(
    corner_ptr, weights_ptr, row, D, BLOCK_D: tl.constexpr, SOURCE: tl.constexpr, PREFETCH: tl.constexpr
):  # fmt: skip
    """The tap-table rows of a pixel's first tile (``SOURCE`` and ``PREFETCH``), or placeholders:
    the ``taps`` that :func:`load_candidates` takes and returns one tile ahead."""
    if SOURCE and PREFETCH:
        taps = load_taps(corner_ptr, weights_ptr, row, tl.arange(0, BLOCK_D), D)
    else:
        zero = tl.zeros([BLOCK_D], tl.float32)
        taps = tl.full([BLOCK_D], -1, tl.int32), zero, zero, zero, zero
    return taps


@triton.jit
def load_candidates(
    ctx_ptr, corner_ptr, weights_ptr, x_ptr, valid_ptr, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d,
    b, p, row, d_offs, D, c_offs, c_mask, C, H_img, W_img, taps, SOURCE: tl.constexpr, PREFETCH: tl.constexpr,
):  # fmt: skip
    """One candidate tile from either source (``SOURCE``: sampled at the taps of the tap
    table; else: a given volume).

    The tile's rows of the tap table are read here, just before its gathers (a second memory
    round trip before each tile's), or with ``PREFETCH`` one tile ahead: ``taps`` are then this
    tile's rows (:func:`first_taps`, then this function's last return value), and the next
    tile's are requested before this tile's gathers, so their latency hides behind this tile's
    work, for about 40 more registers a thread (offline, ``kernel_resources.py``).

    Returns:
        X: (BLOCK_D, BLOCK_C) fp32, 0 at invalid rows; valid: (BLOCK_D,) bool; the tile's taps
        ``corner, w00, w01, w10, w11`` for the backward scatter (``−1`` and 0 for a volume);
        the next tile's ``taps`` (with ``PREFETCH``; else those given).
    """
    corner, w00, w01, w10, w11 = taps
    if SOURCE:
        if PREFETCH:
            taps = load_taps(corner_ptr, weights_ptr, row, d_offs + d_offs.shape[0], D)
        else:
            corner, w00, w01, w10, w11 = load_taps(corner_ptr, weights_ptr, row, d_offs, D)
        x = gather_bilinear(ctx_ptr, b, corner, w00, w01, w10, w11, c_offs, c_mask, C, H_img, W_img)
        valid = corner >= 0
    else:
        x, valid = load_volume(
            x_ptr, valid_ptr, b, p, d_offs, D, c_offs, c_mask, sx_b, sx_p, sx_d, sx_c, sv_b, sv_p, sv_d
        )
    return x, valid, corner, w00, w01, w10, w11, taps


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
    dctx_ptr, corner_ptr, b, row, d_offs, D, corner, w00, w01, w10, w11, grad, c_offs, c_mask, C, H_img, W_img,
):  # fmt: skip
    """:func:`scatter_bilinear` with the atomics of consecutive bins on one corner merged.

    Consecutive bins of a pixel walk along its epipolar line, and far bins (SID spacing) often
    share the bilinear corner: their four tap contributions go to the same four addresses. A
    segmented inclusive sum over the tile's rows (a segment = a run of valid rows with one
    corner) adds them in registers; only the last row of a run issues the atomics. The corners
    of the neighbouring bins ``d ± 1`` are read from the tap table, so runs are found without
    moving data between rows; a row at a tile edge starts or ends a run by itself (an invalid
    row's corner is ``−1`` and matches no valid one). Summation order differs from
    :func:`scatter_bilinear` (fp32 rounding only).

    Args:
        as :func:`scatter_bilinear`, plus the tap table's ``corner_ptr`` and the tile's pixel
        ``row`` and bins ``d_offs``.
    """
    BLOCK_D: tl.constexpr = d_offs.shape[0]
    prev = tl.load(corner_ptr + row * D + d_offs - 1, mask=(d_offs >= 1) & (d_offs <= D), other=-1)
    nxt = tl.load(corner_ptr + row * D + d_offs + 1, mask=d_offs + 1 < D, other=-1)
    valid = corner >= 0
    r = tl.arange(0, BLOCK_D)
    start = ~(valid & (corner == prev)) | (r == 0)
    end = ~(valid & (corner == nxt)) | (r == BLOCK_D - 1)
    flags = tl.broadcast_to(start[:, None], grad.shape)
    _, g00, g01, g10, g11 = tl.associative_scan(
        (flags, w00[:, None] * grad, w01[:, None] * grad, w10[:, None] * grad, w11[:, None] * grad),
        0, _segmented_add,
    )  # fmt: skip
    # Only the last row of a run writes; its corner is the run's.
    _scatter_taps(dctx_ptr, b, corner, g00, g01, g10, g11, end, c_offs, c_mask, C, H_img, W_img)

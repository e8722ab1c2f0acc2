"""Host launchers of the fused epipolar attention kernels (docs/design.md: backends).

These allocate the outputs, pick the tile sizes and launch
:func:`~depthformer.kernels.attention_fwd.epipolar_attention_fwd_kernel` and
:func:`~depthformer.kernels.attention_bwd.epipolar_attention_bwd_kernel`. They take already
prepared operands (channels-last context, fp32 geometry rows, effective queries); the
``torch.library`` ops of :mod:`depthformer.ops.triton_backend` prepare those and differentiate
the dense parts. Nothing here allocates a tensor with ``P·D·C`` elements, except the gradient
of a given ``CandidateVolume`` (the size of that input).

Shapes: ``B`` samples, ``P = h·w`` target pixels, ``D`` bins, ``C`` channels, ``H`` heads.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from depthformer.kernels.attention_bwd import (
    SCATTER_FIXED,
    SCATTER_FLOAT,
    SCATTER_MAX,
    epipolar_attention_bwd_kernel,
)
from depthformer.kernels.attention_fwd import epipolar_attention_fwd_kernel
from depthformer.kernels.candidates import epipolar_taps_kernel

MAX_CHANNELS = 512  # register tiles (BLOCK_D, C) and (H, C) per program
MAX_BINS = 512  # the forward kernel keeps the per-head logits of all bins in registers
MIN_DOT = 16  # tl.dot needs every dimension ≥ 16
MIN_MAP_SIZE = 2  # the tap table clamps a bilinear corner into [0, w − 2] × [0, h − 2]
TAPS_BLOCK = 1024  # (pixel, bin) pairs per program of the tap-table kernel
MERGE_TAPS_DEFAULT = False
# ``fuse_dots`` is on only where it was timed faster: the fp32 backward at its 16-bin tiles, with
# ``dattn`` (H100, commit b0781a4, ``kernel_sweep_nvidia_h100.json``: 4.96 against 6.33 ms per
# layer) and without (H200, commit 3caf09a, ``kernel_sweep_nvidia_h200.json``: 2.76 against
# 3.93 ms; at the old 32-bin tiles it spilled and took 30.8 ms). In bf16 it was level or slower
# (H200: 1.89 vs 1.76 ms; with ``dattn`` 2.45 vs 2.25).
# These timings, and the register caps below, were taken when ``bwd_dattn`` still swept the bins
# twice; its defaults follow ``bwd``'s until they are timed again.
FUSE_DOTS_DEFAULT = frozenset({("bwd", torch.float32), ("bwd_dattn", torch.float32)})
# Where the tap table's rows are read one tile ahead (``prefetch_taps``): nowhere. On an H100
# (commit 5aa8782, ``kernel_taps_sweep_nvidia_h100.json``) it gained nothing: bf16 forward 0.725
# against 0.621 ms for the default in the same sweep, backward 1.589 against 1.642; fp32 slower.
PREFETCH_TAPS_DEFAULT: frozenset[tuple[str, torch.dtype]] = frozenset()
# BLOCK_D × BLOCK_C elements up to which the default fuses: the timed 16 × 128. Other tiles of the
# element count (32 × 64 at C = 64) fuse too but were neither timed nor compiled for registers.
FUSE_DOTS_MAX_TILE = 2048


@dataclass(frozen=True)
class LaunchConfig:
    """Tile sizes of one launch.

    Attributes:
        block_d: bins per tile (power of two ≥ 16).
        block_c: channels, padded to a power of two ≥ 16.
        block_h: heads, padded to a power of two ≥ 16 (the N or K side of the products).
        num_dblk: number of bin tiles, padded to a power of two.
        num_warps: warps per program.
        num_stages: software-pipelining depth of the bin loop (1: none; more stages buffer
            the gathers in shared memory and cost occupancy).
        precision: ``tl.dot`` input precision: ``"ieee"`` (fp32 FMAs, bit-faithful fp32) for
            fp32 storage, ``"tf32"`` (tensor cores, ~1e-3 relative per product, below bf16's
            own rounding) for bf16 storage.
        merge_taps: backward only: sum the context-gradient contributions of consecutive bins
            that share a bilinear corner before the atomics (fewer atomics, a segmented scan
            per tile).
        fuse_dots: backward only: the two pairs of products that share an operand run as one
            ``tl.dot`` of twice the width each (three per tile instead of five).
        pixels: consecutive target pixels per program, done one after the other (1: one
            program per pixel; more: a pixel's gathers may hit the L1 lines of its neighbour's).
        prefetch_taps: read the tap table's rows of the next bin tile before this tile's
            gathers (hides that load's latency, costs registers).
        maxnreg: cap on the registers per thread the compiler may use (``None``: its own
            choice, up to 255). A lower cap lets an SM hold more programs (at most 168: 3 of
            4 warps, 128: 4) at the price of spills to local memory; :data:`MAXNREG_DEFAULT`.
    """

    block_d: int
    block_c: int
    block_h: int
    num_dblk: int
    num_warps: int
    num_stages: int
    precision: str
    merge_taps: bool
    fuse_dots: bool
    pixels: int
    prefetch_taps: bool = False
    maxnreg: int | None = None


# Benchmarks may set entries to sweep launch configurations; empty by default. Keys:
# "block_d_fwd", "block_d_bwd", "num_warps_fwd", "num_warps_bwd", "num_stages", and
# "precision" (a string, overriding the storage-dtype choice), "merge_taps", "fuse_dots" (0 or 1),
# "pixels_fwd", "pixels_bwd" (target pixels per program), "prefetch_taps_fwd", "prefetch_taps_bwd"
# (0 or 1), "deterministic" (0 or 1: the backward's fixed-point context gradient, else as
# torch.are_deterministic_algorithms_enabled()), "maxnreg_fwd", "maxnreg_bwd" (register cap per
# thread, e.g. 168 or 128; 0: none, also where MAXNREG_DEFAULT has one).
OVERRIDES: dict[str, int | str] = {}
OVERRIDE_KEYS = (
    "block_d_fwd", "block_d_bwd", "num_warps_fwd", "num_warps_bwd", "num_stages", "precision", "merge_taps",
    "fuse_dots", "pixels_fwd", "pixels_bwd", "prefetch_taps_fwd", "prefetch_taps_bwd", "deterministic",
    "maxnreg_fwd", "maxnreg_bwd",
)  # fmt: skip
PIXELS_DEFAULT = 1  # not yet timed otherwise
# Register caps per (kernel, storage): 168 registers a thread let an SM hold 3 programs of 4 warps
# instead of 2. Timed on an H100 (commit 339d794, ``kernel_registers_nvidia_h100.json``, one layer's
# ops, ms, defaults timed first and last): bf16 forward 0.517 against 0.534 / 0.542, backward 1.477
# against 1.635 / 1.642, with ``dattn`` 1.824 against 1.932 / 1.946 (offline, the bf16 forward
# needs no spill at 168, the backward 64 bytes a thread: ``kernel_resources_sm90_triton36_maxnreg.json``);
# 128 was no better (0.538, 1.563, 2.054). In fp32, which spills already, every cap was slower
# (forward 1.595 at 168 against 1.289), so fp32 has none.
MAXNREG_DEFAULT: dict[tuple[str, torch.dtype], int] = {
    ("fwd", torch.bfloat16): 168, ("bwd", torch.bfloat16): 168, ("bwd_dattn", torch.bfloat16): 168,
}  # fmt: skip
MAXNREG_MAX_CHANNELS = 128  # the caps hold up to the timed (padded) C; wider tiles use 8 warps, untimed


def parse_override(item: str) -> tuple[str, int | str]:
    """``"pixels_fwd=2"`` → ``("pixels_fwd", 2)``: a launch override as benchmarks take it on
    their command line (``precision`` keeps its string value, every other key is an integer).

    Raises:
        ValueError: not ``KEY=VALUE``, an unknown key, or a non-integer value (names the item).
    """
    key, sep, value = item.partition("=")
    if not sep or key not in OVERRIDE_KEYS:
        raise ValueError(f"{item!r}: expected KEY=VALUE with KEY one of {', '.join(OVERRIDE_KEYS)}")
    if key == "precision":
        return key, value
    try:
        return key, int(value)
    except ValueError:
        raise ValueError(f"{item!r}: {key} takes an integer") from None


def _cdiv(a: int, b: int) -> int:
    """``⌈a / b⌉`` of ints. In recent Triton (3.9 on the CPU machine) ``triton.cdiv`` is a
    constexpr function, a call of which costs the host ~9 µs; the launches need plain integers,
    several per op call."""
    return -(-a // b)


def _next_power_of_2(n: int) -> int:
    """The smallest power of two ≥ n (0 for 0), like ``triton.next_power_of_2``."""
    return 1 << (n - 1).bit_length() if n > 0 else 0


def launch_config(kernel: str, D: int, C: int, H: int, storage: torch.dtype = torch.float32) -> LaunchConfig:
    """Tile sizes of ``kernel`` for D bins, C channels, H heads.

    ``kernel``: ``"fwd"``, ``"bwd"`` or ``"bwd_dattn"`` (the backward that also takes the
    attention's own gradient, which only the last layer gets; the timings below that name
    ``dattn`` are of an earlier version that swept the bins twice).

    Defaults from sweeps of the headline shape (C = 128, H = 8, D = 128, P = 7680) with Triton
    3.6 (benchmarks/results/): 4 warps everywhere (8 were slower in every kernel but the fp32
    last-layer backward, 6.38 vs 6.44 ms, within noise); forward
    64-bin tiles (H100, commit b0781a4, ``kernel_sweep_nvidia_h100.json``: 1.51 ms fp32, 0.59 ms
    bf16 per layer; 32-bin 1.85 / 0.61, 16-bin 1.73 / 0.67); backward 16-bin tiles, also with
    ``dattn`` (same record: 3.92 ms fp32, 1.78 ms bf16; 32-bin 4.10 / 1.90; with ``dattn``
    32-bin tiles took 12.3 ms in fp32 against 6.4; on an H200 at commit 91ec733 32-bin tiles had
    been ahead, 4.78 / 2.12 ms against 5.28 / 2.17). Tiles scale down as C grows so a tile
    stays at the same number of elements. Pipelining (``num_stages > 1``) buffers the four
    gathers in shared memory, so it is off.
    """
    block_c = max(MIN_DOT, _next_power_of_2(C))
    block_h = max(MIN_DOT, _next_power_of_2(H))
    budget = {"fwd": 8192, "bwd": 2048, "bwd_dattn": 2048}[kernel]  # tile elements (BLOCK_D × BLOCK_C)
    key = "bwd" if kernel == "bwd_dattn" else kernel
    block_d = int(OVERRIDES.get(f"block_d_{key}") or min(max(budget // block_c, MIN_DOT), 64))
    block_d = max(MIN_DOT, min(block_d, _next_power_of_2(D)))
    num_dblk = _next_power_of_2(_cdiv(D, block_d))
    num_warps = int(OVERRIDES.get(f"num_warps_{key}") or (8 if block_c >= 256 else 4))
    num_stages = int(OVERRIDES.get("num_stages") or 1)
    precision = str(OVERRIDES.get("precision") or ("ieee" if storage == torch.float32 else "tf32"))
    merge_taps = bool(OVERRIDES.get("merge_taps", MERGE_TAPS_DEFAULT))
    # A fused tile holds twice the products; beyond the timed 16 × 128 it spills (see above).
    fuse_default = (kernel, storage) in FUSE_DOTS_DEFAULT and block_d * block_c <= FUSE_DOTS_MAX_TILE
    fuse_dots = bool(OVERRIDES.get("fuse_dots", fuse_default))
    pixels = int(OVERRIDES.get(f"pixels_{key}") or PIXELS_DEFAULT)
    if pixels < 1:
        raise ValueError(f"pixels_{key} must be >= 1, got {pixels}")
    prefetch = bool(OVERRIDES.get(f"prefetch_taps_{key}", (kernel, storage) in PREFETCH_TAPS_DEFAULT))
    cap_default = MAXNREG_DEFAULT.get((kernel, storage), 0) if block_c <= MAXNREG_MAX_CHANNELS else 0
    maxnreg = int(OVERRIDES.get(f"maxnreg_{key}", cap_default)) or None
    if maxnreg is not None and not 24 <= maxnreg <= 255:
        raise ValueError(f"maxnreg_{key} must be in [24, 255], got {maxnreg}")
    return LaunchConfig(
        block_d, block_c, block_h, num_dblk, num_warps, num_stages, precision, merge_taps, fuse_dots, pixels, prefetch,
        maxnreg,
    )  # fmt: skip


def launch_options(cfg: LaunchConfig) -> dict[str, int]:
    """The compiler options of a launch with ``cfg``: warps, stages and the register cap if set."""
    options = {"num_warps": cfg.num_warps, "num_stages": cfg.num_stages}
    if cfg.maxnreg is not None:
        options["maxnreg"] = cfg.maxnreg
    return options


def _bounds(ops: SourceOperands, h: int, w: int) -> tuple[float, float, float, float]:
    """``min_depth, lo, u_hi, v_hi`` as the reference's ``in_view_mask`` compares them."""
    tol = ops.tolerance_px
    return ops.min_depth, -tol, w - 1 + tol, h - 1 + tol


@dataclass(frozen=True)
class SourceOperands:
    """Candidates sampled on the fly.

    Attributes:
        context: (B, h, w, C) channels-last contiguous context map, fp32 or bf16.
        geometry: (B, 30) fp32 rows ``K⁻¹ | T_ctx_tgt[:3, :4] | K`` (row-major each).
        depth_bins: (B, D) fp32 contiguous z-depths in metres, target camera.
        min_depth: projected depths ``≤ min_depth`` (metres) are invalid.
        tolerance_px: the image bounds are widened by this many pixels.
    """

    context: torch.Tensor
    geometry: torch.Tensor
    depth_bins: torch.Tensor
    min_depth: float
    tolerance_px: float


@dataclass(frozen=True)
class VolumeOperands:
    """A given candidate volume (any strides).

    Attributes:
        x: (B, P, D, C) candidates, fp32 or bf16.
        valid: (B, P, D) uint8 validity (a ``bool`` tensor viewed as ``uint8``).
    """

    x: torch.Tensor
    valid: torch.Tensor


Operands = SourceOperands | VolumeOperands


def tap_table(ops: SourceOperands) -> tuple[torch.Tensor, torch.Tensor]:
    """Every candidate's bilinear taps, by :func:`~depthformer.kernels.candidates.epipolar_taps_kernel`.

    Returns:
        corner: (B, P, D) int32 pixel index ``y0·w + x0`` of the clamped corner tap in its
            sample's (h, w) map, ``−1`` for an invalid candidate; weights: (B, P, 4, D) fp32 weights
            of the taps (x0, y0), (x0+1, y0), (x0, y0+1), (x0+1, y0+1). 20 bytes per
            candidate: the forward and the backward each build it and drop it after their launch.

    Raises:
        ValueError: a map smaller than 2×2, or one whose offsets overflow int32.
    """
    B, h, w, C = ops.context.shape
    D = ops.depth_bins.shape[1]
    if h * w and (h < MIN_MAP_SIZE or w < MIN_MAP_SIZE):
        raise ValueError(f"context map {h}x{w}: the triton kernels' bilinear taps need at least 2x2")
    if h * w * C >= 2**31:
        raise ValueError(f"context map {h}x{w}x{C}: tap offsets overflow int32")
    device = ops.context.device
    corner = torch.empty(B, h * w, D, dtype=torch.int32, device=device)
    weights = torch.empty(B, h * w, 4, D, dtype=torch.float32, device=device)
    if B * h * w * D:
        epipolar_taps_kernel[(_cdiv(h * w * D, TAPS_BLOCK), B)](
            ops.geometry, ops.depth_bins, corner, weights, h * w, D, h, w, *_bounds(ops, h, w),
            BLOCK=TAPS_BLOCK,
        )  # fmt: skip
    return corner, weights


def _candidate_args(ops: Operands, dummy: torch.Tensor) -> tuple[list, dict]:
    """Kernel arguments for both candidate modes (the unused mode gets dummies); a source's
    tap table is built here."""
    if isinstance(ops, SourceOperands):
        B, h, w, C = ops.context.shape
        D = ops.depth_bins.shape[1]
        args = [ops.context, *tap_table(ops), dummy, dummy, 0, 0, 0, 0, 0, 0, 0]
        return args, {"B": B, "P": h * w, "D": D, "C": C, "h": h, "w": w, "source": True}
    B, P, D, C = ops.x.shape
    args = [dummy, dummy, dummy, ops.x, ops.valid, *ops.x.stride(), *ops.valid.stride()]
    return args, {"B": B, "P": P, "D": D, "C": C, "h": 1, "w": 1, "source": False}


def attention_forward(
    ops: Operands, qt: torch.Tensor, c: torch.Tensor, eps: float, out_dtype: torch.dtype, need_attn: bool = True
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Run the forward kernel.

    Args:
        ops: candidate operands (source or volume).
        qt: (B, P, H, C) fp32 contiguous effective queries ``q̃``.
        c: (B, P, H) fp32 contiguous logit offsets.
        eps: LayerNorm epsilon of the candidates.
        out_dtype: dtype of ``attn`` and ``logits``.
        need_attn: compute ``attn``, ``logits`` and ``alpha``; without, they come back empty,
            shape (0,).

    Returns:
        s: (B, P, H, C) fp32 ``Σ_i α_{h,i} x̂_i``, also with bf16 storage: the output projection
        and the backward's ``δ = ds·s`` (which cancels against ``dα``) use it; on an H100 the
        fp32 ``s`` lowered the worst bf16 errors of ``t_out`` from 3.5e-3 to 2.8e-3 and of
        ``dW_o`` from 6.5e-3 to 4.0e-3 (``gpu_check_attention.py``, f1bd1de vs 0fab718), for
        2 more bytes per element saved; attn, logits: (B, P, D) out_dtype;
        lse: (B, P, H) fp32 per-head log-sum-exp (``+inf`` without valid candidates);
        alpha: (B, P, H, D) fp32 per-head attention, for the backward's ``Σ_j α_{h,j} dattn_j``.
    """
    args, dims = _candidate_args(ops, qt)
    B, P, D, C = dims["B"], dims["P"], dims["D"], dims["C"]
    H = qt.shape[2]
    storage = ops.context.dtype if isinstance(ops, SourceOperands) else ops.x.dtype
    cfg = launch_config("fwd", D, C, H, storage)
    s = torch.empty(B, P, H, C, dtype=torch.float32, device=qt.device)
    attn = torch.empty((B, P, D) if need_attn else (0,), dtype=out_dtype, device=qt.device)
    logits = torch.empty((B, P, D) if need_attn else (0,), dtype=out_dtype, device=qt.device)
    lse = torch.empty(B, P, H, dtype=torch.float32, device=qt.device)
    alpha = torch.empty((B, P, H, D) if need_attn else (0,), dtype=torch.float32, device=qt.device)
    if B * P == 0:
        return s, attn, logits, lse, alpha
    unused = s  # a pointer for the outputs a layer without need_attn never writes
    epipolar_attention_fwd_kernel[(_cdiv(B * P, cfg.pixels),)](
        *args, qt, c, s, attn if need_attn else unused, logits if need_attn else unused, lse,
        alpha if need_attn else unused,
        B * P, P, D, C, dims["h"], dims["w"], eps,
        SOURCE=dims["source"], HEADS=H, BLOCK_D=cfg.block_d, BLOCK_C=cfg.block_c, BLOCK_H=cfg.block_h,
        NUM_DBLK=cfg.num_dblk, PRECISION=cfg.precision, PIXELS=cfg.pixels, PREFETCH=cfg.prefetch_taps,
        NEED_ATTN=need_attn, **launch_options(cfg),
    )  # fmt: skip
    return s, attn, logits, lse, alpha


def fixed_point_scale(dmax: torch.Tensor, terms: int) -> torch.Tensor:
    """(1,) fp32 power of two ``S`` for the int64 context-gradient buffer, on ``dmax``'s device.

    Every element of the buffer sums at most ``terms`` contributions of magnitude ``≤ dmax``
    (bilinear weights are ≤ 1), so ``S = 2^⌊log2(2^62 / (terms · dmax))⌋`` keeps every sum
    below ``2^62`` while a contribution of size ``dmax`` keeps 62 − log2(terms) bits, more than
    fp32's 24. No gradient (``dmax = 0``) gives ``S = 1``. Computed on the device: no sync.
    """
    bound = dmax.double() * max(terms, 1)
    exponent = torch.floor(62.0 - torch.log2(bound.clamp_min(1e-300)))
    return torch.where(bound > 0, torch.exp2(exponent.clamp(max=126.0)), torch.ones_like(bound)).float()


def attention_backward(
    ops: Operands,
    qt: torch.Tensor,
    c: torch.Tensor,
    s: torch.Tensor,
    lse: torch.Tensor,
    ds: torch.Tensor,
    alpha: torch.Tensor | None,
    dattn: torch.Tensor | None,
    dlogits: torch.Tensor | None,
    eps: float,
    need_dx: bool,
    deterministic: bool | None = None,
) -> tuple[torch.Tensor | None, torch.Tensor, torch.Tensor]:
    """Run the backward kernel (recomputes candidates and ``α``; see its docstring).

    Args:
        ops, qt, c, eps: as for :func:`attention_forward`.
        s, lse: (B, P, H, C), (B, P, H) outputs of the forward.
        ds: (B, P, H, C) gradient of ``s``; alpha: (B, P, H, D) the forward's per-head
        attention (needed with ``dattn``); dattn, dlogits: (B, P, D) gradients or ``None``.
        need_dx: compute the candidates' gradient.
        deterministic: accumulate a source's context gradient in int64 fixed point, which is
            bitwise reproducible (two backward passes: the largest ``|dX|`` first, for the
            scale); ``None``: ``OVERRIDES["deterministic"]`` if set, else
            ``torch.are_deterministic_algorithms_enabled()``. A volume's
            gradient is stored per candidate and is reproducible either way.

    Returns:
        dx: ``None`` without ``need_dx``; else (B, h, w, C) fp32 channels-last gradient of the
            context map (source) or (B, P, D, C) gradient of the volume in its dtype;
        dqt: (B, P, H, C) fp32; dc: (B, P, H) fp32.
    """
    args, dims = _candidate_args(ops, qt)
    B, P, D, C = dims["B"], dims["P"], dims["D"], dims["C"]
    H = qt.shape[2]
    storage = ops.context.dtype if isinstance(ops, SourceOperands) else ops.x.dtype
    cfg = launch_config("bwd" if dattn is None else "bwd_dattn", D, C, H, storage)
    device = qt.device
    if deterministic is None:
        deterministic = bool(OVERRIDES.get("deterministic", torch.are_deterministic_algorithms_enabled()))
    fixed = deterministic and need_dx and dims["source"]
    dctx = dx = None
    if need_dx and dims["source"]:
        dctx = torch.zeros(B, dims["h"], dims["w"], C, dtype=torch.int64 if fixed else torch.float32, device=device)
    elif need_dx:
        dx = torch.empty(B, P, D, C, dtype=storage, device=device)
    dqt = torch.empty(B, P, H, C, dtype=torch.float32, device=device)
    dc = torch.empty(B, P, H, dtype=torch.float32, device=device)
    if B * P == 0:
        dctx = None if dctx is None else dctx.float()
        return (dctx if dims["source"] else dx), dqt.zero_(), dc.zero_()
    ds = ds.contiguous()
    if dattn is None:
        dattn_arg = adot = qt
    else:
        if alpha is None or tuple(alpha.shape) != (B, P, H, D):
            got = None if alpha is None else tuple(alpha.shape)
            raise ValueError(f"dattn needs the forward's per-head alpha of shape {(B, P, H, D)}, got {got}")
        dattn_arg = dattn.contiguous()
        # (B, P, H) (1/H) Σ_j α_{h,j} dattn_j, a batched matrix-vector product (no (B, P, H, D)
        # temporary); with torch.backends.cuda.matmul.allow_tf32 it may round in TF32, like every
        # dense fp32 product around the kernels (the fp32 mode's parity is with TF32 off)
        adot = torch.matmul(alpha, dattn_arg.float()[..., None])[..., 0].contiguous() / H
    dlogits_arg = qt if dlogits is None else dlogits.contiguous()

    def launch(scatter: int, dmax: torch.Tensor, scale: torch.Tensor) -> None:
        epipolar_attention_bwd_kernel[(_cdiv(B * P, cfg.pixels),)](
            *args, qt, c, s, lse, ds, dattn_arg, adot, dlogits_arg,
            qt if dctx is None else dctx, qt if dx is None else dx, dqt, dc, dmax, scale,
            B * P, P, D, C, dims["h"], dims["w"], eps,
            SOURCE=dims["source"], HEADS=H, HAS_DATTN=dattn is not None, HAS_DLOGITS=dlogits is not None,
            NEED_DX=need_dx, BLOCK_D=cfg.block_d, BLOCK_C=cfg.block_c, BLOCK_H=cfg.block_h,
            PRECISION=cfg.precision, MERGE_TAPS=cfg.merge_taps, FUSE_DOTS=cfg.fuse_dots, PIXELS=cfg.pixels,
            SCATTER=scatter, PREFETCH=cfg.prefetch_taps, **launch_options(cfg),
        )  # fmt: skip

    if not fixed:
        launch(SCATTER_FLOAT, qt, qt)
        return (dctx if dims["source"] else dx), dqt, dc
    dmax = torch.zeros(1, dtype=torch.float32, device=device)
    launch(SCATTER_MAX, dmax, qt)
    scale = fixed_point_scale(dmax, P * D)  # a context pixel gets at most one term per candidate of its sample
    launch(SCATTER_FIXED, dmax, scale)
    return (dctx.double() / scale.double()).float(), dqt, dc

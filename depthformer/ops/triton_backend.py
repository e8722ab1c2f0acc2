"""The ``"triton"`` backend of the epipolar cross-attention layer (paper §3.2).

See docs/design.md: backends.

Same function as :func:`~depthformer.ops.reference.epipolar_cross_attention_reference`,
split into dense parts in PyTorch (differentiated by autograd) and a fused attention core in
Triton (:mod:`depthformer.kernels`), registered as ``torch.library`` custom ops with fake
kernels and ``register_autograd``:

* ``depthformer::epipolar_source_attention_fwd`` / ``_bwd``: candidates sampled on the fly from
  an :class:`~depthformer.ops.common.EpipolarSource`;
* ``depthformer::candidate_volume_attention_fwd`` / ``_bwd``: a given
  :class:`~depthformer.ops.common.CandidateVolume`.

Folding (LayerNorm ``LN_x(X) = γ ⊙ x̂ + β`` is affine in ``x̂``): with ``W̃_k = W_k diag(γ) / √C_h``
and ``b̃_k = (W_k β + b_k) / √C_h``, the logit ``q_h·k_{h,i} / √C_h = q̃_h·x̂_i + c_h`` where
``q̃_h = W̃_k,hᵀ q_h`` and ``c_h = q_h·b̃_k,h``; and because the weights of a pixel with a valid
candidate sum to one, ``Σ_i α_{h,i} v_{h,i} = W_v,h diag(γ) s_h + (W_v β + b_v)_h`` with
``s_h = Σ_i α_{h,i} x̂_i``. The custom ops take ``q`` and ``W̃_k`` (not ``q̃``), so only the
(B, P, C) ``q`` is kept for backward and the (B, P, H, C) ``q̃`` is rebuilt there; the kernels
keep per-pixel state ``O(H·C + H·D)`` and never hold the ``P·D·C`` candidate volume.

What does not depend on the layer is prepared outside the ops, where ``torch.compile`` computes
it once for the whole stack: the channels-last context (:func:`channels_last_context`), the
camera rows (:func:`geometry_rows`) and ``W̃_k`` as a block-diagonal (C, H·C) matrix
(:func:`key_blocks`, per layer), which makes every per-head product a plain matrix product
(:func:`~depthformer.ops.folding.block_diagonal` says why); the dense parts around the
ops are :func:`~depthformer.ops.folding.fused_layer`, shared with the ``cuda`` backend.

Why ``register_autograd`` and not an ``autograd.Function``: the forward and backward are each
one opaque op with a fake kernel, so ``torch.compile`` / AOT tracing and ``opcheck`` see them;
everything differentiable around them is ordinary PyTorch.
"""

from __future__ import annotations

import torch

from depthformer import kernels
from depthformer.geometry.precision import full_precision
from depthformer.geometry.projection import MIN_PROJECTED_DEPTH, VALIDITY_TOLERANCE_PX
from depthformer.ops.common import AttentionParams, CandidateVolume, EpipolarSource
from depthformer.ops.folding import channels_last_context, fused_layer, geometry_rows, key_blocks

__all__ = [
    "channels_last_context",
    "epipolar_cross_attention_triton",
    "geometry_rows",
    "key_blocks",
    "source_attention_bwd",
    "source_attention_fwd",
    "volume_attention_bwd",
    "volume_attention_fwd",
]

Tensor = torch.Tensor


def _effective_query(q: Tensor, w_blocks: Tensor) -> Tensor:
    """``q̃_h = W̃_k,hᵀ q_h``: (B, P, C) q, (C, H·C) blocks → (B, P, H, C) fp32 contiguous."""
    B, P, C = q.shape
    return (q.float().reshape(B * P, C) @ w_blocks.float()).reshape(B, P, w_blocks.shape[1] // C, C)


def _query_grads(q: Tensor, w_blocks: Tensor, dqt: Tensor) -> tuple[Tensor, Tensor]:
    """Adjoint of :func:`_effective_query`: (B, P, H, C) dq̃ → dq (B, P, C), d blocks (C, H·C).

    The gradient of the whole (C, H·C) matrix, off-diagonal blocks included; the autograd of
    :func:`key_blocks` keeps the diagonal ones.
    """
    B, P, C = q.shape
    dqt_rows = dqt.reshape(B * P, w_blocks.shape[1])  # (B·P, H·C)
    dq = (dqt_rows @ w_blocks.float().T).reshape(B, P, C)
    dw = q.float().reshape(B * P, C).T @ dqt_rows
    return dq.to(q.dtype), dw.to(w_blocks.dtype)


def _source_operands(context: Tensor, geometry: Tensor, depth_bins: Tensor) -> kernels.SourceOperands:
    return kernels.SourceOperands(
        context=context.detach().contiguous(),
        geometry=geometry.detach().to(torch.float32).contiguous(),
        depth_bins=depth_bins.detach().to(torch.float32).contiguous(),
        min_depth=MIN_PROJECTED_DEPTH,
        tolerance_px=VALIDITY_TOLERANCE_PX,
    )


def _volume_operands(x: Tensor, valid: Tensor) -> kernels.VolumeOperands:
    return kernels.VolumeOperands(x=x.detach(), valid=valid.detach().view(torch.uint8))


def _attention_fwd(ops, q: Tensor, w_blocks: Tensor, c: Tensor, eps: float, need_attn: bool):
    qt = _effective_query(q, w_blocks)
    return kernels.attention_forward(ops, qt, c.detach().float().contiguous(), eps, q.dtype, need_attn)


def _attention_bwd(ops, q, w_blocks, c, s, lse, alpha, ds, dattn, dlogits, eps, need_dx):
    qt = _effective_query(q, w_blocks)
    dx, dqt, dc = kernels.attention_backward(
        ops, qt, c.detach().float().contiguous(), s, lse, ds, alpha, dattn, dlogits, eps, need_dx
    )
    dq, dw = _query_grads(q, w_blocks, dqt)
    return dx, dq, dw, dc.to(c.dtype)


def _check_operands(features: Tensor, q: Tensor, w_blocks: Tensor, c: Tensor, kind: str) -> None:
    """The ops read their operands' memory by these shapes: a mismatch would read out of bounds.

    ``features``: the source's (B, h, w, C) channels-last context or the volume's (B, P, D, C).
    """
    B, P, C = q.shape
    H = c.shape[-1]
    if kind == "source":
        B_f, h, w, C_f = features.shape
        where, P_f = f"context (B, h, w, C) = {tuple(features.shape)}", h * w
        hint = " (a (B, C, h, w) context needs channels_last_context)"
    else:
        B_f, P_f, _, C_f = features.shape
        where, hint = f"x (B, P, D, C) = {tuple(features.shape)}", ""
    if (B_f, P_f, C_f) != (B, P, C):
        raise ValueError(f"{where} does not match q (B, P, C) = {tuple(q.shape)}{hint}")
    if tuple(c.shape) != (B, P, H) or tuple(w_blocks.shape) != (C, H * C):
        raise ValueError(f"w_blocks {tuple(w_blocks.shape)} and c {tuple(c.shape)}: expected (C, H·C) = "
                         f"({C}, H·{C}) from key_blocks and (B, P, H) = ({B}, {P}, H)")  # fmt: skip


def _fake_outputs(q: Tensor, w_blocks: Tensor, B: int, P: int, D: int, C: int, need_attn: bool):
    H = w_blocks.shape[1] // C
    return (
        q.new_empty(B, P, H, C, dtype=torch.float32),
        q.new_empty((B, P, D) if need_attn else (0,)),
        q.new_empty((B, P, D) if need_attn else (0,)),
        q.new_empty(B, P, H, dtype=torch.float32),
        q.new_empty((B, P, H, D) if need_attn else (0,), dtype=torch.float32),
    )


def _fake_grads(
    features: Tensor, q: Tensor, w_blocks: Tensor, c: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Fake outputs of both backward ops: contiguous tensors shaped like their inputs."""
    return tuple(torch.empty_like(t, memory_format=torch.contiguous_format) for t in (features, q, w_blocks, c))


# --- EpipolarSource ---------------------------------------------------------------------------


def _source_fwd(
    context: Tensor, geometry: Tensor, depth_bins: Tensor,
    q: Tensor, w_blocks: Tensor, c: Tensor, eps: float, need_attn: bool = True,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """Fused attention core over candidates sampled from the context map.

    Args:
        context: (B, h, w, C) channels-last context features (fp32 or bf16,
            :func:`channels_last_context`); geometry: (B, 30) fp32 rows of :func:`geometry_rows`
            (K at h×w, T_ctx_tgt target → context); depth_bins: (B, D) metres.
        q: (B, P, C) queries ``W_q LN_t(t) + b_q``; w_blocks: (C, H·C) :func:`key_blocks` of
            ``W̃_k = W_k diag(γ) / √C_h``; c: (B, P, H) logit offsets ``q_h·b̃_k,h``; eps:
            LayerNorm epsilon of LN_x; need_attn: compute ``attn``, ``logits`` and ``alpha`` (a
            layer whose attention nobody reads passes False, gets them empty, shape (0,), and
            its kernel does less).

    Returns:
        s: (B, P, H, C) fp32 ``Σ_i α_{h,i} x̂_i``; attn: (B, P, D) head-mean ``α``; logits:
        (B, P, D) head-summed logits (q's dtype); lse: (B, P, H) fp32, ``+inf`` at pixels
        without a valid candidate; alpha: (B, P, H, D) fp32 per-head ``α`` (0 at invalid
        candidates), not differentiable: kept for the backward.
    """
    _check_operands(context, q, w_blocks, c, "source")
    ops = _source_operands(context, geometry, depth_bins)
    return _attention_fwd(ops, q, w_blocks, c, eps, need_attn)


source_attention_fwd = torch.library.custom_op(
    "depthformer::epipolar_source_attention_fwd", _source_fwd, mutates_args=()
)


@source_attention_fwd.register_fake
def _(context, geometry, depth_bins, q, w_blocks, c, eps, need_attn=True):
    _check_operands(context, q, w_blocks, c, "source")
    B, h, w, C = context.shape
    return _fake_outputs(q, w_blocks, B, h * w, depth_bins.shape[1], C, need_attn)


def _source_bwd(
    context: Tensor, geometry: Tensor, depth_bins: Tensor,
    q: Tensor, w_blocks: Tensor, c: Tensor, s: Tensor, lse: Tensor, alpha: Tensor,
    ds: Tensor, dattn: Tensor | None, dlogits: Tensor | None, eps: float, need_dcontext: bool,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """Backward of :func:`source_attention_fwd` (``s``, ``lse``, ``alpha``: its outputs;
    ``ds``, ``dattn``, ``dlogits``: the gradients of ``s``, ``attn``, ``logits``, the last two
    ``None`` when unused).

    Returns:
        dcontext: (B, h, w, C) in the context's dtype (zeros without ``need_dcontext``);
        dq: (B, P, C); dw_blocks: (C, H·C), every block; dc: (B, P, H).
    """
    _check_operands(context, q, w_blocks, c, "source")
    ops = _source_operands(context, geometry, depth_bins)
    dx, dq, dw, dc = _attention_bwd(ops, q, w_blocks, c, s, lse, alpha, ds, dattn, dlogits, eps, need_dcontext)
    dcontext = torch.zeros_like(context, memory_format=torch.contiguous_format) if dx is None else dx.to(context.dtype)
    return dcontext, dq, dw, dc


source_attention_bwd = torch.library.custom_op(
    "depthformer::epipolar_source_attention_bwd", _source_bwd, mutates_args=()
)


@source_attention_bwd.register_fake
def _(context, geometry, depth_bins, q, w_blocks, c, s, lse, alpha, ds, dattn, dlogits, eps, need_dcontext):
    return _fake_grads(context, q, w_blocks, c)


def _setup_source(ctx, inputs, output) -> None:
    context, geometry, depth_bins, q, w_blocks, c, eps, *need_attn = inputs
    s, _, _, lse, alpha = output
    ctx.save_for_backward(context, geometry, depth_bins, q, w_blocks, c, s, lse, alpha)
    ctx.eps, ctx.need_attn = eps, all(need_attn)
    ctx.mark_non_differentiable(lse, alpha)
    ctx.set_materialize_grads(False)  # unused attn / logits stay None: the kernel skips their terms


@full_precision  # a CPU backward runs on the calling thread, under its autocast
def _backward_source(ctx, ds, dattn, dlogits, _dlse, _dalpha):
    context, geometry, depth_bins, q, w_blocks, c, s, lse, alpha = ctx.saved_tensors
    need = ctx.needs_input_grad
    if not ctx.need_attn:  # empty outputs: a caller may still hand in (empty) gradients for them
        dattn = dlogits = None
    ds = torch.zeros_like(s) if ds is None else ds
    dcontext, dq, dw, dc = source_attention_bwd(
        context, geometry, depth_bins, q, w_blocks, c, s, lse, alpha, ds, dattn, dlogits, ctx.eps, need[0]
    )
    return (dcontext if need[0] else None), None, None, dq, dw, dc, None, None


source_attention_fwd.register_autograd(_backward_source, setup_context=_setup_source)


# --- CandidateVolume --------------------------------------------------------------------------


def _volume_fwd(
    x: Tensor, valid: Tensor, q: Tensor, w_blocks: Tensor, c: Tensor, eps: float, need_attn: bool = True
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Fused LayerNorm + attention core over a given volume (no K/V/LN copies of it).

    Args:
        x: (B, P, D, C) candidates (fp32 or bf16, any strides); valid: (B, P, D) bool;
        q, w_blocks, c, eps, need_attn: as for :func:`source_attention_fwd`.

    Returns:
        s, attn, logits, lse, alpha: as for :func:`source_attention_fwd`.
    """
    _check_operands(x, q, w_blocks, c, "volume")
    return _attention_fwd(_volume_operands(x, valid), q, w_blocks, c, eps, need_attn)


volume_attention_fwd = torch.library.custom_op(
    "depthformer::candidate_volume_attention_fwd", _volume_fwd, mutates_args=()
)


@volume_attention_fwd.register_fake
def _(x, valid, q, w_blocks, c, eps, need_attn=True):
    _check_operands(x, q, w_blocks, c, "volume")
    B, P, D, C = x.shape
    return _fake_outputs(q, w_blocks, B, P, D, C, need_attn)


def _volume_bwd(
    x: Tensor, valid: Tensor, q: Tensor, w_blocks: Tensor, c: Tensor, s: Tensor, lse: Tensor, alpha: Tensor,
    ds: Tensor, dattn: Tensor | None, dlogits: Tensor | None, eps: float, need_dx: bool,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:  # fmt: skip
    """Backward of :func:`volume_attention_fwd`: dx (B, P, D, C), dq, dw_blocks, dc."""
    _check_operands(x, q, w_blocks, c, "volume")
    ops = _volume_operands(x, valid)
    dx, dq, dw, dc = _attention_bwd(ops, q, w_blocks, c, s, lse, alpha, ds, dattn, dlogits, eps, need_dx)
    if dx is None:
        dx = torch.zeros_like(x, memory_format=torch.contiguous_format)
    return dx, dq, dw, dc


volume_attention_bwd = torch.library.custom_op(
    "depthformer::candidate_volume_attention_bwd", _volume_bwd, mutates_args=()
)


@volume_attention_bwd.register_fake
def _(x, valid, q, w_blocks, c, s, lse, alpha, ds, dattn, dlogits, eps, need_dx):
    return _fake_grads(x, q, w_blocks, c)


def _setup_volume(ctx, inputs, output) -> None:
    x, valid, q, w_blocks, c, eps, *need_attn = inputs
    s, _, _, lse, alpha = output
    ctx.save_for_backward(x, valid, q, w_blocks, c, s, lse, alpha)
    ctx.eps, ctx.need_attn = eps, all(need_attn)
    ctx.mark_non_differentiable(lse, alpha)
    ctx.set_materialize_grads(False)


@full_precision  # a CPU backward runs on the calling thread, under its autocast
def _backward_volume(ctx, ds, dattn, dlogits, _dlse, _dalpha):
    x, valid, q, w_blocks, c, s, lse, alpha = ctx.saved_tensors
    need = ctx.needs_input_grad
    if not ctx.need_attn:
        dattn = dlogits = None
    ds = torch.zeros_like(s) if ds is None else ds
    dx, dq, dw, dc = volume_attention_bwd(
        x, valid, q, w_blocks, c, s, lse, alpha, ds, dattn, dlogits, ctx.eps, need[0]
    )
    return (dx if need[0] else None), None, dq, dw, dc, None, None


volume_attention_fwd.register_autograd(_backward_volume, setup_context=_setup_volume)


# The Python bodies of the ops, by op name: tests run them inside a dispatch mode to see every
# tensor the ops allocate (the dispatcher hides an op's internals from such a mode).
IMPLEMENTATIONS = {
    "depthformer::epipolar_source_attention_fwd": _source_fwd,
    "depthformer::epipolar_source_attention_bwd": _source_bwd,
    "depthformer::candidate_volume_attention_fwd": _volume_fwd,
    "depthformer::candidate_volume_attention_bwd": _volume_bwd,
}


# --- the layer --------------------------------------------------------------------------------


def epipolar_cross_attention_triton(
    t: Tensor, source: EpipolarSource | CandidateVolume, params: AttentionParams, need_attention: bool = True
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """One epipolar cross-attention layer on the fused kernels (same contract as the reference).

    Args:
        t: (B, P, C) target tokens, P = h·w row-major; fp32 or bf16, like the source and params
            (bf16: bf16 storage of inputs and outputs; fp32 statistics, softmax, accumulation,
            the kernels' per-pixel output ``s`` and the dense projections).
        source: :class:`EpipolarSource` or :class:`CandidateVolume`.
        params: the layer's tensors.
        need_attention: False when nobody reads ``attn`` and ``logits`` (then ``None``): the
            forward kernel neither computes nor keeps them.

    Returns:
        t_out: (B, P, C); attn: (B, P, D) head-mean of ``α``; logits: (B, P, D) head-summed
        logits, 0 at invalid candidates. See
        :func:`~depthformer.ops.reference.epipolar_cross_attention_reference`.
    """
    return fused_layer(t, source, params, need_attention, _source_core, _volume_core)


def _source_core(context, geometry, depth_bins, q, w_blocks, c, eps, need_attention):
    s, attn, logits, lse, _ = source_attention_fwd(context, geometry, depth_bins, q, w_blocks, c, eps, need_attention)
    return s, attn, logits, lse


def _volume_core(x, valid, q, w_blocks, c, eps, need_attention):
    s, attn, logits, lse, _ = volume_attention_fwd(x, valid, q, w_blocks, c, eps, need_attention)
    return s, attn, logits, lse

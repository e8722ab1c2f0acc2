"""The ``"cuda"`` backend of the epipolar cross-attention layer (paper §3.2; docs/design.md: backends).

Same function as :func:`~depthformer.ops.reference.epipolar_cross_attention_reference`, and the
same split as the ``triton`` backend: the dense parts in PyTorch
(:func:`~depthformer.ops.folding.fused_layer`, shared with it) around a fused attention core,
here the compiled extension ``depthformer._C`` (``csrc/``). The core is four operators that the
extension registers in C++ (``TORCH_LIBRARY(depthformer, ...)``, CUDA and Meta implementations):

* ``depthformer::cuda_source_attention_fwd`` / ``_bwd``: candidates sampled on the fly from an
  :class:`~depthformer.ops.common.EpipolarSource` (channels-last context, camera rows, bins);
* ``depthformer::cuda_volume_attention_fwd`` / ``_bwd``: a given
  :class:`~depthformer.ops.common.CandidateVolume`.

The forward returns ``s`` (B, P, H, C) fp32, ``attn`` and ``logits`` (B, P, D) fp32 (empty, shape
(0,), without ``need_attn``) and ``lse`` (B, P, H) fp32; the backward recomputes the candidates
and every bin's α from ``lse`` (no per-head α is kept between them). This module registers their
autograd formula (``torch.library.register_autograd``), so ``torch.compile`` and
``torch.library.opcheck`` see one opaque op per direction, as for the Triton ops.

Importing this module needs the extension; :func:`depthformer.ops._dispatch` imports it only
after its check found the extension loaded.
"""

from __future__ import annotations

import torch

from depthformer.geometry.precision import full_precision
from depthformer.geometry.projection import MIN_PROJECTED_DEPTH, VALIDITY_TOLERANCE_PX
from depthformer.ops._extension import extension_status
from depthformer.ops.common import AttentionParams, CandidateVolume, EpipolarSource
from depthformer.ops.folding import fused_layer

Tensor = torch.Tensor

_STATUS = extension_status()
if _STATUS.module is None:
    raise ImportError(f"depthformer.ops.cuda_backend needs the CUDA extension: {_STATUS.state}: {_STATUS.detail}")

OP_NAMES = (
    "cuda_source_attention_fwd",
    "cuda_source_attention_bwd",
    "cuda_volume_attention_fwd",
    "cuda_volume_attention_bwd",
)
source_attention_fwd = torch.ops.depthformer.cuda_source_attention_fwd.default
source_attention_bwd = torch.ops.depthformer.cuda_source_attention_bwd.default
volume_attention_fwd = torch.ops.depthformer.cuda_volume_attention_fwd.default
volume_attention_bwd = torch.ops.depthformer.cuda_volume_attention_bwd.default


def _setup_source(ctx, inputs, output) -> None:
    context, geometry, depth_bins, q, w_blocks, c, eps, _min_depth, _tolerance, *need_attn = inputs
    s, _, _, lse = output
    ctx.save_for_backward(context, geometry, depth_bins, q, w_blocks, c, s, lse)
    ctx.eps, ctx.need_attn = eps, all(need_attn)
    ctx.mark_non_differentiable(lse)
    ctx.set_materialize_grads(False)  # unused attn / logits stay None: the kernel skips their terms


@full_precision  # a CPU-side backward runs on the calling thread, under its autocast
def _backward_source(ctx, ds, dattn, dlogits, _dlse):
    context, geometry, depth_bins, q, w_blocks, c, s, lse = ctx.saved_tensors
    need = ctx.needs_input_grad
    if not ctx.need_attn:  # empty outputs: a caller may still hand in (empty) gradients for them
        dattn = dlogits = None
    ds = torch.zeros_like(s) if ds is None else ds
    dcontext, dq, dw, dc = source_attention_bwd(
        context, geometry, depth_bins, q, w_blocks, c, s, lse, ds, dattn, dlogits, ctx.eps,
        MIN_PROJECTED_DEPTH, VALIDITY_TOLERANCE_PX, need[0],
    )  # fmt: skip
    return (dcontext if need[0] else None), None, None, dq, dw, dc, None, None, None, None


def _setup_volume(ctx, inputs, output) -> None:
    x, valid, q, w_blocks, c, eps, *need_attn = inputs
    s, _, _, lse = output
    ctx.save_for_backward(x, valid, q, w_blocks, c, s, lse)
    ctx.eps, ctx.need_attn = eps, all(need_attn)
    ctx.mark_non_differentiable(lse)
    ctx.set_materialize_grads(False)


@full_precision
def _backward_volume(ctx, ds, dattn, dlogits, _dlse):
    x, valid, q, w_blocks, c, s, lse = ctx.saved_tensors
    need = ctx.needs_input_grad
    if not ctx.need_attn:
        dattn = dlogits = None
    ds = torch.zeros_like(s) if ds is None else ds
    dx, dq, dw, dc = volume_attention_bwd(x, valid, q, w_blocks, c, s, lse, ds, dattn, dlogits, ctx.eps, need[0])
    return (dx if need[0] else None), None, dq, dw, dc, None, None


torch.library.register_autograd(
    "depthformer::cuda_source_attention_fwd", _backward_source, setup_context=_setup_source
)
torch.library.register_autograd(
    "depthformer::cuda_volume_attention_fwd", _backward_volume, setup_context=_setup_volume
)


def _source_core(context, geometry, depth_bins, q, w_blocks, c, eps, need_attention):
    return source_attention_fwd(
        context, geometry, depth_bins, q, w_blocks, c, eps, MIN_PROJECTED_DEPTH, VALIDITY_TOLERANCE_PX,
        need_attention,
    )  # fmt: skip


def _volume_core(x, valid, q, w_blocks, c, eps, need_attention):
    return volume_attention_fwd(x, valid, q, w_blocks, c, eps, need_attention)


def epipolar_cross_attention_cuda(
    t: Tensor, source: EpipolarSource | CandidateVolume, params: AttentionParams, need_attention: bool = True
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """One epipolar cross-attention layer on the CUDA kernels (same contract as the reference).

    Args:
        t: (B, P, C) target tokens, P = h·w row-major, on a CUDA device; fp32 or bf16, like the
            source and params (bf16: bf16 storage of inputs and outputs; fp32 statistics,
            softmax, accumulation, the core's per-pixel output ``s`` and the dense projections).
        source: :class:`EpipolarSource` or :class:`CandidateVolume`.
        params: the layer's tensors.
        need_attention: False when nobody reads ``attn`` and ``logits`` (then ``None``): the
            forward kernel neither writes nor keeps them.

    Returns:
        t_out: (B, P, C); attn: (B, P, D) head-mean of ``α``; logits: (B, P, D) head-summed
        logits, 0 at invalid candidates. See
        :func:`~depthformer.ops.reference.epipolar_cross_attention_reference`.
    """
    return fused_layer(t, source, params, need_attention, _source_core, _volume_core)

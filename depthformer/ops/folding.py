"""The dense parts of the fused epipolar cross-attention layer, shared by the fused backends.

See docs/design.md: backends ("Why it can be fused without the volume"). The ``triton``
(:mod:`depthformer.ops.triton_backend`) and ``cuda`` (:mod:`depthformer.ops.cuda_backend`)
backends run the same PyTorch code around their fused cores, so the two compute one function and
differ only in the core: this module. It imports neither Triton nor the extension.

Folding (LayerNorm ``LN_x(X) = γ ⊙ x̂ + β`` is affine in ``x̂``): with ``W̃_k = W_k diag(γ) / √C_h``
and ``b̃_k = (W_k β + b_k) / √C_h``, the logit ``q_h·k_{h,i} / √C_h = q̃_h·x̂_i + c_h`` where
``q̃_h = W̃_k,hᵀ q_h`` and ``c_h = q_h·b̃_k,h``; and because the weights of a pixel with a valid
candidate sum to one, ``Σ_i α_{h,i} v_{h,i} = W_v,h diag(γ) s_h + (W_v β + b_v)_h`` with
``s_h = Σ_i α_{h,i} x̂_i``, the core's per-pixel output.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F

from depthformer.ops.common import AttentionParams, CandidateVolume, EpipolarSource, FoldedWeights

Tensor = torch.Tensor
# (context (B, h, w, C), geometry (B, 30), depth_bins (B, D), q (B, P, C), w_blocks (C, H·C),
#  c (B, P, H), eps, need_attention) → (s (B, P, H, C) fp32, attn, logits, lse (B, P, H) fp32)
SourceCore = Callable[..., tuple[Tensor, Tensor, Tensor, Tensor]]
# (x (B, P, D, C), valid (B, P, D), q, w_blocks, c, eps, need_attention) → the same
VolumeCore = Callable[..., tuple[Tensor, Tensor, Tensor, Tensor]]


def block_diagonal(blocks: Tensor) -> Tensor:
    """(H, R, S) → (H·R, H·S): ``blocks[h]`` on the diagonal, zeros elsewhere (differentiable).

    A per-head product ``y[n, h] = x[n, h] @ blocks[h]`` over N = B·P pixels is then one dense
    (N, H·R) @ (H·R, H·S) product: H times the multiply-adds (the extra ones are exact zeros), but
    a shape cuBLAS runs well, with operands and result in their (B, P, H, ·) layout, and its
    weight gradient an ordinary matrix product. As a product batched over the H heads (what
    einsum makes of it) the weight gradient contracts all N pixels into H tiny matrices: in the
    profiles of ``benchmarks/results/attention_nvidia_h100.json`` (fp32, no TF32) cuBLAS ran 11
    such calls at 0.27 ms each, 3.0 of the stack's 38.7 ms, and einsum's head-major result needed
    a (B, P, H, C) copy to become contiguous.
    """
    H, R, S = blocks.shape
    eye = torch.eye(H, dtype=blocks.dtype, device=blocks.device)
    return torch.einsum("hrs,hg->hrgs", blocks, eye).reshape(H * R, H * S)


def key_blocks(w_key: Tensor, heads: int) -> Tensor:
    """(C, C) ``W̃_k`` (output rows by head) → (C, H·C) block-diagonal weight of the ops.

    Row ``h·C_h + k``, column ``h·C + c`` holds ``W̃_k[h·C_h + k, c]``, so that
    ``q̃ = q @ key_blocks`` is (B·P, H·C), the (B, P, H, C) effective queries.
    """
    C = w_key.shape[1]
    return block_diagonal(w_key.reshape(heads, C // heads, C))


def channels_last_context(context: Tensor) -> Tensor:
    """(B, C, h, w) → (B, h, w, C) contiguous, the layout the source ops sample (differentiable)."""
    return context.permute(0, 2, 3, 1).contiguous()


def geometry_rows(K: Tensor, T_ctx_tgt: Tensor) -> Tensor:
    """(B, 30) fp32 rows ``K⁻¹ | T[:3, :4] | K``, inverted like the reference (fp32); no gradient."""
    B = K.shape[0]
    K32 = K.detach().to(torch.float32)
    K_inv = torch.linalg.inv_ex(K32)[0]  # as the reference; no error check, so no stream sync
    T34 = T_ctx_tgt.detach().to(torch.float32)[:, :3, :4]
    return torch.cat([K_inv.reshape(B, 9), T34.reshape(B, 12), K32.reshape(B, 9)], dim=1).contiguous()


def fused_layer(
    t: Tensor,
    source: EpipolarSource | CandidateVolume,
    params: AttentionParams,
    need_attention: bool,
    source_core: SourceCore,
    volume_core: VolumeCore,
) -> tuple[Tensor, Tensor | None, Tensor | None]:
    """One layer: the dense parts in fp32 around a fused core (same contract as the reference).

    Args:
        t: (B, P, C) target tokens (fp32 or bf16, like the source and the parameters).
        source, params: as for :func:`~depthformer.ops.reference.epipolar_cross_attention_reference`.
        need_attention: compute ``attn`` and ``logits`` (else ``None``).
        source_core, volume_core: the backend's differentiable core ops (see the type aliases).

    Returns:
        t_out (B, P, C) in t's dtype; attn, logits (B, P, D) in t's dtype, or ``None``.
    """
    # Under autocast (mixed-precision training) the dense parts would run in bf16 and hand the
    # cores bf16 queries beside fp32 candidates: they are computed here in fp32 by hand.
    with torch.autocast(t.device.type, enabled=False):
        return _layer(t, source, params, need_attention, source_core, volume_core)


def fold_weights(params: AttentionParams, dtype: torch.dtype | None = None) -> FoldedWeights:
    """The fp32 weights of the fused layer (module docstring), differentiable in ``params``.

    Args:
        params: the layer's tensors.
        dtype: round every tensor to this dtype first (what autocast hands the op), or ``None``.
    """
    # Under autocast the products below would come out in its low precision: they are fp32 here.
    with torch.autocast(params.w_k.device.type, enabled=False):
        return _fold(params, dtype)


def _fold(params: AttentionParams, dtype: torch.dtype | None) -> FoldedWeights:
    def f32(name: str) -> Tensor:
        value = getattr(params, name)
        return (value if dtype is None else value.to(dtype)).float()

    w_k, w_v, gamma, beta = f32("w_k"), f32("w_v"), f32("ln_x_weight"), f32("ln_x_bias")
    C, H = w_k.shape[1], params.heads
    Ch = C // H
    scale = 1.0 / math.sqrt(Ch)
    w_val = (w_v * gamma[None, :]).reshape(H, Ch, C)  # W_v diag(γ), rows by head
    return FoldedWeights(
        ln_t_weight=f32("ln_t_weight"),
        ln_t_bias=f32("ln_t_bias"),
        w_q=f32("w_q"),
        b_q=f32("b_q"),
        key_blocks=key_blocks(w_k * (gamma[None, :] * scale), H),  # (C, H·C) of W_k diag(γ) / √C_h
        b_key=(w_k @ beta + f32("b_k")) * scale,  # (C,)
        value_blocks=block_diagonal(w_val.transpose(1, 2)),  # (H·C, C)
        b_value=w_v @ beta + f32("b_v"),  # (C,)
        w_o=f32("w_o"),
        b_o=f32("b_o"),
    )


def _layer(t, source, params, need_attention, source_core, volume_core):
    B, P, C = t.shape
    H = params.heads
    Ch = C // H
    # The dense parts run in fp32 whatever the storage dtype (they are O(P·C) and cheap), and so
    # does the cores' per-pixel (B, P, H, C) output s, which the backward needs exactly.
    w = params.folded if params.folded is not None else fold_weights(params)
    t32 = t.float()
    t_norm = F.layer_norm(t32, (C,), w.ln_t_weight, w.ln_t_bias, params.eps)
    q = F.linear(t_norm, w.w_q, w.b_q)  # (B, P, C)
    c = (q.reshape(B, P, H, Ch) * w.b_key.reshape(H, Ch)).sum(-1)  # (B, P, H)
    if isinstance(source, EpipolarSource):
        context, geometry = channels_last_context(source.context), geometry_rows(source.K, source.T_ctx_tgt)
        s, attn, logits, lse = source_core(
            context, geometry, source.depth_bins, q, w.key_blocks, c, params.eps, need_attention
        )
    else:
        s, attn, logits, lse = volume_core(
            source.x, source.valid, q, w.key_blocks, c, params.eps, need_attention
        )
    # mixed[(h, k)] = Σ_c w_val[h, k, c] s[h, c]: per head, as one product (see block_diagonal)
    mixed = torch.addmm(w.b_value, s.reshape(B * P, H * C), w.value_blocks).reshape(B, P, C)
    update = F.linear(mixed, w.w_o, w.b_o)
    any_valid = torch.isfinite(lse[..., :1])  # (B, P, 1): +inf marks a pixel without valid candidates
    t_out = torch.where(any_valid, t32 + update, t32).to(t.dtype)
    if not need_attention:
        return t_out, None, None
    return t_out, attn.to(t.dtype), logits.to(t.dtype)

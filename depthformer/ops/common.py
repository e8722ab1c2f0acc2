"""Types shared by the epipolar cross-attention op, its dispatcher and every backend.

The public op (:mod:`depthformer.ops.epipolar_attention`), the dispatcher
(:mod:`depthformer.ops._dispatch`) and the backends (:mod:`depthformer.ops.reference`,
:mod:`depthformer.ops.triton_backend`) all import from here and nothing here imports them, so
dependencies point one way (docs/design.md: backends).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Union

import torch


def expect_tensor(name: str, tensor: object, shape: tuple[int | None, ...], spec: str) -> None:
    """Raise ``ValueError`` unless ``tensor`` is a tensor of ``shape`` (``None`` = any size)."""
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{name}: expected a tensor of shape {spec}, got {type(tensor).__name__}")
    ok = tensor.dim() == len(shape) and all(s is None or s == n for s, n in zip(shape, tensor.shape))
    if not ok:
        raise ValueError(f"{name}: expected shape {spec}, got {tuple(tensor.shape)}")


@dataclass(frozen=True)
class EpipolarSource:
    """A context view from which candidates are sampled on the fly.

    Attributes:
        context: (B, C, h, w) context feature map (any floating dtype).
        K: (B, 3, 3) intrinsics in pixels of the h×w grid, shared by target and context.
        T_ctx_tgt: (B, 4, 4) rigid transform, target camera frame → context camera frame (m).
        depth_bins: (B, D) positive z-depths in metres, target camera.
    """

    context: torch.Tensor
    K: torch.Tensor
    T_ctx_tgt: torch.Tensor
    depth_bins: torch.Tensor

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check shapes, devices and dtypes; raise ``ValueError`` naming the field."""
        expect_tensor("EpipolarSource.context", self.context, (None, None, None, None), "(B, C, h, w)")
        B = self.context.shape[0]
        expect_tensor("EpipolarSource.K", self.K, (B, 3, 3), f"(B={B}, 3, 3)")
        expect_tensor("EpipolarSource.T_ctx_tgt", self.T_ctx_tgt, (B, 4, 4), f"(B={B}, 4, 4)")
        expect_tensor("EpipolarSource.depth_bins", self.depth_bins, (B, None), f"(B={B}, D)")
        for name in ("context", "K", "T_ctx_tgt", "depth_bins"):
            value = getattr(self, name)
            if not value.is_floating_point():
                raise ValueError(f"EpipolarSource.{name}: expected a floating dtype, got {value.dtype}")
            if value.device != self.context.device:
                raise ValueError(
                    f"EpipolarSource.{name}: on {value.device}, expected {self.context.device} (context's device)"
                )
        if self.depth_bins.shape[1] < 1:
            raise ValueError("EpipolarSource.depth_bins: expected at least one bin (D >= 1)")

    @property
    def num_bins(self) -> int:
        """D, the number of depth candidates per pixel."""
        return self.depth_bins.shape[1]


@dataclass(frozen=True)
class CandidateVolume:
    """Materialised candidates (after candidate self-attention, paper §3.2).

    Attributes:
        x: (B, P, D, C) candidate features, P = h·w target pixels (row-major), D depth bins.
        valid: (B, P, D) bool candidate validity (in view and in front of the context camera).
    """

    x: torch.Tensor
    valid: torch.Tensor

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check shapes, devices and dtypes; raise ``ValueError`` naming the field."""
        expect_tensor("CandidateVolume.x", self.x, (None, None, None, None), "(B, P, D, C)")
        B, P, D, _ = self.x.shape
        expect_tensor("CandidateVolume.valid", self.valid, (B, P, D), f"(B={B}, P={P}, D={D})")
        if not self.x.is_floating_point():
            raise ValueError(f"CandidateVolume.x: expected a floating dtype, got {self.x.dtype}")
        if self.valid.dtype != torch.bool:
            raise ValueError(f"CandidateVolume.valid: expected dtype torch.bool, got {self.valid.dtype}")
        if self.valid.device != self.x.device:
            raise ValueError(
                f"CandidateVolume.valid: on {self.valid.device}, expected {self.x.device} (x's device)"
            )


@dataclass(frozen=True)
class FoldedWeights:
    """A layer's parameters in the form the fused backends use them, all fp32
    (:func:`depthformer.ops.folding.fold_weights`, whose module docstring derives them).

    Attributes:
        ln_t_weight, ln_t_bias: (C,) LayerNorm of the target token.
        w_q, b_q: (C, C) and (C,) query projection.
        key_blocks: (C, H·C) block-diagonal ``W̃_k = W_k diag(γ_x) / √C_h``, by head.
        b_key: (C,) ``b̃_k = (W_k β_x + b_k) / √C_h``.
        value_blocks: (H·C, C) block-diagonal ``(W_v diag(γ_x))ᵀ``, by head.
        b_value: (C,) ``W_v β_x + b_v``.
        w_o, b_o: (C, C) and (C,) output projection.
    """

    ln_t_weight: torch.Tensor
    ln_t_bias: torch.Tensor
    w_q: torch.Tensor
    b_q: torch.Tensor
    key_blocks: torch.Tensor
    b_key: torch.Tensor
    value_blocks: torch.Tensor
    b_value: torch.Tensor
    w_o: torch.Tensor
    b_o: torch.Tensor


@dataclass(frozen=True)
class AttentionParams:
    """The tensors of one cross-attention layer (``nn.Linear`` layout: weight is out × in).

    Attributes:
        ln_t_weight, ln_t_bias: (C,) LayerNorm of the target token.
        ln_x_weight, ln_x_bias: (C,) LayerNorm of the candidates.
        w_q, w_k, w_v, w_o: (C, C) query, key, value and output projections.
        b_q, b_k, b_v, b_o: (C,) their biases.
        heads: N_h, dividing C.
        eps: LayerNorm epsilon (both norms).
        folded: these tensors folded once by :func:`depthformer.ops.folding.fold_weights`, for a
            caller that runs the layer many times on the same weights (the chunked candidate
            stack); the fused backends then skip the folding, the reference ignores it. They
            must be folded from the tensors the op will see (after autocast's cast), or ``None``.
    """

    ln_t_weight: torch.Tensor
    ln_t_bias: torch.Tensor
    ln_x_weight: torch.Tensor
    ln_x_bias: torch.Tensor
    w_q: torch.Tensor
    w_k: torch.Tensor
    w_v: torch.Tensor
    w_o: torch.Tensor
    b_q: torch.Tensor
    b_k: torch.Tensor
    b_v: torch.Tensor
    b_o: torch.Tensor
    heads: int
    eps: float = 1e-5
    folded: FoldedWeights | None = None

    def validate(self, channels: int) -> None:
        """Check every tensor against ``channels`` = C and that ``heads`` divides C."""
        if self.heads < 1 or channels % self.heads != 0:
            raise ValueError(f"AttentionParams.heads: expected a divisor of C={channels}, got {self.heads}")
        for name in ("ln_t_weight", "ln_t_bias", "ln_x_weight", "ln_x_bias", "b_q", "b_k", "b_v", "b_o"):
            expect_tensor(f"AttentionParams.{name}", getattr(self, name), (channels,), f"(C={channels},)")
        for name in ("w_q", "w_k", "w_v", "w_o"):
            expect_tensor(
                f"AttentionParams.{name}", getattr(self, name), (channels, channels), f"(C={channels}, C)"
            )


# The tensor fields of AttentionParams, in declaration order. Code that runs under torch.compile
# iterates over these names: ``vars(params).items()`` broke the graph in every layer on the GPU
# machine's torch 2.11 (the compiled 6-layer stack ran as 16 graphs, its host time above its
# kernels' time: ``benchmarks/results/compiled_timeline_80cbc28_nvidia_h100.json``).
PARAM_TENSOR_NAMES = tuple(
    f.name for f in fields(AttentionParams) if f.type in ("torch.Tensor", torch.Tensor)
)


Source = Union[EpipolarSource, CandidateVolume]
# (t, source, params, need_attention) → (t_out, attn, logits); attn and logits are None when
# need_attention is False (a backend may then skip them)
Implementation = Callable[
    [torch.Tensor, Source, AttentionParams, bool],
    tuple[torch.Tensor, Union[torch.Tensor, None], Union[torch.Tensor, None]],
]
# (t, source, params) → the reasons a backend cannot run these inputs (empty: it can)
Check = Callable[[torch.Tensor, Source, AttentionParams], list[str]]


class BackendUnavailableError(RuntimeError):
    """A named backend cannot run the given inputs.

    Attributes:
        backend: the backend that was asked for (``"auto"`` when none could run).
        reasons: why it refused, one human-readable line each.
    """

    def __init__(self, backend: str, reasons: list[str]) -> None:
        self.backend = backend
        self.reasons = list(reasons)
        lines = "\n".join(f"  - {reason}" for reason in self.reasons)
        super().__init__(f"backend {backend!r} cannot run these inputs:\n{lines}")

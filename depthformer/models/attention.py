"""The epipolar transformer that builds the cross-attention cost volume (paper §3.2).

``L`` cross-attention layers between each target token and the ``D`` candidates sampled along its
epipolar line (:func:`depthformer.ops.epipolar_cross_attention`), with one of three
self-attention refinements:

* ``"candidates"`` (default, the paper): after cross layers ``1 … L−1`` the candidates of each
  pixel attend to each other, ``X ← X + MHA(LN_s(X))``; from then on the cross layers read the
  refined :class:`~depthformer.ops.CandidateVolume`. Processed in pixel chunks with activation
  recomputation in backward (docs/design.md: backends).
* ``"target"`` (the released code): before each cross layer a per-pixel residual on the target
  token, ``t ← t + W'_o(W'_v LN(t) + b'_v) + b'_o``.
* ``"none"``.

No feed-forward blocks, no positional encoding. The output is the last layer's head-averaged
attention ``A`` (the cost volume) and head-summed logits, as a :class:`CostVolumeOutput`.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from depthformer.models.outputs import CostVolumeOutput
from depthformer.ops import (
    AttentionParams,
    CandidateVolume,
    EpipolarSource,
    epipolar_coordinates,
    epipolar_cross_attention,
    epipolar_sample,
)

SELF_ATTENTION_MODES = ("candidates", "target", "none")


def _check_heads(name: str, channels: int, heads: int) -> None:
    if heads < 1 or channels % heads != 0:
        raise ValueError(f"{name}: channels={channels} must be divisible by heads={heads}")


class EpipolarCrossAttention(nn.Module):
    """One cross-attention layer; the tensors of :class:`~depthformer.ops.AttentionParams`.

    Args:
        channels: C, feature channels of tokens and candidates.
        heads: N_h, dividing C (head size C_h = C / N_h).
    """

    def __init__(self, channels: int, heads: int) -> None:
        super().__init__()
        _check_heads("EpipolarCrossAttention", channels, heads)
        self.channels, self.heads = channels, heads
        self.norm_target = nn.LayerNorm(channels)
        self.norm_candidates = nn.LayerNorm(channels)
        self.q = nn.Linear(channels, channels)
        self.k = nn.Linear(channels, channels)
        self.v = nn.Linear(channels, channels)
        self.out = nn.Linear(channels, channels)

    def params(self) -> AttentionParams:
        """This layer's tensors (the live parameters, so gradients reach the module)."""
        return AttentionParams(
            ln_t_weight=self.norm_target.weight,
            ln_t_bias=self.norm_target.bias,
            ln_x_weight=self.norm_candidates.weight,
            ln_x_bias=self.norm_candidates.bias,
            w_q=self.q.weight,
            w_k=self.k.weight,
            w_v=self.v.weight,
            w_o=self.out.weight,
            b_q=self.q.bias,
            b_k=self.k.bias,
            b_v=self.v.bias,
            b_o=self.out.bias,
            heads=self.heads,
            eps=self.norm_target.eps,
        )

    def forward(
        self,
        t: torch.Tensor,
        source: EpipolarSource | CandidateVolume,
        backend: str | None = None,
        return_logits: bool = False,
        need_attention: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor | None] | tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Apply the layer.

        Args:
            t: (B, P, C) target tokens, P = h·w row-major.
            source: context view or candidate volume.
            backend: see :func:`~depthformer.ops.epipolar_cross_attention`.
            return_logits: also return the (B, P, D) head-summed logits.
            need_attention: False: attn and logits come back as None (a layer whose attention
                nobody reads; the fused backends then skip it).

        Returns:
            t_out: (B, P, C); attn: (B, P, D) head-averaged attention; [logits: (B, P, D)].
        """
        return epipolar_cross_attention(
            t, source, self.params(), backend=backend, return_logits=return_logits, need_attention=need_attention
        )


class CandidateSelfAttention(nn.Module):
    """``X ← X + MHA(LN_s(X))`` among the D candidates of each pixel (paper §3.2).

    Invalid candidates are masked as keys and keep their value; a pixel without any valid
    candidate is not updated.

    Args:
        channels: C.
        heads: attention heads, dividing C (the paper uses 8).
        chunk_size: pixels per chunk; each chunk runs under ``torch.utils.checkpoint`` when
            gradients are enabled, so the peak memory of the attention (``chunk·heads·D²``
            scores and ``chunk·D·3C`` projections) is bounded by the chunk, not by ``B·P``.
            ``None``: all pixels at once, no recomputation.
    """

    def __init__(self, channels: int, heads: int = 8, chunk_size: int | None = 1024) -> None:
        super().__init__()
        _check_heads("CandidateSelfAttention", channels, heads)
        if chunk_size is not None and chunk_size < 1:
            raise ValueError(f"chunk_size: expected a positive int or None, got {chunk_size}")
        self.heads, self.chunk_size = heads, chunk_size
        self.norm = nn.LayerNorm(channels)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.out = nn.Linear(channels, channels)

    def _block(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """(N, D, C) candidates of N pixels, (N, D) validity → (N, D, C) refined candidates."""
        N, D, C = x.shape
        H = self.heads
        qkv = self.qkv(self.norm(x)).reshape(N, D, 3, H, C // H).permute(2, 0, 3, 1, 4)  # (3, N, H, D, C_h)
        q, k, v = qkv.unbind(0)
        # A pixel without valid keys would give NaN rows; let it attend to everything, then
        # drop its update below.
        keys = valid | ~valid.any(dim=-1, keepdim=True)  # (N, D)
        mixed = F.scaled_dot_product_attention(q, k, v, attn_mask=keys[:, None, None, :])  # (N, H, D, C_h)
        update = self.out(mixed.transpose(1, 2).reshape(N, D, C))  # (N, H, D, C_h) → (N, D, C)
        return torch.where(valid[..., None], x + update, x)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Refine a candidate volume.

        Args:
            x: (B, P, D, C) candidates; valid: (B, P, D) bool.

        Returns:
            (B, P, D, C) refined candidates.
        """
        B, P, D, C = x.shape
        flat_x, flat_valid = x.reshape(B * P, D, C), valid.reshape(B * P, D)  # pixels are independent
        if self.chunk_size is None or B * P == 0:  # (an empty batch has no chunks to concatenate)
            return self._block(flat_x, flat_valid).reshape(B, P, D, C)
        recompute = torch.is_grad_enabled()
        chunks = []
        for start in range(0, B * P, self.chunk_size):
            xc, vc = flat_x[start : start + self.chunk_size], flat_valid[start : start + self.chunk_size]
            chunks.append(checkpoint(self._block, xc, vc, use_reentrant=False) if recompute else self._block(xc, vc))
        return torch.cat(chunks).reshape(B, P, D, C)  # (B·P, D, C) → (B, P, D, C)


class TargetRefinement(nn.Module):
    """Per-pixel residual on the target token, ``t ← t + W'_o(W'_v LN(t) + b'_v) + b'_o``.

    The released code's "self-attention" on the target: attention of a token to itself alone is
    exactly its value projection.

    Args:
        channels: C.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels)
        self.value = nn.Linear(channels, channels)
        self.out = nn.Linear(channels, channels)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """(B, P, C) tokens → (B, P, C) refined tokens."""
        return t + self.out(self.value(self.norm(t)))


class EpipolarTransformer(nn.Module):
    """Stack of epipolar cross-attention layers producing the cost volume (paper §3.2).

    Args:
        channels: C of the matching features (128 in the paper).
        heads: cross-attention heads N_h (8).
        layers: L cross-attention layers (6).
        self_attention: ``"candidates"`` (paper), ``"target"`` (released code) or ``"none"``.
        candidate_heads: heads of the candidate self-attention (8).
        chunk_size: pixels per chunk of the candidate self-attention (see
            :class:`CandidateSelfAttention`); ``None`` processes all pixels at once.
        backend: op backend used when ``forward`` gets none (the config's value); ``None``
            defers to ``DEPTHFORMER_BACKEND``, then ``"auto"``.
    """

    def __init__(
        self,
        channels: int = 128,
        heads: int = 8,
        layers: int = 6,
        self_attention: str = "candidates",
        candidate_heads: int = 8,
        chunk_size: int | None = 1024,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        if self_attention not in SELF_ATTENTION_MODES:
            raise ValueError(f"self_attention: expected one of {SELF_ATTENTION_MODES}, got {self_attention!r}")
        if layers < 1:
            raise ValueError(f"layers: expected >= 1, got {layers}")
        _check_heads("EpipolarTransformer", channels, heads)
        self.channels, self.self_attention, self.backend = channels, self_attention, backend
        self.cross = nn.ModuleList(EpipolarCrossAttention(channels, heads) for _ in range(layers))
        self.candidate_refine = nn.ModuleList()
        self.target_refine = nn.ModuleList()
        if self_attention == "candidates":
            self.candidate_refine.extend(
                CandidateSelfAttention(channels, candidate_heads, chunk_size) for _ in range(layers - 1)
            )
        elif self_attention == "target":
            self.target_refine.extend(TargetRefinement(channels) for _ in range(layers))

    def _check(self, target_features: torch.Tensor, source: EpipolarSource) -> None:
        if not isinstance(source, EpipolarSource):
            raise TypeError(f"source: expected EpipolarSource, got {type(source).__name__}")
        B, _, h, w = source.context.shape
        expected = (B, self.channels, h, w)
        if target_features.dim() != 4 or tuple(target_features.shape) != expected:
            raise ValueError(
                f"target_features: expected shape (B, C, h, w) = {expected} (C of the model, B/h/w of "
                f"source.context), got {tuple(target_features.shape)}"
            )

    def forward(
        self, target_features: torch.Tensor, source: EpipolarSource, backend: str | None = None
    ) -> CostVolumeOutput:
        """Cross-attend every target pixel to its epipolar candidates.

        Args:
            target_features: (B, C, h, w) matching features of the target image.
            source: context features (B, C, h, w), K at h×w, T_ctx_tgt, depth_bins (B, D).
            backend: op backend; overrides the constructor's.

        Returns:
            :class:`CostVolumeOutput` with (B, D, h, w) attention, logits, validity and the
            (B, C, h, w) refined tokens.
        """
        self._check(target_features, source)
        backend = backend if backend is not None else self.backend
        B, C, h, w = target_features.shape
        t = target_features.flatten(2).transpose(1, 2)  # (B, C, h, w) → (B, P, C)
        current: EpipolarSource | CandidateVolume = source
        valid = None
        last = len(self.cross) - 1
        for index, cross in enumerate(self.cross):
            if self.target_refine:
                t = self.target_refine[index](t)
            # only the last layer's attention is the cost volume
            t, attn, logits = cross(t, current, backend=backend, return_logits=True, need_attention=index == last)
            if index < len(self.candidate_refine):
                if isinstance(current, EpipolarSource):
                    x, valid = epipolar_sample(current)  # (B, P, D, C): the volume exists from here on
                else:
                    x, valid = current.x, current.valid
                current = CandidateVolume(self.candidate_refine[index](x, valid), valid)
        if valid is None:
            valid = epipolar_coordinates(source)[1]  # (B, P, D)
        D = valid.shape[-1]

        def to_map(volume: torch.Tensor) -> torch.Tensor:
            return volume.transpose(1, 2).reshape(B, D, h, w)  # (B, P, D) → (B, D, P) → (B, D, h, w)

        return CostVolumeOutput(
            attention=to_map(attn),
            logits=to_map(logits),
            valid=to_map(valid),
            tokens=t.transpose(1, 2).reshape(B, C, h, w),  # (B, P, C) → (B, C, h, w)
        )

"""The epipolar transformer that builds the cross-attention cost volume (paper §3.2).

``L`` cross-attention layers between each target token and the ``D`` candidates sampled along its
epipolar line (:func:`depthformer.ops.epipolar_cross_attention`), with one of three
self-attention refinements:

* ``"candidates"`` (default, the paper): after cross layers ``1 … L−1`` the candidates of each
  pixel attend to each other, ``X ← X + MHA(LN_s(X))``; from then on the cross layers read the
  refined :class:`~depthformer.ops.CandidateVolume`. The whole candidate stack (sampling and
  every layer) runs per chunk of pixels, recomputed in backward, so that no (B, P, D, C) volume
  outlives its chunk (docs/design.md: model).
* ``"target"`` (the released code): before each cross layer a per-pixel residual on the target
  token, ``t ← t + W'_o(W'_v LN(t) + b'_v) + b'_o``.
* ``"none"``.

No feed-forward blocks, no positional encoding. The output is the last layer's head-averaged
attention ``A`` (the cost volume) and head-summed logits, as a :class:`CostVolumeOutput`.
"""

from __future__ import annotations

import logging
from dataclasses import replace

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
from depthformer.ops.folding import fold_weights
from depthformer.ops.reference import sample_candidates

logger = logging.getLogger(__name__)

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
        params: AttentionParams | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor | None] | tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Apply the layer.

        Args:
            t: (B, P, C) target tokens, P = h·w row-major.
            source: context view or candidate volume.
            backend: see :func:`~depthformer.ops.epipolar_cross_attention`.
            return_logits: also return the (B, P, D) head-summed logits.
            need_attention: False: attn and logits come back as None (a layer whose attention
                nobody reads; the fused backends then skip it).
            params: :meth:`params` prepared by the caller (:meth:`folded_params`), or ``None``.

        Returns:
            t_out: (B, P, C); attn: (B, P, D) head-averaged attention; [logits: (B, P, D)].
        """
        params = self.params() if params is None else params
        return epipolar_cross_attention(
            t, source, params, backend=backend, return_logits=return_logits, need_attention=need_attention
        )

    def folded_params(self, device_type: str) -> AttentionParams:
        """:meth:`params` with their fused form folded once (:func:`~depthformer.ops.folding.fold_weights`),
        as the op will see them under the current autocast state of ``device_type``: for a caller
        that runs the layer on many chunks of pixels."""
        params = self.params()
        dtype = torch.get_autocast_dtype(device_type) if torch.is_autocast_enabled(device_type) else None
        return replace(params, folded=fold_weights(params, dtype))


SDPA_ALIGNMENT = 8  # head widths the fused CUDA SDPA kernels take in fp32 (4) and bf16/fp16 (8)


def aligned_sdpa(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor, pad: bool) -> torch.Tensor:
    """``scaled_dot_product_attention`` with the head width zero-padded to :data:`SDPA_ALIGNMENT`.

    On CUDA the memory-efficient kernel (the one that takes a mask) needs a head width divisible
    by 4 in fp32 and by 8 in bf16; otherwise SDPA falls back to its math path, which stores the
    whole (N, H, D, D) attention matrix (C = 48 with 8 heads: width 6). Zeros added to q, k and v
    change no dot product and no output, and the scale stays that of the true width.

    Args:
        q, k, v: (N, H, D, C_h); mask: bool, broadcastable to (N, H, D, D), True = attend.
        pad: pad a width that is not a multiple of :data:`SDPA_ALIGNMENT` (False: plain SDPA).

    Returns:
        (N, H, D, C_h).
    """
    width = q.shape[-1]
    extra = -width % SDPA_ALIGNMENT if pad else 0
    if extra == 0:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    q, k, v = (F.pad(t, (0, extra)) for t in (q, k, v))
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, scale=width**-0.5)[..., :width]


class CandidateSelfAttention(nn.Module):
    """``X ← X + MHA(LN_s(X))`` among the D candidates of each pixel (paper §3.2).

    Invalid candidates are masked as keys and keep their value; a pixel without any valid
    candidate is not updated. Pixels are independent: :class:`EpipolarTransformer` runs it on
    one chunk of pixels at a time.

    Args:
        channels: C.
        heads: attention heads, dividing C (the paper uses 8).
    """

    def __init__(self, channels: int, heads: int = 8) -> None:
        super().__init__()
        _check_heads("CandidateSelfAttention", channels, heads)
        self.heads = heads
        self.norm = nn.LayerNorm(channels)
        self.qkv = nn.Linear(channels, 3 * channels)
        self.out = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """Refine a candidate volume.

        Args:
            x: (B, P, D, C) candidates; valid: (B, P, D) bool.

        Returns:
            (B, P, D, C) refined candidates.
        """
        B, P, D, C = x.shape
        N, H = B * P, self.heads
        flat_x, flat_valid = x.reshape(N, D, C), valid.reshape(N, D)  # pixels are independent
        qkv = self.qkv(self.norm(flat_x)).reshape(N, D, 3, H, C // H)
        qkv = qkv.permute(2, 0, 3, 1, 4)  # (N, D, 3, H, C_h) → (3, N, H, D, C_h)
        q, k, v = qkv.unbind(0)
        # A pixel without valid keys would give NaN rows; let it attend to everything, then
        # drop its update below.
        keys = flat_valid | ~flat_valid.any(dim=-1, keepdim=True)  # (N, D)
        mixed = aligned_sdpa(q, k, v, keys[:, None, None, :], pad=q.is_cuda)  # (N, H, D, C_h)
        update = self.out(mixed.transpose(1, 2).reshape(N, D, C))  # (N, H, D, C_h) → (N, D, C)
        return torch.where(flat_valid[..., None], flat_x + update, flat_x).reshape(B, P, D, C)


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


def stack_bytes_per_pixel(bins: int, channels: int, layers: int, heads: int, training: bool = True) -> int:
    """Working memory of one pixel in a chunk of the candidate stack, in bytes (an upper bound).

    One layer (a cross layer and the candidate self-attention after it) keeps at most
    :data:`VOLUMES_PER_LAYER` tensors of ``D·C`` fp32 elements per pixel (the sampled or refined
    candidates, their LayerNorm, the three projections, the attention output and its gradient in
    flight) and ``heads·D²`` fp32 attention scores (PyTorch's unfused attention path keeps them;
    the fused one keeps less). While a chunk is recomputed and differentiated (``training``),
    every layer but the last is recomputed once more in its own backward, so what outlives a layer
    is its input candidates (``D·C`` per layer), and one layer's working set exists at a time beside the
    gradients of its output and input candidates (two more volumes). Without gradients nothing
    outlives a layer. fp32 throughout, so bf16 chunks are no larger than fp32 ones. Checked
    against the peak in ``tests/models/test_attention.py``.
    """
    volumes = VOLUMES_PER_LAYER + (layers + 2 if training else 0)
    return 4 * (volumes * bins * channels + heads * bins * bins)


# See stack_bytes_per_pixel. Measured on the CPU (torch backend, tests/models/test_attention.py): a
# chunk's peak is 0.74–0.92 of the estimate in training (12–18 volumes a pixel at L = 2–6) and
# 0.57–0.70 of it without gradients.
VOLUMES_PER_LAYER = 12


def chunk_pixels(
    memory_budget_gb: float, bins: int, channels: int, layers: int, heads: int, training: bool = True
) -> int:
    """Pixels per chunk of the candidate stack whose working memory fits ``memory_budget_gb`` (≥ 1)."""
    budget = memory_budget_gb * 2**30
    return max(1, int(budget // stack_bytes_per_pixel(bins, channels, layers, heads, training)))


class EpipolarTransformer(nn.Module):
    """Stack of epipolar cross-attention layers producing the cost volume (paper §3.2).

    With ``self_attention="candidates"`` every pixel's candidate volume exists from the first
    refinement on. The whole candidate stack — sampling the candidates, every cross layer and
    every candidate self-attention — then runs one chunk of pixels at a time (pixels are
    independent), each chunk under ``torch.utils.checkpoint`` when gradients are enabled: only
    the chunk's (B·P_chunk, D, C) volumes ever exist, in the forward and, recomputed, in the
    backward, and what outlives a chunk is its (P_chunk, C) tokens and (P_chunk, D) attention.
    Inside a chunk's recomputation each layer runs under its own checkpoint, so the chunk's
    backward holds one layer's working set at a time and the chunks can be about twice as large
    for the same memory (:func:`stack_bytes_per_pixel`). The chunk is ``chunk_size``
    pixels, or what ``memory_budget_gb`` allows
    (:func:`chunk_pixels`); with neither, the layers run on all pixels at once (the unchunked
    path, the first layer sampling on the fly).

    Args:
        channels: C of the matching features (128 in the paper).
        heads: cross-attention heads N_h (8).
        layers: L cross-attention layers (6).
        self_attention: ``"candidates"`` (paper), ``"target"`` (released code) or ``"none"``.
        candidate_heads: heads of the candidate self-attention (8).
        chunk_size: pixels (over the batch) per chunk of the candidate stack; overrides
            ``memory_budget_gb``.
        memory_budget_gb: working memory of one chunk of the candidate stack, in GiB
            (:func:`stack_bytes_per_pixel`); ``None`` with ``chunk_size=None``: unchunked.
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
        chunk_size: int | None = None,
        memory_budget_gb: float | None = None,
        backend: str | None = None,
    ) -> None:
        super().__init__()
        if self_attention not in SELF_ATTENTION_MODES:
            raise ValueError(f"self_attention: expected one of {SELF_ATTENTION_MODES}, got {self_attention!r}")
        if layers < 1:
            raise ValueError(f"layers: expected >= 1, got {layers}")
        if chunk_size is not None and chunk_size < 1:
            raise ValueError(f"chunk_size: expected a positive int or None, got {chunk_size}")
        if memory_budget_gb is not None and not memory_budget_gb > 0:
            raise ValueError(f"memory_budget_gb: expected a positive number or None, got {memory_budget_gb}")
        _check_heads("EpipolarTransformer", channels, heads)
        self.channels, self.self_attention, self.backend = channels, self_attention, backend
        self.candidate_heads = candidate_heads
        self.chunk_size, self.memory_budget_gb = chunk_size, memory_budget_gb
        # Pixels per chunk of the last forward pass (None: unchunked), for logs and benchmarks.
        self.last_chunk_pixels: int | None = None
        self._reported: set[tuple[int, int]] = set()
        self.cross = nn.ModuleList(EpipolarCrossAttention(channels, heads) for _ in range(layers))
        self.candidate_refine = nn.ModuleList()
        self.target_refine = nn.ModuleList()
        if self_attention == "candidates":
            self.candidate_refine.extend(
                CandidateSelfAttention(channels, candidate_heads) for _ in range(layers - 1)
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

    def chunk_for(self, pixels: int, bins: int, training: bool = True) -> int | None:
        """Pixels per chunk of the candidate stack for ``pixels`` = B·P pixels of D = ``bins``
        candidates, with gradients (``training``) or without (None: unchunked, or no candidate
        stack)."""
        if not self.candidate_refine:
            return None
        if self.chunk_size is not None:
            return self.chunk_size
        if self.memory_budget_gb is None:
            return None
        layers, heads = len(self.cross), self.candidate_heads
        return chunk_pixels(self.memory_budget_gb, bins, self.channels, layers, heads, training)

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
        D = source.num_bins
        t = target_features.flatten(2).transpose(1, 2)  # (B, C, h, w) → (B, P, C)
        training = torch.is_grad_enabled()
        chunk = self.chunk_for(B * h * w, D, training)
        self.last_chunk_pixels = chunk
        if chunk is None or B * h * w == 0:  # (an empty batch has no chunks to concatenate)
            t, attn, logits, valid = self._layers(t, source, backend)
        else:
            self._report(B * h * w, chunk, D, training)
            t, attn, logits, valid = self._chunked_stack(t, source, backend, chunk)

        def to_map(volume: torch.Tensor) -> torch.Tensor:
            return volume.transpose(1, 2).reshape(B, D, h, w)  # (B, P, D) → (B, D, P) → (B, D, h, w)

        return CostVolumeOutput(
            attention=to_map(attn),
            logits=to_map(logits),
            valid=to_map(valid),
            tokens=t.transpose(1, 2).reshape(B, C, h, w),  # (B, P, C) → (B, C, h, w)
        )

    def _report(self, pixels: int, chunk: int, bins: int, training: bool) -> None:
        key = (pixels, chunk)
        if key in self._reported or torch.compiler.is_compiling():
            return
        self._reported.add(key)
        layers, heads = len(self.cross), self.candidate_heads
        per_pixel = stack_bytes_per_pixel(bins, self.channels, layers, heads, training)
        logger.info(
            "candidate stack %s: %d pixels in %d chunk(s) of %d (memory budget %s GiB, ~%.2f MiB per pixel)",
            "with gradients" if training else "without gradients", pixels, -(-pixels // chunk), chunk,
            self.memory_budget_gb, per_pixel / 2**20,
        )  # fmt: skip

    def _layers(
        self, t: torch.Tensor, source: EpipolarSource, backend: str | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The unchunked path: every layer on all pixels; (B, P, C), (B, P, D) ×2, (B, P, D) bool."""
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
        return t, attn, logits, valid

    def _chunked_stack(
        self, t: torch.Tensor, source: EpipolarSource, backend: str | None, chunk: int
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The candidate stack one chunk of ``chunk`` pixels (of all B·P) at a time; as :meth:`_layers`."""
        B, P, C = t.shape
        uv, valid = epipolar_coordinates(source)  # (B, P, D, 2), (B, P, D): no gradient, O(P·D)
        D = valid.shape[-1]
        flat_t = t.reshape(1, B * P, C)  # pixels of every sample in one row: they are independent
        flat_uv, flat_valid = uv.reshape(1, B * P, D, 2), valid.reshape(1, B * P, D)
        # One chunk of everything needs no recomputation: nothing else would be freed by it.
        recompute = torch.is_grad_enabled() and chunk < B * P
        # Folded once for every chunk (their gradients add up over the chunks, then reach the weights).
        params = [cross.folded_params(t.device.type) for cross in self.cross]
        outputs = []
        for start in range(0, B * P, chunk):
            stop = min(start + chunk, B * P)
            args = (flat_t[:, start:stop], source.context, flat_uv[:, start:stop], flat_valid[:, start:stop],
                    start, P, backend, recompute, params)  # fmt: skip
            if recompute:  # nothing in the stack is random: no RNG state to keep for the recomputation
                outputs.append(
                    checkpoint(self._stack_chunk, *args, use_reentrant=False, preserve_rng_state=False)
                )
            else:
                outputs.append(self._stack_chunk(*args))
        t_out, attn, logits = (torch.cat(parts, dim=1).reshape(B, P, -1) for parts in zip(*outputs))
        return t_out, attn, logits, valid

    def _stack_chunk(
        self, t: torch.Tensor, context: torch.Tensor, uv: torch.Tensor, valid: torch.Tensor,
        start: int, P: int, backend: str | None, recompute_layers: bool = False,
        params: list[AttentionParams] | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sampling and every layer for the N pixels ``start … start+N−1`` of all B·P.

        Args:
            t: (1, N, C) tokens; context: (B, C, h, w); uv: (1, N, D, 2) their candidates'
                coordinates; valid: (1, N, D); P: pixels per sample (pixel ``n`` of the flat
                row belongs to sample ``n // P``); recompute_layers: run each layer under
                ``torch.utils.checkpoint`` (the chunk's own recomputation does), so that its
                backward holds one layer's working set, not all of them; params: each cross
                layer's :meth:`EpipolarCrossAttention.folded_params`, or ``None``.

        Returns:
            (1, N, C) tokens, (1, N, D) attention and logits of the last layer.
        """  # fmt: skip
        N = t.shape[1]
        parts = []
        for b in range(start // P, (start + N - 1) // P + 1):  # the samples this chunk covers
            lo, hi = max(start, b * P) - start, min(start + N, (b + 1) * P) - start
            parts.append(sample_candidates(context[b : b + 1], uv[:, lo:hi]))  # (1, hi−lo, D, C)
        x = (parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)).contiguous()  # (1, N, D, C)
        for index in range(len(self.cross)):
            args = (index, t, x, valid, backend, None if params is None else params[index])
            if recompute_layers:  # only the layer's inputs outlive it; recomputed in its backward
                t, x, attn, logits = checkpoint(
                    self._stack_layer, *args, use_reentrant=False, preserve_rng_state=False
                )
            else:
                t, x, attn, logits = self._stack_layer(*args)
        return t, attn, logits

    def _stack_layer(
        self, index: int, t: torch.Tensor, x: torch.Tensor, valid: torch.Tensor, backend: str | None,
        params: AttentionParams | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """Cross layer ``index`` on a chunk's (1, N, C) tokens and (1, N, D, C) candidates, then the
        candidate self-attention after it (none after the last): tokens, candidates, and the
        (1, N, D) attention and logits (only the last layer's, the cost volume; else ``None``)."""
        need = index == len(self.cross) - 1
        t, attn, logits = self.cross[index](
            t, CandidateVolume(x, valid), backend=backend, return_logits=True, need_attention=need,
            params=params,
        )
        if index < len(self.candidate_refine):
            x = self.candidate_refine[index](x, valid)
        return t, x, attn, logits

"""Training-time augmentation and resizing of samples (docs/design.md: losses).

Colour jitter (brightness, contrast, saturation 0.2, hue 0.05) is drawn once per sample and
applied identically to the target and its context frames, and only to the network inputs: the
photometric loss sees the un-augmented images. A horizontal flip (probability 0.5) flips every
image, the intrinsics (``cx → W − 1 − cx``), the ground-truth depth and the ground-truth poses
(conjugation by the mirror ``diag(−1, 1, 1, 1)``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TypeVar

import numpy as np
import torch
import torch.nn.functional as F

from depthformer.data.batch import FrameBatch, FrameSample
from depthformer.geometry import flip_intrinsics, resize_intrinsics

_GRAY = torch.tensor([0.299, 0.587, 0.114])
# RGB ↔ YIQ: a hue shift is a rotation of the (I, Q) chroma plane.
_RGB_TO_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ_TO_RGB = torch.linalg.inv(_RGB_TO_YIQ)


@dataclass(frozen=True)
class Augmentation:
    """Augmentation strengths; zero disables a term.

    Attributes:
        brightness, contrast, saturation: factors drawn uniformly from ``[1 − s, 1 + s]``.
        hue: shift drawn uniformly from ``[−hue, hue]`` in turns (1 = 360°).
        flip_probability: probability of a horizontal flip.
    """

    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05
    flip_probability: float = 0.5


def color_jitter(images: torch.Tensor, rng: np.random.Generator, aug: Augmentation) -> torch.Tensor:
    """Apply one random colour jitter to a stack of frames.

    Args:
        images: (N, 3, H, W) RGB in [0, 1]; all frames get the same draw.
        rng: source of the draw.
        aug: strengths.

    Returns:
        (N, 3, H, W) jittered images clamped to [0, 1].
    """
    b, c, s = (rng.uniform(1 - v, 1 + v) for v in (aug.brightness, aug.contrast, aug.saturation))
    h = rng.uniform(-aug.hue, aug.hue)
    order = rng.permutation(4)  # torchvision applies the four terms in random order, as do we
    x = images
    gray_w = _GRAY.to(x).view(1, 3, 1, 1)
    for op in order:
        if op == 0:
            x = x * b
        elif op == 1:
            mean = (x * gray_w).sum(1, keepdim=True).mean((2, 3), keepdim=True)
            x = (x - mean) * c + mean
        elif op == 2:
            gray = (x * gray_w).sum(1, keepdim=True)
            x = (x - gray) * s + gray
        elif abs(h) > 0:
            angle = 2 * np.pi * h
            rot = torch.tensor(
                [[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]], dtype=x.dtype
            )
            M = (_YIQ_TO_RGB.to(x) @ rot.to(x) @ _RGB_TO_YIQ.to(x))  # (3, 3)
            x = torch.einsum("ij,njhw->nihw", M, x)
        x = x.clamp(0.0, 1.0)
    return x


_MIRROR = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64))

Frames = TypeVar("Frames", FrameSample, FrameBatch)


def flip_frames(frames: Frames) -> Frames:
    """Mirror a sample or a batch horizontally: images, intrinsics, ground-truth depth and poses.

    ``cx → W − 1 − cx``; ground-truth poses are conjugated by the mirror, ``T → M T M``.
    """
    W = frames.target.shape[-1]
    T_gt = frames.T_ctx_tgt_gt
    if T_gt is not None:
        M = _MIRROR.to(T_gt)
        T_gt = M @ T_gt @ M
    return replace(
        frames,
        target=frames.target.flip(-1),
        contexts=frames.contexts.flip(-1),
        target_photo=frames.target_photo.flip(-1),
        contexts_photo=frames.contexts_photo.flip(-1),
        K=flip_intrinsics(frames.K, W),
        depth_gt=None if frames.depth_gt is None else frames.depth_gt.flip(-1),
        T_ctx_tgt_gt=T_gt,
    )


def augment_sample(sample: FrameSample, rng: np.random.Generator, aug: Augmentation) -> FrameSample:
    """Random flip, then colour jitter of the network inputs only."""
    if rng.uniform() < aug.flip_probability:
        sample = flip_frames(sample)
    frames = torch.cat([sample.target[None], sample.contexts])  # (1 + N, 3, H, W)
    jittered = color_jitter(frames, rng, aug)
    return replace(sample, target=jittered[0], contexts=jittered[1:])


def resize_frames(images: torch.Tensor, K: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Resize frames and rescale their intrinsics with the pixel-centre convention (docs/design.md: geometry).

    Args:
        images: (..., 3, H, W) float images (any leading dimensions).
        K: (..., 3, 3) intrinsics at H×W.
        size: target (height, width).

    Returns:
        (..., 3, h, w) images (area interpolation when shrinking, bilinear otherwise) and K at h×w.
    """
    H, W = images.shape[-2:]
    if (H, W) == tuple(size):
        return images, K
    mode = "area" if size[0] < H and size[1] < W else "bilinear"
    kwargs = {} if mode == "area" else {"align_corners": False}
    out = F.interpolate(images.reshape(-1, *images.shape[-3:]), size=size, mode=mode, **kwargs)
    return out.reshape(*images.shape[:-2], *size), resize_intrinsics(K, (H, W), size)


def resize_batch(batch: FrameBatch, size: tuple[int, int]) -> FrameBatch:
    """``batch`` with every image (network inputs and photometric copies) resized to ``size``
    (height, width) and its intrinsics rescaled; ground-truth depth and poses are unchanged (the
    evaluation resamples depth to its own resolution)."""
    images = {}
    for name in ("target", "contexts", "target_photo", "contexts_photo"):
        images[name], K_resized = resize_frames(getattr(batch, name), batch.K, size)
    return replace(batch, K=K_resized, **images)

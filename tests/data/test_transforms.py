"""Tests of the augmentation and resizing of samples (depthformer/data/transforms.py)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from depthformer.data.batch import FrameSample
from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.data.transforms import Augmentation, augment_sample, color_jitter, flip_frames, resize_frames
from depthformer.geometry import inverse_warp
from depthformer.losses.photometric import photometric_error

CROP = 24  # columns cut from the right so that cx is off-centre and flipping K matters


@pytest.fixture(scope="module")
def pair_sample() -> tuple[FrameSample, torch.Tensor]:
    """A synthetic target/context pair with exact depth, pose and K, and its static-pixel mask."""
    seq = generate_sequence(11, SyntheticSceneSpec(height=64, width=224, num_frames=2, static_frames=0))
    images = torch.from_numpy(seq.images[..., :-CROP, :].copy()).permute(0, 3, 1, 2).float() / 255.0
    T = torch.from_numpy(seq.T_ctx_tgt(0, 1))[None].float()  # context 0, target 1
    sample = FrameSample(
        target=images[1],
        contexts=images[:1],
        target_photo=images[1],
        contexts_photo=images[:1],
        K=torch.from_numpy(seq.K).float(),
        context_offsets=(-1,),
        depth_gt=torch.from_numpy(seq.depths[1, :, :-CROP].copy())[None],
        T_ctx_tgt_gt=T,
    )
    static = torch.from_numpy(~seq.dynamic[1, :, :-CROP].copy())[None, None]
    return sample, static


def _warp_error(sample: FrameSample) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel photometric error (1, 1, H, W) of the context warped with the sample's own
    ground-truth depth, pose and K, and the in-view mask."""
    warped, valid = inverse_warp(
        sample.contexts_photo[:1], sample.depth_gt[None], sample.K[None], sample.T_ctx_tgt_gt[:1]
    )
    return photometric_error(warped, sample.target_photo[None]), valid


def _assert_samples_equal(a: FrameSample, b: FrameSample) -> None:
    for name in ("target", "contexts", "target_photo", "contexts_photo", "K", "depth_gt", "T_ctx_tgt_gt"):
        torch.testing.assert_close(getattr(a, name), getattr(b, name), rtol=0, atol=1e-6, msg=name)


def test_flip_twice_is_identity(pair_sample):
    sample, _ = pair_sample
    _assert_samples_equal(flip_frames(flip_frames(sample)), sample)
    flipped = flip_frames(sample)
    assert not torch.equal(flipped.target, sample.target)
    assert flipped.K[0, 2] == pytest.approx(sample.target.shape[-1] - 1 - sample.K[0, 2].item())


def test_flip_keeps_geometry_consistent(pair_sample):
    sample, static = pair_sample
    error, valid = _warp_error(sample)
    flipped_error, flipped_valid = _warp_error(flip_frames(sample))
    mask = valid & static
    assert mask.float().mean() > 0.5
    assert (
        error[mask].mean() < 0.08
    )  # exact geometry: interpolation and occlusion error only (identity pose: 0.16)
    # the flipped sample's error map is the mirrored error map of the original
    torch.testing.assert_close(flipped_error, error.flip(-1), atol=5e-4, rtol=0)  # rounding at edges
    assert torch.equal(flipped_valid, valid.flip(-1))
    # control: mirrored images with the un-mirrored pose and K do not fit
    images_only = replace(flip_frames(sample), K=sample.K, T_ctx_tgt_gt=sample.T_ctx_tgt_gt)
    wrong_error, _ = _warp_error(images_only)
    assert wrong_error[mask.flip(-1)].mean() > 1.5 * error[mask].mean()


def _stack_sample(image: torch.Tensor) -> FrameSample:
    contexts = torch.stack([image, image])
    return FrameSample(
        target=image,
        contexts=contexts,
        target_photo=image.clone(),
        contexts_photo=contexts.clone(),
        K=torch.eye(3),
        context_offsets=(-1, 1),
    )


def test_jitter_same_draw_for_target_and_contexts_and_photo_untouched():
    image = torch.rand(3, 24, 40, generator=torch.Generator().manual_seed(0))
    sample = _stack_sample(image)
    aug = Augmentation(flip_probability=0.0)
    out = augment_sample(sample, np.random.default_rng(1), aug)
    assert not torch.allclose(out.target, image, atol=1e-3)  # jitter did something
    for n in range(2):  # identical inputs → identical outputs: one draw for all frames
        torch.testing.assert_close(out.contexts[n], out.target, atol=0, rtol=0)
    torch.testing.assert_close(out.target_photo, image, atol=0, rtol=0)
    torch.testing.assert_close(out.contexts_photo, torch.stack([image, image]), atol=0, rtol=0)
    other = augment_sample(sample, np.random.default_rng(2), aug)
    assert not torch.allclose(other.target, out.target, atol=1e-3)
    again = augment_sample(sample, np.random.default_rng(1), aug)
    torch.testing.assert_close(again.target, out.target, atol=0, rtol=0)


def test_zero_jitter_is_identity():
    images = torch.rand(2, 3, 8, 12, generator=torch.Generator().manual_seed(3))
    zero = Augmentation(brightness=0, contrast=0, saturation=0, hue=0, flip_probability=0)
    torch.testing.assert_close(
        color_jitter(images, np.random.default_rng(0), zero), images, atol=1e-6, rtol=0
    )


def _blob(height: int, width: int, u0: float, v0: float, sigma: float = 2.5) -> torch.Tensor:
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float64), torch.arange(width, dtype=torch.float64), indexing="ij"
    )
    g = torch.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * sigma**2))
    return g.expand(3, height, width)[None].float()  # (1, 3, H, W)


def _centroid(image: torch.Tensor) -> tuple[float, float]:
    w = image[0, 0].double()
    v, u = torch.meshgrid(
        torch.arange(w.shape[0], dtype=torch.float64),
        torch.arange(w.shape[1], dtype=torch.float64),
        indexing="ij",
    )
    return float((w * u).sum() / w.sum()), float((w * v).sum() / w.sum())


@pytest.mark.parametrize("size", [(30, 50), (45, 75), (120, 200), (60, 130)])
def test_resize_frames_keeps_projections_consistent(size):
    H, W = 60, 100
    K = torch.tensor([[80.0, 0.0, 47.3], [0.0, 78.0, 31.9], [0.0, 0.0, 1.0]], dtype=torch.float64)
    X = torch.tensor([0.35, -0.2, 4.0], dtype=torch.float64)  # a point in the camera frame, metres

    def project(K: torch.Tensor) -> tuple[float, float]:
        x = K @ X
        return float(x[0] / x[2]), float(x[1] / x[2])

    u0, v0 = project(K)
    resized, K_new = resize_frames(_blob(H, W, u0, v0, sigma=4.0), K, size)
    assert resized.shape[-2:] == size
    u1, v1 = project(K_new)
    cu, cv = _centroid(resized)
    assert cu == pytest.approx(u1, abs=0.03) and cv == pytest.approx(v1, abs=0.03)
    # the rescaled intrinsics put it there, not a naive ``c · s`` rescaling (off by (s − 1)/2 px)
    sx = size[1] / W
    assert abs(cu - u0 * sx) > 0.1 or abs(sx - 1) < 0.2


def test_resize_frames_same_size_is_noop():
    images = torch.rand(2, 3, 10, 16)
    K = torch.eye(3)
    out, K_out = resize_frames(images, K, (10, 16))
    assert out is images and K_out is K


def test_resize_batch_resizes_every_image_and_the_intrinsics_alike():
    from depthformer.data.batch import FrameBatch
    from depthformer.data.transforms import resize_batch

    B, N, H, W = 2, 2, 12, 20
    K = torch.tensor([[18.0, 0.0, 9.7], [0.0, 17.0, 5.6], [0.0, 0.0, 1.0]]).repeat(B, 1, 1)
    batch = FrameBatch(
        target=torch.rand(B, 3, H, W), contexts=torch.rand(B, N, 3, H, W), target_photo=torch.rand(B, 3, H, W),
        contexts_photo=torch.rand(B, N, 3, H, W), K=K, context_offsets=(-1, 1),
        matching_augmented=torch.zeros(B, dtype=torch.bool), depth_gt=torch.rand(B, 1, H, W),
    )
    out = resize_batch(batch, (6, 10))
    for name in ("target", "target_photo"):
        assert torch.allclose(getattr(out, name), torch.nn.functional.avg_pool2d(getattr(batch, name), 2))
    for name in ("contexts", "contexts_photo"):
        pooled = torch.nn.functional.avg_pool2d(getattr(batch, name).flatten(0, 1), 2).unflatten(0, (B, N))
        assert torch.allclose(getattr(out, name), pooled)
    for b in range(B):  # each sample's intrinsics as one frame's
        assert torch.allclose(out.K[b], resize_frames(batch.target[b : b + 1], K[b], (6, 10))[1])
    assert out.K[0, 0, 2] == pytest.approx((9.7 + 0.5) / 2 - 0.5)
    assert out.depth_gt is batch.depth_gt

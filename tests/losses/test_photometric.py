"""Tests of the photometric reprojection loss (docs/design.md: losses) on exact synthetic geometry."""

from __future__ import annotations

import pytest
import torch

from depthformer.data.synthetic import SyntheticSceneSpec, SyntheticSequence, generate_sequence
from depthformer.geometry import euler_to_matrix
from depthformer.losses.photometric import (
    identity_reprojection_error,
    masked_mean,
    photometric_error,
    reprojection_losses,
    ssim_dissimilarity,
    upsample_depth,
)
from depthformer.losses import photometric
from depthformer.testing import saved_tensor_bytes


@pytest.fixture(scope="module")
def sequence() -> SyntheticSequence:
    # 8 frames: moving camera for frames 0-5, then a static stretch (identical poses) 5-7.
    return generate_sequence(0, SyntheticSceneSpec(height=64, width=192, num_frames=8, static_frames=3))


def _views(seq: SyntheticSequence, tgt: int, ctxs: tuple[int, ...]) -> dict[str, torch.Tensor]:
    """Target, contexts, exact depth, K and poses of one target frame as a batch of 1."""
    images = torch.from_numpy(seq.images).permute(0, 3, 1, 2).float() / 255.0
    return {
        "target": images[tgt][None],
        "contexts": images[list(ctxs)][None],
        "depth": torch.from_numpy(seq.depths[tgt])[None, None],
        "K": torch.from_numpy(seq.K).float()[None],
        "T": torch.stack([torch.from_numpy(seq.T_ctx_tgt(c, tgt)).float() for c in ctxs])[None],
        "static": ~torch.from_numpy(seq.dynamic[tgt])[None, None],
    }


def _static_loss(v: dict[str, torch.Tensor], depth: torch.Tensor, T: torch.Tensor) -> float:
    result = reprojection_losses(v["target"], v["contexts"], depth, v["K"], T, automask=False)
    return masked_mean(result.loss, result.mask & v["static"]).item()


def test_ssim_of_identical_images_is_zero_and_positive_with_noise() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 16, 20, generator=g)
    assert torch.equal(ssim_dissimilarity(x, x), torch.zeros_like(x))
    noisy = (x + 0.1 * torch.randn(x.shape, generator=g)).clamp(0, 1)
    d = ssim_dissimilarity(x, noisy)
    assert d.shape == x.shape
    assert d.min() >= 0 and d.max() <= 1
    assert d.mean() > 0.01


def test_photometric_error_mixes_ssim_and_l1() -> None:
    g = torch.Generator().manual_seed(1)
    x, y = torch.rand(2, 2, 3, 8, 8, generator=g)
    l1 = (x - y).abs().mean(1, keepdim=True)
    ssim = ssim_dissimilarity(x, y).mean(1, keepdim=True)
    assert torch.allclose(photometric_error(x, y, alpha=0.0), l1)
    assert torch.allclose(photometric_error(x, y, alpha=0.85), 0.85 * ssim + 0.15 * l1)
    assert photometric_error(x, x).abs().max() == 0


def test_upsample_depth() -> None:
    depth = torch.full((2, 1, 4, 6), 3.0)
    assert upsample_depth(depth, (4, 6)) is depth
    up = upsample_depth(depth, (16, 24))
    assert up.shape == (2, 1, 16, 24) and torch.allclose(up, torch.full_like(up, 3.0))
    with pytest.raises(ValueError, match="depth"):
        upsample_depth(torch.ones(2, 3, 4, 4), (8, 8))


def test_exact_geometry_beats_perturbed_depth_and_pose(sequence: SyntheticSequence) -> None:
    v = _views(sequence, 2, (1, 3))
    exact = _static_loss(v, v["depth"], v["T"])
    scaled_depth = _static_loss(v, v["depth"] * 1.3, v["T"])
    T_shift = v["T"].clone()
    T_shift[:, :, 0, 3] += 0.2  # 20 cm sideways
    T_rot = v["T"].clone()
    T_rot[:, :, :3, :3] = euler_to_matrix(torch.tensor([0.0, 0.02, 0.0])) @ T_rot[:, :, :3, :3]
    identity = identity_reprojection_error(v["target"], v["contexts"], noise=0.0).min(1, keepdim=True).values
    identity_level = masked_mean(identity, v["static"]).item()
    assert exact < 0.8 * scaled_depth
    assert exact < 0.5 * _static_loss(v, v["depth"], T_shift)
    assert exact < 0.5 * _static_loss(v, v["depth"], T_rot)
    # Near the floor left by resampling the textures: far below the static-camera error.
    assert exact < 0.4 * identity_level
    assert exact < 0.05


def test_exact_geometry_at_lower_resolution_is_upsampled(sequence: SyntheticSequence) -> None:
    v = _views(sequence, 2, (1, 3))
    low = torch.nn.functional.interpolate(v["depth"], size=(16, 48), mode="bilinear", align_corners=False)
    result = reprojection_losses(v["target"], v["contexts"], low, v["K"], v["T"])
    assert result.loss.shape == (1, 1, 64, 192) and result.warped.shape == (1, 2, 3, 64, 192)
    assert masked_mean(result.loss, result.mask & v["static"]) < 0.6 * _static_loss(v, low * 1.3, v["T"])


def test_automask_excludes_static_frame_pair(sequence: SyntheticSequence) -> None:
    v = _views(sequence, 6, (5, 7))  # static stretch: identical poses
    assert torch.allclose(v["T"], torch.eye(4).expand_as(v["T"]), atol=1e-6)
    result = reprojection_losses(v["target"], v["contexts"], v["depth"], v["K"], v["T"])
    kept_static = (result.mask & v["static"]).sum().item()
    assert kept_static <= 0.01 * v["static"].sum().item()
    seen_static = ~result.out_of_view & v["static"]
    assert result.automasked[seen_static].float().mean() > 0.99


def test_automask_excludes_context_equal_to_target() -> None:
    g = torch.Generator().manual_seed(2)
    target = torch.rand(2, 3, 24, 32, generator=g)
    contexts = target[:, None].expand(2, 2, 3, 24, 32)
    depth = 1.0 + 9.0 * torch.rand(2, 1, 24, 32, generator=g)
    K = torch.tensor([[30.0, 0, 15.5], [0, 30.0, 11.5], [0, 0, 1]]).expand(2, 3, 3)
    T = torch.eye(4).expand(2, 2, 4, 4)
    result = reprojection_losses(target, contexts, depth, K, T, generator=g)
    assert result.mask.float().mean() < 0.01
    unmasked = reprojection_losses(target, contexts, depth, K, T, automask=False)
    assert unmasked.mask.float().mean() > 0.9  # the automask, not out-of-view, did it


def test_out_of_view_pixels_are_masked(sequence: SyntheticSequence) -> None:
    v = _views(sequence, 2, (1, 3))
    T_far = v["T"][:, :1].clone()
    T_far[:, :, 0, 3] += 20.0  # 20 m sideways: near pixels leave the image
    result = reprojection_losses(v["target"], v["contexts"][:, :1], v["depth"], v["K"], T_far)
    invalid = ~result.valid[:, 0]
    assert invalid.float().mean() > 0.2
    assert torch.equal(result.out_of_view, invalid)
    assert not (result.mask & invalid).any()
    assert (result.loss[invalid] == 0).all()

    # With a second context that sees those pixels, it wins there.
    both = reprojection_losses(
        v["target"], v["contexts"], v["depth"], v["K"], torch.cat([T_far, v["T"][:, 1:]], dim=1)
    )
    seen_by_second = invalid & both.valid[:, 1]
    assert seen_by_second.any()
    assert (both.winner[seen_by_second] == 1).all()
    assert not both.out_of_view[seen_by_second].any()


def test_gradients_reach_depth_and_pose(sequence: SyntheticSequence) -> None:
    v = _views(sequence, 2, (1, 3))
    depth = (v["depth"] * 1.1).requires_grad_()
    T = v["T"].clone().requires_grad_()
    result = reprojection_losses(v["target"], v["contexts"], depth, v["K"], T)
    result.masked_mean().backward()
    assert depth.grad.abs().sum() > 0 and torch.isfinite(depth.grad).all()
    assert T.grad[:, :, :3, :].abs().sum() > 0


def test_recomputed_error_keeps_values_and_gradients_for_less_memory(
    sequence: SyntheticSequence, monkeypatch: pytest.MonkeyPatch
) -> None:
    v = _views(sequence, 2, (1, 3))

    def kept(fn, *args, **kwargs):  # the error kept for the backward, as without checkpointing
        return fn(*args)

    runs = []
    for wrapper in (kept, photometric.checkpoint):
        monkeypatch.setattr(photometric, "checkpoint", wrapper)
        depth = (v["depth"] * 1.1).requires_grad_()
        T = v["T"].clone().requires_grad_()
        torch.manual_seed(0)  # the auto-mask's identity noise
        with saved_tensor_bytes() as saved:
            result = reprojection_losses(v["target"], v["contexts"], depth, v["K"], T)
        result.masked_mean().backward()
        runs.append((result.loss.detach(), saved["bytes"], depth.grad, T.grad))
    (loss_a, saved_a, depth_a, pose_a), (loss_b, saved_b, depth_b, pose_b) = runs
    torch.testing.assert_close(loss_b, loss_a, rtol=0, atol=0)
    torch.testing.assert_close(depth_b, depth_a)
    torch.testing.assert_close(pose_b, pose_a)
    # The SSIM's maps are half of what the term saves here (the warp's grid and masks are the rest).
    assert saved_b < 0.6 * saved_a, (saved_a, saved_b)


def test_shape_errors_name_the_argument() -> None:
    target = torch.rand(1, 3, 8, 8)
    contexts = torch.rand(1, 2, 3, 8, 8)
    K = torch.eye(3)[None]
    with pytest.raises(ValueError, match="T_ctx_tgt"):
        reprojection_losses(target, contexts, torch.ones(1, 1, 8, 8), K, torch.eye(4).expand(1, 3, 4, 4))
    with pytest.raises(ValueError, match="contexts_photo"):
        reprojection_losses(
            target, contexts[:, :, :, :4], torch.ones(1, 1, 8, 8), K, torch.eye(4).expand(1, 2, 4, 4)
        )

"""Tests of the depth hints from the cost volume (depthformer.losses.hints) on synthetic frames
with exact depth and motion; their place in the objective is tested in test_objective.py."""

from __future__ import annotations

import pytest
import torch

from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.losses.hints import hint_error_map, hint_loss, hint_mask

B, H, W = 2, 64, 192


@pytest.fixture(scope="module")
def frames() -> dict[str, torch.Tensor]:
    """Targets 2 and 3 of a synthetic drive: images, contexts t−1 and t+1, true depth and poses."""
    seq = generate_sequence(1, SyntheticSceneSpec(height=H, width=W, num_frames=5, static_frames=0))
    images = torch.from_numpy(seq.images).permute(0, 3, 1, 2).float() / 255.0
    targets = [2, 3]
    return {
        "target": images[targets],
        "contexts": torch.stack([images[[t - 1, t + 1]] for t in targets]),
        "depth": torch.from_numpy(seq.depths[targets]).float()[:, None],
        "K": torch.from_numpy(seq.K).float().expand(B, 3, 3).contiguous(),
        "T": torch.stack(
            [torch.stack([torch.from_numpy(seq.T_ctx_tgt(t + o, t)).float() for o in (-1, 1)]) for t in targets]
        ),
    }


def _mask(f: dict[str, torch.Tensor], depth: torch.Tensor, hint: torch.Tensor, min_shift: float = 1.0) -> torch.Tensor:
    return hint_mask(f["target"], f["contexts"], depth, hint, f["K"], f["T"], 0, min_shift)


def test_the_true_depth_is_a_hint_where_a_wrong_depth_moves_the_warp(frames) -> None:
    truth = frames["depth"]
    wrong = truth * 3.0
    mask = _mask(frames, wrong, truth)
    assert mask.shape == (B, 1, H, W) and mask.dtype == torch.bool
    assert mask.float().mean() > 0.3  # the truth warps better wherever the textured scene moves
    # A hint is never better than itself, and nothing is decided below an impossible shift.
    assert not _mask(frames, truth, truth).any()
    assert not _mask(frames, wrong, truth, min_shift=1e6).any()
    # The shift test alone: with a zero shift more pixels qualify, never fewer.
    assert (_mask(frames, wrong, truth, min_shift=0.0) | ~mask).all()
    # The mask is what the two error maps say where both are finite.
    own = hint_error_map(frames["target"], frames["contexts"], wrong, frames["K"], frames["T"])
    hint = hint_error_map(frames["target"], frames["contexts"], truth, frames["K"], frames["T"])
    assert (mask <= (hint < own)).all()
    with pytest.raises(ValueError, match="min_shift"):
        _mask(frames, wrong, truth, min_shift=-1.0)


def test_hint_loss_is_the_masked_log_error_over_the_image_and_teaches_only_the_depth() -> None:
    g = torch.Generator().manual_seed(0)
    depth = (2.0 + torch.rand(B, 1, H // 2, W // 2, generator=g)).requires_grad_()
    hint = (2.0 + torch.rand(B, 1, H, W, generator=g)).requires_grad_()
    mask = torch.rand(B, 1, H, W, generator=g) > 0.7
    value = hint_loss(depth, hint, mask)
    up = torch.nn.functional.interpolate(depth.detach(), size=(H, W), mode="bilinear", align_corners=False)
    expected = ((up.log() - hint.detach().log()).abs() * mask).sum() / mask.numel()
    assert value.item() == pytest.approx(expected.item(), rel=1e-5)
    value.backward()
    assert hint.grad is None and depth.grad is not None and depth.grad.abs().sum() > 0
    assert hint_loss(depth, hint.detach(), torch.zeros_like(mask)).item() == 0.0

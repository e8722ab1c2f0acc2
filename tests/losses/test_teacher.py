"""Tests of the ManyDepth teacher–student terms (paper §3.4)."""

from __future__ import annotations


import pytest
import torch

from depthformer.losses.teacher import l1_to_teacher, unreliable_matching_mask

B, h, w, H, W = 2, 4, 6, 16, 24


def _inputs() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    teacher = torch.full((B, 1, H, W), 10.0)
    high_response = torch.full((B, 1, h, w), 10.0)
    valid = torch.ones(B, 1, h, w, dtype=torch.bool)
    augmented = torch.zeros(B, dtype=torch.bool)
    return high_response, teacher, valid, augmented


def test_agreeing_matching_is_reliable() -> None:
    hr, teacher, valid, aug = _inputs()
    hr[0, 0, 0, 0] = 19.0  # ×1.9
    hr[1, 0, 0, 0] = 5.5  # ×1/1.82
    mask = unreliable_matching_mask(hr, teacher, valid, aug)
    assert mask.shape == (B, 1, H, W) and mask.dtype == torch.bool
    assert not mask.any()


def test_disagreement_beyond_ratio_flags_the_covered_pixels() -> None:
    hr, teacher, valid, aug = _inputs()
    hr[0, 0, 1, 2] = 25.0  # ×2.5, too far
    hr[1, 0, 3, 5] = 4.0  # ×1/2.5, too near
    mask = unreliable_matching_mask(hr, teacher, valid, aug, ratio=2.0)
    expected = torch.zeros(B, 1, H, W, dtype=torch.bool)
    expected[0, 0, 4:8, 8:12] = True  # a matching cell covers 4×4 full-resolution pixels
    expected[1, 0, 12:16, 20:24] = True
    assert torch.equal(mask, expected)
    assert not unreliable_matching_mask(hr, teacher, valid, aug, ratio=3.0).any()


def test_ratio_test_only_on_the_tested_cells() -> None:
    hr, teacher, valid, aug = _inputs()
    hr[0, 0, 1, 2] = 25.0  # disagrees, tested
    hr[1, 0, 3, 5] = 4.0  # disagrees, not tested
    valid[1, 0, 0, 0] = False  # no candidate: unreliable whether tested or not
    tested = torch.zeros(B, 1, h, w, dtype=torch.bool)
    tested[0, 0, 1, 2] = True
    mask = unreliable_matching_mask(hr, teacher, valid, aug, tested=tested)
    expected = torch.zeros(B, 1, H, W, dtype=torch.bool)
    expected[0, 0, 4:8, 8:12] = True
    expected[1, 0, 0:4, 0:4] = True
    assert torch.equal(mask, expected)
    with pytest.raises(ValueError, match="tested"):
        unreliable_matching_mask(hr, teacher, valid, aug, tested=tested[:, :, :1])


def test_matching_augmented_flags_the_whole_image() -> None:
    hr, teacher, valid, aug = _inputs()
    aug[1] = True
    mask = unreliable_matching_mask(hr, teacher, valid, aug)
    assert mask[1].all() and not mask[0].any()


def test_no_valid_candidate_flags() -> None:
    hr, teacher, valid, aug = _inputs()
    valid[0, 0, 2, 3] = False
    mask = unreliable_matching_mask(hr, teacher, valid, aug)
    assert mask[0, 0, 8:12, 12:16].all()
    assert mask.sum() == 16


def test_mask_checks_shapes() -> None:
    hr, teacher, valid, aug = _inputs()
    with pytest.raises(ValueError, match="matching_augmented"):
        unreliable_matching_mask(hr, teacher, valid, aug[:1])
    with pytest.raises(ValueError, match="matching_valid"):
        unreliable_matching_mask(hr, teacher, valid[..., :3], aug)


def test_l1_to_teacher_averages_over_mask_without_teacher_gradient() -> None:
    depth = torch.full((B, 1, h, w), 4.0, requires_grad=True)
    teacher = torch.full((B, 1, H, W), 10.0, requires_grad=True)
    mask = torch.zeros(B, 1, H, W, dtype=torch.bool)
    mask[0, 0, :4, :4] = True
    loss = l1_to_teacher(depth, teacher, mask, mean_over="mask")
    assert torch.isclose(loss, torch.tensor(6.0))
    loss.backward()
    assert teacher.grad is None
    assert depth.grad[0, 0, 0, 0] < 0 and depth.grad[1].abs().sum() == 0


def test_l1_to_teacher_over_the_image_weighs_each_pixel_as_the_photometric_mean_does() -> None:
    """ManyDepth's reading: the masked error averaged over all pixels, so the term scales with
    the mask's size, where the masked mean stays 6 m however few pixels are masked."""
    depth = torch.full((B, 1, h, w), 4.0, requires_grad=True)
    teacher = torch.full((B, 1, H, W), 10.0)
    for pixels in (4, 16):
        mask = torch.zeros(B, 1, H, W, dtype=torch.bool)
        mask.view(-1)[:pixels] = True
        loss = l1_to_teacher(depth, teacher, mask)
        assert torch.isclose(loss, torch.tensor(6.0 * pixels / mask.numel()))
        assert torch.isclose(l1_to_teacher(depth, teacher, mask, mean_over="mask"), torch.tensor(6.0))
    with pytest.raises(ValueError, match="mean_over"):
        l1_to_teacher(depth, teacher, mask, mean_over="pixels")


def test_l1_to_teacher_is_zero_for_empty_mask() -> None:
    depth = torch.rand(B, 1, H, W, requires_grad=True)
    loss = l1_to_teacher(depth, torch.rand(B, 1, H, W), torch.zeros(B, 1, H, W, dtype=torch.bool))
    assert loss == 0 and loss.requires_grad

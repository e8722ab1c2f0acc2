"""The cost volume's photometric loss: a plane sweep with a known answer, the expected excess
error, its gradient over every bin, and its place in the objective."""

from __future__ import annotations

import math

import pytest
import torch

from depthformer.losses.photometric import OUT_OF_VIEW_ERROR
from depthformer.losses.volume import expected_photometric_error, photometric_volume


def _stereo_pair(shift: int = 2, f: float = 20.0, H: int = 16, W: int = 32):
    """A textured target and a context that is the target moved ``shift`` px left, with the
    sideways camera motion that explains it at depth ``d* = 4 m``."""
    gen = torch.Generator().manual_seed(0)
    target = torch.rand(1, 3, H, W, generator=gen)
    context = torch.roll(target, shifts=-shift, dims=-1)  # context[u] = target[u + shift]
    K = torch.tensor([[f, 0.0, W / 2 - 0.5], [0.0, f, H / 2 - 0.5], [0.0, 0.0, 1.0]])[None]
    depth = 4.0
    T = torch.eye(4)[None, None].clone()
    T[..., 0, 3] = -shift * depth / f  # u' = u + f·t_x/d = u − shift at d = 4 m
    return target, context[:, None], K, T, depth


def test_plane_sweep_finds_the_depth_of_a_known_shift():
    target, contexts, K, T, depth = _stereo_pair()
    bins = torch.tensor([[1.0, 2.0, 4.0, 8.0, 16.0]])
    error = photometric_volume(target, contexts, K, T, bins, (4, 8), chunk=2)  # chunks of 2 and 1
    assert error.shape == (1, 5, 4, 8)
    interior = error[0, :, :, 1:-1]  # columns away from the rolled-in border
    assert (interior.argmin(dim=0) == 2).all()  # the 4 m bin everywhere
    assert interior[2].max() < 1e-4


def test_plane_sweep_marks_out_of_view_pixels():
    target, contexts, K, T, _ = _stereo_pair()
    bins = torch.tensor([[0.05]])  # a 160 px shift: nothing lands inside the context
    error = photometric_volume(target, contexts, K, T, bins, (4, 8))
    assert torch.allclose(error, torch.full_like(error, OUT_OF_VIEW_ERROR))


def test_plane_sweep_checks_its_inputs():
    target, contexts, K, T, _ = _stereo_pair()
    with pytest.raises(ValueError, match="grid_size"):
        photometric_volume(target, contexts, K, T, torch.ones(1, 2), (5, 8))
    with pytest.raises(ValueError, match="depth_bins"):
        photometric_volume(target, contexts, K, T, torch.ones(2), (4, 8))


def test_expected_error_is_zero_at_the_best_bin_and_reaches_every_bin():
    error = torch.tensor([0.5, 0.1, 0.3, 0.9]).view(1, 4, 1, 1)
    valid = torch.tensor([True, True, True, False]).view(1, 4, 1, 1)
    keep = torch.ones(1, 1, 1, 1, dtype=torch.bool)
    one_hot = torch.tensor([0.0, 1.0, 0.0, 0.0]).view(1, 4, 1, 1)
    assert float(expected_photometric_error(one_hot, error, valid, keep)) == 0.0
    attention = torch.tensor([1 / 3, 1 / 3, 1 / 3, 0.0]).view(1, 4, 1, 1).requires_grad_()
    value = expected_photometric_error(attention, error, valid, keep)
    assert math.isclose(float(value.detach()), (0.4 + 0.0 + 0.2) / 3, rel_tol=1e-6)
    value.backward()
    # ∂/∂A_i = e_i − min e on the valid bins, 0 on the invalid one.
    assert torch.allclose(attention.grad.flatten(), torch.tensor([0.4, 0.0, 0.2, 0.0]))


def test_expected_error_averages_over_kept_cells_only():
    error = torch.tensor([[0.0, 1.0], [0.0, 1.0]]).T.reshape(1, 2, 1, 2)  # cells: e = (0, 1) each
    valid = torch.ones(1, 2, 1, 2, dtype=torch.bool)
    attention = torch.tensor([[0.0, 1.0], [1.0, 0.0]]).T.reshape(1, 2, 1, 2)  # cell 0 wrong, cell 1 right
    keep = torch.tensor([True, False]).view(1, 1, 1, 2)
    assert float(expected_photometric_error(attention, error, valid, keep)) == 1.0
    nothing = expected_photometric_error(attention.requires_grad_(), error, valid, torch.zeros_like(keep))
    assert float(nothing.detach()) == 0.0
    nothing.backward()  # still a graph: a batch without kept cells trains nothing, and fails nothing


def test_expected_error_checks_shapes():
    with pytest.raises(ValueError, match="one shape"):
        expected_photometric_error(torch.ones(1, 2, 1, 1), torch.ones(1, 3, 1, 1),
                                   torch.ones(1, 2, 1, 1, dtype=torch.bool), torch.ones(1, 1, 1, 1, dtype=torch.bool))


def test_expected_error_auto_masks_cells_the_unwarped_context_explains():
    error = torch.tensor([[0.3, 0.3], [0.5, 0.5]]).reshape(1, 2, 1, 2)  # both cells: best bin 0.3
    attention = torch.tensor([[0.0, 0.0], [1.0, 1.0]]).reshape(1, 2, 1, 2)  # on the worse bin: 0.2
    valid = torch.ones(1, 2, 1, 2, dtype=torch.bool)
    keep = torch.ones(1, 1, 1, 2, dtype=torch.bool)
    identity = torch.tensor([0.25, 0.9]).view(1, 1, 1, 2)  # cell 0 explained without motion
    masked = expected_photometric_error(attention, error, valid, keep, identity)
    assert float(masked) == pytest.approx(0.2)  # cell 1 alone
    nothing = expected_photometric_error(attention, error, valid, keep, torch.full_like(identity, 0.1))
    assert float(nothing) == 0.0

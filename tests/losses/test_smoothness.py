"""Tests of the edge-aware smoothness term (docs/design.md: losses)."""

from __future__ import annotations

import pytest
import torch

from depthformer.losses.smoothness import edge_aware_smoothness


def _noisy_depth(seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return 5.0 + torch.rand(2, 1, 16, 24, generator=g)


def test_constant_depth_is_zero() -> None:
    image = torch.rand(2, 3, 16, 24, generator=torch.Generator().manual_seed(1))
    assert edge_aware_smoothness(torch.full((2, 1, 16, 24), 7.0), image) == 0


def test_noisy_depth_is_positive_and_scale_invariant() -> None:
    depth = _noisy_depth()
    image = torch.full((2, 3, 16, 24), 0.5)
    loss = edge_aware_smoothness(depth, image)
    assert loss > 0.01
    assert torch.allclose(edge_aware_smoothness(3.0 * depth, image), loss, rtol=1e-5)


def test_image_edges_lower_the_penalty() -> None:
    depth = _noisy_depth()
    flat = torch.full((2, 3, 16, 24), 0.5)
    checker = ((torch.arange(16)[:, None] + torch.arange(24)[None, :]) % 2).float()
    edges = checker.expand(2, 3, 16, 24)  # an edge between every pair of neighbours
    assert edge_aware_smoothness(depth, edges) < 0.5 * edge_aware_smoothness(depth, flat)


def test_image_is_resized_to_depth_and_gradients_flow() -> None:
    depth = _noisy_depth().requires_grad_()
    image = torch.rand(2, 3, 64, 96, generator=torch.Generator().manual_seed(2))
    loss = edge_aware_smoothness(depth, image)
    loss.backward()
    assert torch.isfinite(loss) and depth.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="depth"):
        edge_aware_smoothness(torch.ones(2, 2, 16, 24), image)

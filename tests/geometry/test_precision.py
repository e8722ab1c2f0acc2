"""Camera geometry stays in float32 under bf16 autocast (``depthformer.geometry.precision``)."""

from __future__ import annotations

import torch

from depthformer.geometry import backproject, inverse_warp, pose_vector_to_matrix, project, transform_points
from depthformer.models.outputs import CostVolumeOutput


def _scene(H: int = 192, W: int = 640):
    gen = torch.Generator().manual_seed(0)
    K = torch.tensor([[[0.58 * W, 0.0, W / 2], [0.0, 1.92 * H, H / 2], [0.0, 0.0, 1.0]]])
    depth = torch.rand(1, 1, H, W, generator=gen) * 20 + 2
    T = pose_vector_to_matrix(torch.tensor([[0.01, 0.02, 0.9, 0.003, 0.01, 0.0]]))
    image = torch.rand(1, 3, H, W, generator=gen)
    return K, depth, T, image


def test_projection_under_bf16_autocast_matches_float32():
    K, depth, T, _ = _scene()

    def pixels():
        return project(transform_points(T, backproject(depth, K)), K)[0]

    exact = pixels()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = pixels()
    # bf16 matrix products put these coordinates up to 7 px off (0.9 px on average).
    assert mixed.dtype == torch.float32
    assert (mixed - exact).abs().max() < 1e-3


def test_warp_and_pose_under_bf16_autocast_match_float32():
    K, depth, T, image = _scene(48, 160)
    vec = torch.tensor([[0.01, -0.02, 0.5, 0.01, 0.02, -0.01]], dtype=torch.bfloat16)
    exact = inverse_warp(image, depth, K, T)[0], pose_vector_to_matrix(vec.float())
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = inverse_warp(image, depth, K, T)[0], pose_vector_to_matrix(vec)
    for a, b in zip(mixed, exact):
        assert a.dtype == torch.float32
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_outputs_float32_casts_half_tensors_only():
    out = CostVolumeOutput(
        attention=torch.ones(2, dtype=torch.bfloat16), logits=torch.ones(2, dtype=torch.float64),
        valid=torch.ones(2, dtype=torch.bool), tokens=torch.ones(1, dtype=torch.float16),
    )  # fmt: skip
    cast = out.float32()
    assert (cast.attention.dtype, cast.logits.dtype, cast.valid.dtype, cast.tokens.dtype) == (
        torch.float32, torch.float64, torch.bool, torch.float32,
    )  # fmt: skip

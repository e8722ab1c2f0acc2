"""Known-answer tests for depthformer.geometry (docs/design.md: geometry)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from depthformer.geometry import (
    axis_angle_to_matrix,
    backproject,
    depth_bins,
    euler_to_matrix,
    flip_intrinsics,
    in_view_mask,
    infinity_parallax,
    inverse_warp,
    invert_se3,
    matrix_to_axis_angle,
    matrix_to_euler,
    pixel_to_grid,
    pose_vector_to_matrix,
    project,
    resize_intrinsics,
    scale_intrinsics,
    transform_points,
)

TOL = {"float64": 1e-10, "float32": 1e-4}


def make_K(B: int = 1, f: float = 50.0, cx: float = 15.5, cy: float = 7.5, dtype=torch.float64) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, cx], [0.0, f * 1.1, cy], [0.0, 0.0, 1.0]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


def random_pose(B: int, gen: torch.Generator, dtype=torch.float64, scale: float = 0.1) -> torch.Tensor:
    vec = torch.randn(B, 6, generator=gen, dtype=dtype) * scale
    return pose_vector_to_matrix(vec, "euler")


def test_scale_intrinsics_pixel_centre_convention():
    K = make_K()[0]
    K2 = scale_intrinsics(K, 0.5, 0.25)
    assert K2[0, 0] == pytest.approx(25.0)
    assert K2[1, 1] == pytest.approx(55.0 * 0.25)
    # A pixel centre u maps to s(u + 0.5) - 0.5 under align_corners=False resampling.
    assert K2[0, 2] == pytest.approx(0.5 * (15.5 + 0.5) - 0.5)
    assert K2[1, 2] == pytest.approx(0.25 * (7.5 + 0.5) - 0.5)
    # The image centre stays the image centre: a 32x16 image with c at its centre, resized.
    K_np = np.array([[10.0, 0, 15.5], [0, 10.0, 7.5], [0, 0, 1]])
    K_r = resize_intrinsics(K_np, (16, 32), (4, 8))
    assert isinstance(K_r, np.ndarray)
    assert K_r[0, 2] == pytest.approx(3.5) and K_r[1, 2] == pytest.approx(1.5)
    assert K_np[0, 2] == 15.5, "input must not be modified"


def test_rescaled_projection_matches_interpolated_image():
    """Projecting a 3-D point with rescaled K lands where F.interpolate moved its pixel."""
    K = make_K(dtype=torch.float64)
    point = torch.tensor([[[0.3], [0.2], [4.0]]], dtype=torch.float64)
    uv_full, _ = project(point, K)
    K_half = scale_intrinsics(K, 0.5, 0.5)
    uv_half, _ = project(point, K_half)
    torch.testing.assert_close(uv_half, 0.5 * (uv_full + 0.5) - 0.5)


def test_flip_intrinsics():
    K = make_K()[0]
    Kf = flip_intrinsics(K, 32)
    assert Kf[0, 2] == pytest.approx(31 - 15.5)
    torch.testing.assert_close(flip_intrinsics(Kf, 32), K)


def test_backproject_project_identity():
    gen = torch.Generator().manual_seed(0)
    K = make_K(B=2)
    depth = torch.rand(2, 1, 5, 7, generator=gen, dtype=torch.float64) * 10 + 0.5
    uv, z = project(backproject(depth, K), K)
    v, u = torch.meshgrid(torch.arange(5.0, dtype=torch.float64), torch.arange(7.0, dtype=torch.float64), indexing="ij")
    torch.testing.assert_close(uv[:, 0], u.expand(2, 5, 7))
    torch.testing.assert_close(uv[:, 1], v.expand(2, 5, 7))
    torch.testing.assert_close(z, depth)


def test_se3_inverse_and_compose():
    gen = torch.Generator().manual_seed(1)
    T = random_pose(4, gen, scale=0.5)
    eye = torch.eye(4, dtype=torch.float64).expand(4, 4, 4)
    torch.testing.assert_close(T @ invert_se3(T), eye)
    torch.testing.assert_close(invert_se3(T), torch.linalg.inv(T))
    p = torch.randn(4, 3, 6, generator=gen, dtype=torch.float64)
    torch.testing.assert_close(transform_points(invert_se3(T), transform_points(T, p)), p)


@pytest.mark.parametrize("rotation", ["euler", "axis_angle"])
def test_rotation_round_trip_and_orthogonality(rotation):
    gen = torch.Generator().manual_seed(2)
    r = torch.randn(16, 3, generator=gen, dtype=torch.float64) * 0.7
    R = euler_to_matrix(r) if rotation == "euler" else axis_angle_to_matrix(r)
    eye = torch.eye(3, dtype=torch.float64).expand(16, 3, 3)
    torch.testing.assert_close(R @ R.transpose(-1, -2), eye)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(16, dtype=torch.float64))
    back = matrix_to_euler(R) if rotation == "euler" else matrix_to_axis_angle(R)
    torch.testing.assert_close(back, r)


def test_euler_convention_known_answer():
    # A yaw (about camera y, pointing down) of +90° turns the forward axis z into +x.
    R = euler_to_matrix(torch.tensor([0.0, math.pi / 2, 0.0], dtype=torch.float64))
    torch.testing.assert_close(R @ torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64), torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))
    # Composition order Rx @ Ry @ Rz.
    a = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    Rx = euler_to_matrix(torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64))
    Ry = euler_to_matrix(torch.tensor([0.0, -0.2, 0.0], dtype=torch.float64))
    Rz = euler_to_matrix(torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64))
    torch.testing.assert_close(euler_to_matrix(a), Rx @ Ry @ Rz)


def test_axis_angle_small_angles_are_smooth():
    r = torch.tensor([[1e-9, -2e-9, 3e-9], [0.0, 0.0, 0.0]], dtype=torch.float64, requires_grad=True)
    R = axis_angle_to_matrix(r)
    assert torch.isfinite(R).all()
    R.sum().backward()
    assert torch.isfinite(r.grad).all()
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (torch.randn(3, 3, dtype=torch.float64, requires_grad=True),))


def test_pose_vector_to_matrix():
    vec = torch.tensor([[1.0, 2.0, 3.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    T = pose_vector_to_matrix(vec)
    expected = torch.eye(4, dtype=torch.float64)
    expected[:3, 3] = torch.tensor([1.0, 2.0, 3.0])
    torch.testing.assert_close(T[0], expected)
    with pytest.raises(ValueError, match="rotation"):
        pose_vector_to_matrix(vec, "quaternion")
    with pytest.raises(ValueError, match=r"\(\.\.\., 6\)"):
        pose_vector_to_matrix(vec[:, :5])


def test_grid_coordinates_match_grid_sample():
    """pixel_to_grid at integer pixel centres samples exactly those pixels."""
    gen = torch.Generator().manual_seed(3)
    image = torch.rand(1, 2, 5, 7, generator=gen, dtype=torch.float64)
    uv = torch.tensor([[[3.0, 0.0, 6.0], [2.0, 4.0, 0.0]]], dtype=torch.float64)  # (1, 2, 3)
    grid = pixel_to_grid(uv, 5, 7)[:, None]  # (1, 1, 3, 2)
    sampled = F.grid_sample(image, grid, align_corners=False)[0, :, 0]  # (2, 3)
    expected = image[0][:, [2, 4, 0], [3, 0, 6]]
    torch.testing.assert_close(sampled, expected)
    # Half-way between two pixels is their mean.
    mid = pixel_to_grid(torch.tensor([[[2.5], [1.0]]], dtype=torch.float64), 5, 7)[:, None]
    torch.testing.assert_close(
        F.grid_sample(image, mid, align_corners=False)[0, :, 0, 0], image[0, :, 1, 2:4].mean(-1)
    )


def test_identity_pose_reproduces_target():
    gen = torch.Generator().manual_seed(4)
    image = torch.rand(2, 3, 6, 9, generator=gen, dtype=torch.float64)
    depth = torch.rand(2, 1, 6, 9, generator=gen, dtype=torch.float64) * 20 + 1
    K = make_K(B=2, cx=4.0, cy=2.5)
    T = torch.eye(4, dtype=torch.float64).expand(2, 4, 4)
    warped, valid = inverse_warp(image, depth, K, T)
    torch.testing.assert_close(warped, image)
    # Border pixels sit exactly on the validity limit; the tolerance keeps them valid.
    assert valid.all()
    valid32 = inverse_warp(image.float(), depth.float(), K.float(), T.float())[1]
    assert valid32.all()


def test_sideways_baseline_gives_disparity():
    """A context camera shifted by b along +x sees a point at depth Z at u' = u − f·b/Z."""
    f, b, Z = 50.0, 0.5, 5.0
    K = make_K(f=f)
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, 0, 3] = -b  # camera centre at +b: a point's x in the context frame is x − b
    depth = torch.full((1, 1, 4, 6), Z, dtype=torch.float64)
    uv, _ = project(transform_points(T, backproject(depth, K)), K)
    u = torch.arange(6.0, dtype=torch.float64).expand(4, 6)
    torch.testing.assert_close(uv[0, 0], u - f * b / Z)
    # And warping an image by that baseline shifts it by the disparity (an integer here: 5 px).
    image = torch.arange(4 * 16, dtype=torch.float64).reshape(1, 1, 4, 16)
    depth16 = torch.full((1, 1, 4, 16), Z, dtype=torch.float64)
    warped, valid = inverse_warp(image, depth16, K, T)
    torch.testing.assert_close(warped[..., 5:], image[..., :-5])
    assert not valid[..., :5].any() and valid[..., 5:].all()


def test_points_behind_camera_are_invalid():
    K = make_K()
    points = torch.tensor([[[0.0, 0.0, 0.1], [0.0, 0.0, 0.1], [-1.0, 1e-4, 2.0]]], dtype=torch.float64)  # (1, 3, 3)
    uv, z = project(points, K)
    valid = in_view_mask(uv, z, 16, 32)
    assert valid[0, 0].tolist() == [False, False, True]
    # Just outside the tolerance band is invalid; just inside is valid.
    edge = torch.tensor([[[31.0011, 31.0009, -0.0011, 5.0], [3.0, 3.0, 3.0, 15.0009]]], dtype=torch.float64)
    z1 = torch.ones(1, 1, 4, dtype=torch.float64)
    assert in_view_mask(edge, z1, 16, 32)[0, 0].tolist() == [False, True, False, True]
    assert torch.isfinite(uv).all()


def test_warping_gradcheck():
    gen = torch.Generator().manual_seed(5)
    image = torch.rand(1, 2, 4, 5, generator=gen, dtype=torch.float64, requires_grad=True)
    depth = (torch.rand(1, 1, 4, 5, generator=gen, dtype=torch.float64) * 3 + 2).requires_grad_()
    K = make_K(f=4.0, cx=2.0, cy=1.5)
    T = pose_vector_to_matrix(torch.tensor([[0.05, -0.02, 0.1, 0.01, 0.02, -0.01]], dtype=torch.float64))
    T.requires_grad_()

    def fn(img, d, pose):
        return inverse_warp(img, d, K, pose)[0]

    assert torch.autograd.gradcheck(fn, (image, depth, T), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("spacing", ["sid", "linear", "inverse"])
def test_depth_bins(spacing):
    bins = depth_bins(128, 0.1, 100.0, spacing)
    assert bins.shape == (128,)
    assert bins[0].item() == pytest.approx(0.1, rel=1e-6) and bins[-1].item() == pytest.approx(100.0, rel=1e-5)
    assert (bins[1:] > bins[:-1]).all()
    if spacing == "sid":
        ratios = bins[1:] / bins[:-1]
        torch.testing.assert_close(ratios, torch.full_like(ratios, 1000.0 ** (1 / 127)))
        assert bins[1].item() == pytest.approx(math.exp(math.log(0.1) + math.log(1000) / 127), rel=1e-6)
    if spacing == "inverse":
        inv = 1 / bins.double()
        torch.testing.assert_close(inv[1:] - inv[:-1], torch.full((127,), (0.01 - 10.0) / 127, dtype=torch.float64), rtol=1e-4, atol=1e-5)


def test_depth_bins_batched_and_errors():
    bins = depth_bins(5, torch.tensor([0.5, 1.0]), torch.tensor([50.0, 80.0]))
    assert bins.shape == (2, 5)
    assert bins[1, -1].item() == pytest.approx(80.0)
    assert depth_bins(1, 0.1, 100.0).tolist() == pytest.approx([0.1])
    with pytest.raises(ValueError, match="min_depth"):
        depth_bins(8, 10.0, 1.0)
    with pytest.raises(ValueError, match="spacing"):
        depth_bins(8, 0.1, 1.0, "log")


def test_nearest_depth_map_keeps_the_closest_point():
    from depthformer.geometry import nearest_depth_map

    u = np.array([1.0, 1.0, 3.0, -1.0, 4.0])
    v = np.array([0.0, 0.0, 2.0, 0.0, 0.0])
    z = np.array([9.0, 4.0, 7.0, 1.0, 2.0])  # two points on (0, 1); two outside a 3x4 map
    depth = nearest_depth_map(u, v, z, 3, 4)
    expected = np.zeros((3, 4), dtype=np.float32)
    expected[0, 1], expected[2, 3] = 4.0, 7.0
    np.testing.assert_array_equal(depth, expected)


def test_reproject_moves_each_pixel_by_its_parallax() -> None:
    from depthformer.geometry import pixel_grid, reproject

    K = torch.tensor([[100.0, 0.0, 10.0], [0.0, 100.0, 5.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    depth = torch.full((2, 1, 4, 6), 5.0)
    depth[1] = 20.0
    still = torch.eye(4).repeat(2, 1, 1)
    uv, z = reproject(depth, K, still)
    assert torch.allclose(uv, pixel_grid(4, 6)[:2].expand(2, 2, 4, 6), atol=1e-5) and torch.allclose(z, depth)
    T = still.clone()
    T[:, 0, 3] = 0.2  # sideways: u moves f·t/z, v stays
    uv, z = reproject(depth, K, T)
    shift = uv - pixel_grid(4, 6)[:2]
    assert torch.allclose(shift[0, 0], torch.full((4, 6), 100 * 0.2 / 5.0), atol=1e-5)
    assert torch.allclose(shift[1, 0], torch.full((4, 6), 100 * 0.2 / 20.0), atol=1e-5)
    assert torch.allclose(shift[:, 1], torch.zeros(2, 4, 6), atol=1e-5)


def test_infinity_parallax_is_the_motion_that_depends_on_depth() -> None:
    K = make_K(2)
    depth = torch.full((2, 1, 4, 6), 5.0, dtype=torch.float64)
    depth[:, :, 0, 0] = 50.0
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T[:, 0, 3] = 0.2  # sideways: a pixel at depth z moves f·t/z, the point at infinity not at all
    T[1, :3, :3] = euler_to_matrix(torch.tensor([[0.0, 0.1, 0.0]], dtype=torch.float64))[0]
    in_front, parallax = infinity_parallax(depth, K, T)
    assert in_front.all() and parallax.shape == depth.shape
    want = 50.0 * 0.2 / depth[0, 0]
    assert torch.allclose(parallax[0, 0], want)
    assert parallax[1, 0, 0, 0] < parallax[1, 0, 1, 1]  # turned as well: nearer still moves more
    turn = T.clone()
    turn[:, :3, 3] = 0.0
    assert torch.allclose(infinity_parallax(depth, K, turn)[1], torch.zeros_like(depth), atol=1e-9)
    T[:, 2, 3] = -10.0  # backwards past every point
    assert not infinity_parallax(depth, K, T)[0][:, :, 1:].any()

"""PLY point clouds: binary and ASCII round trips, unprojection with K, atomic writes."""

from __future__ import annotations

import numpy as np
import pytest

from depthformer.errors import InputError
from depthformer.viz.files import atomic_path, write_npy
from depthformer.viz.ply import depth_to_points, read_ply, write_ply


@pytest.mark.parametrize("binary", [True, False])
def test_round_trip(tmp_path, binary):
    rng = np.random.default_rng(0)
    points = rng.normal(size=(50, 3)).astype(np.float32) * 10
    colors = rng.integers(0, 256, size=(50, 3), dtype=np.uint8)
    path = write_ply(tmp_path / "cloud.ply", points, colors, binary=binary)
    header = path.read_bytes().split(b"end_header\n")[0].decode()
    assert ("binary_little_endian" in header) == binary and "element vertex 50" in header
    back_points, back_colors = read_ply(path)
    np.testing.assert_allclose(back_points, points, rtol=1e-5 if not binary else 0, atol=1e-4 if not binary else 0)
    np.testing.assert_array_equal(back_colors, colors)
    if binary:
        assert path.stat().st_size == len(header) + len("end_header\n") + 50 * 15


def test_empty_and_grey_clouds(tmp_path):
    points, colors = read_ply(write_ply(tmp_path / "empty.ply", np.zeros((0, 3))))
    assert points.shape == (0, 3) and colors.shape == (0, 3)
    _, colors = read_ply(write_ply(tmp_path / "grey.ply", np.ones((2, 3)), binary=False))
    assert (colors == 128).all()


def test_bad_input(tmp_path):
    with pytest.raises(ValueError, match="points"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 2)))
    with pytest.raises(ValueError, match="colors"):
        write_ply(tmp_path / "x.ply", np.zeros((4, 3)), np.zeros((3, 3), np.uint8))
    (tmp_path / "junk.ply").write_bytes(b"hello")
    with pytest.raises(InputError, match="junk.ply"):
        read_ply(tmp_path / "junk.ply")
    truncated = write_ply(tmp_path / "t.ply", np.ones((3, 3)))
    truncated.write_bytes(truncated.read_bytes()[:-5])
    with pytest.raises(InputError, match="expected 3 vertices"):
        read_ply(truncated)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.ply", "t.ply"]  # nothing half-written


def test_unprojection_with_K():
    K = np.array([[100.0, 0.0, 3.0], [0.0, 50.0, 2.0], [0.0, 0.0, 1.0]])
    depth = np.full((4, 6), 2.0, np.float32)
    depth[0, 0] = 0.0  # no point
    depth[3, 5] = 90.0  # beyond max_depth
    image = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    points, colors = depth_to_points(depth, K, image, max_depth=80.0)
    assert len(points) == 4 * 6 - 2
    # pixel (u, v) = (5, 1) at 2 m: x = (5 − 3)·2/100, y = (1 − 2)·2/50
    index = 1 * 6 + 5 - 1  # row-major, minus the dropped (0, 0)
    np.testing.assert_allclose(points[index], [0.04, -0.04, 2.0], atol=1e-6)
    np.testing.assert_array_equal(colors[index], image[1, 5])
    strided, _ = depth_to_points(depth, K, image, stride=2)
    assert len(strided) == 2 * 3 - 1


def test_atomic_path_keeps_the_old_file_on_failure(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["a.txt"]
    path = write_npy(tmp_path / "d.npy", np.arange(3))
    assert path.name == "d.npy" and np.load(path).tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.txt", "d.npy"]

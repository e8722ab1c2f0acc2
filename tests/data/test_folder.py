"""Tests of folders of frames and videos (depthformer/data/folder.py)."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from depthformer.data.folder import FolderDataset, iter_frame_pairs, load_intrinsics, read_frames
from depthformer.data.transforms import Augmentation
from depthformer.errors import InputError
from depthformer.geometry import resize_intrinsics

H, W = 48, 80
K_PIXELS = np.array([[60.0, 0.0, 39.5], [0.0, 58.0, 23.5], [0.0, 0.0, 1.0]])


def _frame(i: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB frame whose index is its brightness (robust to video compression)."""
    image = np.full((H, W, 3), 10 + 20 * i, np.uint8)
    image[:, :, 1] = np.linspace(0, 255, W, dtype=np.uint8)[None]  # some structure
    return image


def _index_of(image: torch.Tensor) -> int:
    """The frame index encoded in a (3, h, w) float frame's red channel."""
    return round((image[0].mean().item() * 255 - 10) / 20)


@pytest.fixture(scope="module")
def frame_folder(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("frames")
    for i in range(12):  # unpadded names: natural order must put frame_10 after frame_9
        cv2.imwrite(str(folder / f"frame_{i}.png"), _frame(i)[..., ::-1])
    (folder / "notes.txt").write_text("not a frame")
    return folder


def _write_video(path: Path, count: int, fourcc: str) -> bool:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), 10.0, (W, H))
    if not writer.isOpened():
        return False
    for i in range(count):
        writer.write(np.ascontiguousarray(_frame(i)[..., ::-1]))
    writer.release()
    return path.is_file() and path.stat().st_size > 0


@pytest.fixture(scope="module", params=[("MJPG", ".avi"), ("mp4v", ".mp4")])
def video(request, tmp_path_factory) -> Path:
    fourcc, ext = request.param
    path = tmp_path_factory.mktemp("video") / f"clip{ext}"
    if not _write_video(path, 8, fourcc) or not cv2.VideoCapture(str(path)).isOpened():
        pytest.skip(f"this OpenCV build cannot write/read {fourcc} in {ext}")
    return path


def test_read_frames_lists_images_in_natural_order(frame_folder):
    frames = read_frames(frame_folder)
    assert not frames.is_video and len(frames) == 12 and frames.frame_hw == (H, W)
    assert [p.name for p in frames.files][9:] == ["frame_9.png", "frame_10.png", "frame_11.png"]
    np.testing.assert_array_equal(frames.read(10), _frame(10))


def test_folder_dataset_samples_and_intrinsics(frame_folder):
    ds = FolderDataset(frame_folder, K_PIXELS, height=24, width=40)
    assert len(ds) == 10
    sample = ds[9]  # target frame 10
    assert sample.name == f"{frame_folder.name} 000010"
    assert [_index_of(sample.target), *map(_index_of, sample.contexts)] == [10, 9, 11]
    torch.testing.assert_close(
        sample.K, torch.from_numpy(resize_intrinsics(K_PIXELS, (H, W), (24, 40))).float()
    )
    strided = FolderDataset(
        frame_folder, "60,58,39.5,23.5", height=24, width=40, stride=2, context_offsets=(-1,)
    )
    assert len(strided) == 5  # kept frames 0, 2, …, 10; the first has no t − 1
    assert [_index_of(strided[0].target), _index_of(strided[0].contexts[0])] == [2, 0]
    augmented = FolderDataset(frame_folder, K_PIXELS, height=24, width=40, augmentation=Augmentation())
    assert not torch.equal(augmented[0].target, augmented[0].target_photo)


def test_video_frames_dataset_and_pairs(video):
    frames = read_frames(video)
    assert frames.is_video and frames.frame_hw == (H, W)
    decoded = [_index_of(torch.from_numpy(f).permute(2, 0, 1).float() / 255) for _, f in frames.frames()]
    assert decoded == list(range(8))
    ds = FolderDataset(video, K_PIXELS, height=24, width=40)
    assert len(ds) == 6 and [_index_of(ds[2].target), *map(_index_of, ds[2].contexts)] == [3, 2, 4]
    pairs = list(iter_frame_pairs(video, K_PIXELS, 24, 40))
    assert [p.index for p in pairs] == list(range(8))
    assert torch.equal(pairs[0].previous, pairs[0].current)  # the first frame is paired with itself
    assert all(_index_of(p.previous) == p.index - 1 for p in pairs[1:])
    assert pairs[3].current.shape == (3, 24, 40) and pairs[3].K.shape == (3, 3)
    strided = list(iter_frame_pairs(video, K_PIXELS, 24, 40, stride=3))
    assert [p.index for p in strided] == [0, 3, 6] and _index_of(strided[2].previous) == 3


def test_bad_frame_sources(tmp_path):
    with pytest.raises(InputError, match="neither a folder nor a video"):
        read_frames(tmp_path / "missing")
    (tmp_path / "few").mkdir()
    cv2.imwrite(str(tmp_path / "few" / "a.png"), _frame(0))
    with pytest.raises(InputError, match=r"has 1 .* images; need at least 2"):
        read_frames(tmp_path / "few")
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"\x00not a video" * 100)
    with pytest.raises(InputError, match=r"garbage\.mp4"):
        read_frames(garbage)
    single = tmp_path / "single.avi"
    if not _write_video(single, 1, "MJPG"):
        pytest.skip("this OpenCV build cannot write MJPG")
    with pytest.raises(InputError, match=r"single\.avi has 1 readable frames; need at least 2"):
        read_frames(single)


def test_corrupt_frame_is_named_or_skipped(tmp_path, caplog):
    for i in range(6):
        cv2.imwrite(str(tmp_path / f"{i:03d}.jpg"), _frame(i))
    (tmp_path / "001.jpg").write_bytes(b"\xff\xd8\xff broken")
    with pytest.raises(InputError, match=r"cannot decode image .*001\.jpg"):
        FolderDataset(tmp_path, K_PIXELS, 24, 40)[0]
    skipping = FolderDataset(tmp_path, K_PIXELS, 24, 40, skip_bad_samples=True)
    with caplog.at_level(logging.WARNING):
        sample = skipping[0]  # targets 1 (itself bad) and 2 (context t − 1 bad) → 3
    assert sample.name.endswith("000003") and _index_of(sample.target) == 3
    assert sum("001.jpg" in r.getMessage() for r in caplog.records) == 2


def test_load_intrinsics_forms(tmp_path):
    size = (H, W)
    matrix = tmp_path / "K.txt"
    matrix.write_text("# fx s cx / 0 fy cy / 0 0 1\n60 0 39.5\n0 58 23.5\n0 0 1\n")
    np.testing.assert_allclose(load_intrinsics(matrix, size), K_PIXELS)
    projection = tmp_path / "P.txt"
    projection.write_text("60,0,39.5,4.1\n0,58,23.5,0.2\n0,0,1,0.003\n")
    np.testing.assert_allclose(load_intrinsics(str(projection), size), K_PIXELS)
    np.testing.assert_allclose(load_intrinsics("60,58,39.5,23.5", size), K_PIXELS)
    normalised = load_intrinsics("0.58,1.92,0.5,0.5", (192, 640))
    np.testing.assert_allclose(normalised, [[0.58 * 640, 0, 319.5], [0, 1.92 * 192, 95.5], [0, 0, 1]])
    with pytest.raises(InputError, match=r"expected 4 .* got 3"):
        load_intrinsics("60,58,39.5", size)
    with pytest.raises(InputError, match="not a list of numbers"):
        load_intrinsics("60,58,a,b", size)
    with pytest.raises(InputError, match=r"missing\.txt.: no such file"):
        load_intrinsics(tmp_path / "missing.txt", size)
    with pytest.raises(InputError, match="not a pinhole K"):
        load_intrinsics("-60,58,39.5,23.5", size)


def _blob_image(u0: float, v0: float, height: int, width: int, sigma: float = 5.0) -> np.ndarray:
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    g = 255.0 * np.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * sigma**2))
    return np.repeat(np.rint(g).astype(np.uint8)[..., None], 3, axis=2)


def test_resize_on_load_keeps_projections_consistent(tmp_path):
    K = np.array([[150.0, 0.0, 101.2], [0.0, 148.0, 62.7], [0.0, 0.0, 1.0]])
    X = np.array([0.4, 0.25, 5.0])  # camera-frame point, metres
    u0, v0 = (K @ X)[:2] / X[2]
    for i in range(2):
        cv2.imwrite(str(tmp_path / f"{i}.png"), _blob_image(u0, v0, 120, 200))
    ds = FolderDataset(tmp_path, K, height=45, width=75, context_offsets=(1,))
    image = ds[0].target[0].double()
    v, u = torch.meshgrid(
        torch.arange(45, dtype=torch.float64), torch.arange(75, dtype=torch.float64), indexing="ij"
    )
    centroid = ((image * u).sum() / image.sum()).item(), ((image * v).sum() / image.sum()).item()
    x = ds[0].K.double().numpy() @ X
    assert centroid == pytest.approx(tuple(x[:2] / x[2]), abs=0.05)


def test_factory_builds_folder_dataset(frame_folder, tmp_path):
    from depthformer.config import DataConfig
    from depthformer.data.factory import build_dataset, build_eval_dataset

    cfg = DataConfig(dataset="folder", root=str(frame_folder), height=24, width=40)
    with pytest.raises(InputError, match=r"intrinsics\.txt"):
        build_dataset(cfg, "train")
    average = build_dataset(
        DataConfig(dataset="folder", root=str(frame_folder), height=24, width=40, intrinsics="kitti_average"),
        "train",
    )
    assert average[0].K[0, 0].item() == pytest.approx(0.58 * 40)
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"{i}.png"), _frame(i))
    (tmp_path / "intrinsics.txt").write_text("60 58 39.5 23.5\n")
    own = build_dataset(DataConfig(dataset="folder", root=str(tmp_path), height=H, width=W), "val")
    assert len(own) == 1 and own.augmentation is None
    torch.testing.assert_close(own[0].K, torch.from_numpy(K_PIXELS).float())
    with pytest.raises(InputError, match="no ground-truth depth"):
        build_eval_dataset(cfg)

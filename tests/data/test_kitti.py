"""Tests of the KITTI raw loader (depthformer/data/kitti.py) on real frames and a synthetic drive."""

from __future__ import annotations

import logging
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from depthformer.data.batch import collate_frames
from depthformer.data.kitti import (
    KittiRawDataset,
    PrecomputedDepths,
    available_splits,
    kitti_average_intrinsics,
    read_split,
    split_path,
)
from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence, write_kitti_layout
from depthformer.data.transforms import Augmentation
from depthformer.errors import InputError
from depthformer.geometry import inverse_warp, resize_intrinsics

DRIVE = "2011_09_26/2011_09_26_drive_0013_sync"
# P_rect_02 and S_rect_02 of 2011_09_26/calib_cam_to_cam.txt, copied by hand.
FX, CX, FY, CY, RAW_W, RAW_H = 7.215377e02, 6.095593e02, 7.215377e02, 1.728540e02, 1242, 375


@pytest.fixture(scope="module")
def kitti_root(kitti_fixture: Path) -> Path:
    return kitti_fixture


def _lines(*frames: int, side: str = "l") -> list[str]:
    return [f"{DRIVE} {f} {side}" for f in frames]


def _resized_file(path: Path, size: tuple[int, int]) -> torch.Tensor:
    """(3, h, w) float reference: the file decoded and area-resized independently."""
    image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    image = cv2.resize(image, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(image).permute(2, 0, 1).float() / 255.0


def test_real_intrinsics_are_rescaled_from_p_rect_02(kitti_root):
    ds = KittiRawDataset(kitti_root, kitti_root / "test_files.txt")
    sx, sy = 640 / RAW_W, 192 / RAW_H
    expected = torch.tensor(
        [[FX * sx, 0, (CX + 0.5) * sx - 0.5], [0, FY * sy, (CY + 0.5) * sy - 0.5], [0, 0, 1]]
    )
    torch.testing.assert_close(ds[0].K, expected, rtol=1e-6, atol=1e-4)


def test_real_test_split_samples_with_contexts(kitti_root):
    ds = KittiRawDataset(kitti_root, kitti_root / "test_files.txt")
    assert len(ds) == 1 and ds.num_without_neighbours == 0
    assert [s.frame for s in ds.samples] == [100]
    sample = ds[0]
    assert sample.name == f"{DRIVE} 0000000100 l"
    assert sample.target.shape == (3, 192, 640) and sample.contexts.shape == (2, 3, 192, 640)
    assert sample.context_offsets == (-1, 1) and sample.depth_gt is None
    data = kitti_root / DRIVE / "image_02" / "data"
    for frame, image in ((100, sample.target), (99, sample.contexts[0]), (101, sample.contexts[1])):
        torch.testing.assert_close(
            image, _resized_file(data / f"{frame:010d}.jpg", (192, 640)), atol=1e-6, rtol=0
        )
    assert torch.equal(sample.target_photo, sample.target)
    batch = collate_frames([ds[0], ds[0]])
    assert batch.contexts.shape == (2, 2, 3, 192, 640) and batch.names[1].endswith("0000000100 l")


def test_right_side_uses_p_rect_03_and_image_03(kitti_root, tmp_path):
    # A root whose P_rect_03 differs from P_rect_02, sharing the real drive folder.
    # The fixture has only frame 100 of image_03: its neighbours are stood in for by the left ones.
    (tmp_path / DRIVE / "image_03" / "data").mkdir(parents=True)
    (tmp_path / DRIVE / "image_02").symlink_to(kitti_root / DRIVE / "image_02")
    for frame, camera in ((99, "image_02"), (100, "image_03"), (101, "image_02")):
        name = f"{frame:010d}.jpg"
        (tmp_path / DRIVE / "image_03" / "data" / name).symlink_to(kitti_root / DRIVE / camera / "data" / name)
    calib = (kitti_root / "2011_09_26" / "calib_cam_to_cam.txt").read_text()
    calib = calib.replace(
        "P_rect_03: 7.215377e+02 0.000000e+00 6.095593e+02",
        "P_rect_03: 7.000000e+02 0.000000e+00 6.000000e+02",
    )
    (tmp_path / "2011_09_26" / "calib_cam_to_cam.txt").write_text(calib)
    right = KittiRawDataset(tmp_path, _lines(100, side="r"), height=96, width=320)
    left = KittiRawDataset(tmp_path, _lines(100, side="l"), height=96, width=320)
    s = 320 / RAW_W
    assert right[0].K[0, 0].item() == pytest.approx(700.0 * s) and right[0].K[0, 2].item() == pytest.approx(
        600.5 * s - 0.5
    )
    assert left[0].K[0, 0].item() == pytest.approx(FX * s)
    image_03 = kitti_root / DRIVE / "image_03" / "data" / "0000000100.jpg"
    torch.testing.assert_close(right[0].target, _resized_file(image_03, (96, 320)), atol=1e-6, rtol=0)
    assert (right[0].target - left[0].target).abs().mean() > 0.01
    assert right[0].name.endswith(" r")


def test_edge_frames_are_skipped_and_counted_in_one_line(kitti_root, caplog):
    with caplog.at_level(logging.INFO, logger="depthformer.data.kitti"):
        ds = KittiRawDataset(kitti_root, _lines(99, 100, 101, 100))
    assert [s.frame for s in ds.samples] == [100, 100]
    assert ds.num_without_neighbours == 2
    lines = [r.getMessage() for r in caplog.records if "skipped" in r.getMessage()]
    assert len(lines) == 1 and "skipped 2 samples" in lines[0] and "0000000099" in lines[0]


def test_kitti_average_intrinsics_pixel_centre_reading(kitti_root):
    K = kitti_average_intrinsics(192, 640)
    np.testing.assert_allclose(K, [[0.58 * 640, 0, 319.5], [0, 1.92 * 192, 95.5], [0, 0, 1]])
    ds = KittiRawDataset(kitti_root, _lines(100), intrinsics="kitti_average")
    torch.testing.assert_close(ds[0].K, torch.from_numpy(K).float())


def test_split_path_resolves_packaged_splits(kitti_root, tmp_path):
    assert available_splits()["eigen_zhou"] == ("train", "val")
    assert len(read_split(split_path("eigen_zhou", "train"))) == 39810
    assert len(read_split(split_path("eigen_zhou", "val"))) == 4424
    # The standard lists: 697 Eigen test frames (the fixture's among them), 652 with annotated
    # ground truth.
    for name, count in (("eigen", 697), ("eigen_benchmark", 652)):
        assert len(split_path(name, "test").read_text().splitlines()) == count, name
    assert (kitti_root / "test_files.txt").read_text().strip() in split_path("eigen", "test").read_text().splitlines()
    with pytest.raises(InputError, match="has no 'train' part"):
        split_path("eigen", "train")
    with pytest.raises(InputError, match="not a split file"):
        split_path("no_such_split")
    own = tmp_path / "mine.txt"
    own.write_text(f"{DRIVE} 100 l\n")
    assert split_path(own, "val") == own


def test_read_split_formats_and_errors(tmp_path):
    infos = read_split([f"{DRIVE} 0000000100 r", "", "# comment", f"{DRIVE} 7"], side_default="l")
    assert [(i.frame, i.side, i.index) for i in infos] == [(100, "r", 0), (7, "l", 1)]
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{DRIVE} 100 l\n{DRIVE} x l\n")
    with pytest.raises(InputError, match=r"bad\.txt:2"):
        read_split(bad)
    with pytest.raises(InputError, match=r"split file not found: .*missing\.txt"):
        KittiRawDataset(tmp_path, tmp_path / "missing.txt")


# --- synthetic drive in the KITTI layout --------------------------------------------------------

SPEC = SyntheticSceneSpec(height=96, width=320, num_frames=5, static_frames=0)
SYN_DRIVE = "2011_01_01/2011_01_01_drive_0001_sync"


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    seq = generate_sequence(7, SPEC)
    root = tmp_path_factory.mktemp("kitti_synthetic")
    write_kitti_layout(seq, root)
    return seq, root


def _syn_lines(*frames: int) -> list[str]:
    return [f"{SYN_DRIVE} {f} l" for f in frames]


def test_synthetic_annotated_depth_and_png_fallback(synthetic):
    seq, root = synthetic
    ds = KittiRawDataset(
        root, _syn_lines(1, 2, 3), height=96, width=320, load_depth="annotated"
    )  # .jpg first
    assert len(ds) == 3
    for i, t in enumerate((1, 2, 3)):
        depth = ds[i].depth_gt[0].numpy()
        near = seq.depths[t] < 255.0  # the 16-bit PNG clips at 65535 / 256 m
        assert near.mean() > 0.5
        np.testing.assert_allclose(depth[near], seq.depths[t][near], atol=0.5 / 256 + 1e-6, rtol=0)
        np.testing.assert_array_equal(
            ds[i].target.permute(1, 2, 0).mul(255).round().byte().numpy(), seq.images[t]
        )


def test_synthetic_pose_and_intrinsics_are_consistent(synthetic):
    seq, root = synthetic
    ds = KittiRawDataset(root, _syn_lines(2), height=96, width=320, load_depth="annotated")
    sample = ds[0]
    torch.testing.assert_close(sample.K, torch.from_numpy(seq.K).float())
    half = KittiRawDataset(root, _syn_lines(2), height=48, width=160)
    torch.testing.assert_close(
        half[0].K, torch.from_numpy(resize_intrinsics(seq.K, (96, 320), (48, 160))).float()
    )
    static = torch.from_numpy(~seq.dynamic[2])[None, None]

    def warp_error(T_ctx_tgt: np.ndarray, n: int) -> float:
        warped, valid = inverse_warp(
            sample.contexts_photo[n : n + 1],
            sample.depth_gt[None],
            sample.K[None],
            torch.from_numpy(T_ctx_tgt)[None].float(),
        )
        mask = valid & static
        return float((warped - sample.target_photo).abs().mean(1, keepdim=True)[mask].mean())

    for n, ctx in enumerate((1, 3)):  # contexts t − 1, t + 1
        good = warp_error(seq.T_ctx_tgt(ctx, 2), n)
        assert good < 0.04 and good < 0.5 * warp_error(np.eye(4), n)


def test_velodyne_hook_aligns_maps_with_split_lines(synthetic, tmp_path):
    _, root = synthetic
    maps = [np.full((4, 6), float(i + 1), np.float32) for i in range(3)]
    ds = KittiRawDataset(
        root,
        _syn_lines(0, 2, 3),
        height=48,
        width=160,
        load_depth="velodyne",
        depth_fn=PrecomputedDepths(maps),
    )
    assert len(ds) == 2 and ds.num_without_neighbours == 1  # line 0 (frame 0) has no t − 1
    assert ds[0].depth_gt.shape == (1, 4, 6) and float(ds[0].depth_gt.max()) == 2.0  # line 1's map
    path = tmp_path / "gt_depths.npz"
    ragged = np.empty(3, dtype=object)
    ragged[:] = [np.ones((2, 3), np.float32), np.full((3, 2), 2.0, np.float32), np.zeros((1, 1), np.float32)]
    np.savez_compressed(path, data=ragged)
    from_file = PrecomputedDepths.from_npz(path)
    assert len(from_file) == 3 and from_file(ds.samples[0]).shape == (3, 2)
    with pytest.raises(InputError, match="2 maps but the split has 3 lines"):
        KittiRawDataset(
            root, _syn_lines(0, 2, 3), load_depth="velodyne", depth_fn=PrecomputedDepths(maps[:2])
        )
    with pytest.raises(ValueError, match="depth_fn"):
        KittiRawDataset(root, _syn_lines(2), load_depth="velodyne")


def test_augmentation_draws_are_reproducible_and_dataset_pickles(synthetic):
    _, root = synthetic
    ds = KittiRawDataset(root, _syn_lines(1, 2), height=48, width=160, augmentation=Augmentation(), seed=3)
    a, b = ds[0], ds[0]
    assert torch.equal(a.target, b.target) and not torch.equal(a.target, a.target_photo)
    ds.set_epoch(1)
    assert not torch.equal(ds[0].target, a.target)
    clone = pickle.loads(pickle.dumps(ds))  # DataLoader workers get a copy
    assert torch.equal(clone[0].target, ds[0].target)


# --- bad input ----------------------------------------------------------------------------------


@pytest.fixture()
def copy_of_synthetic(synthetic, tmp_path) -> Path:
    _, root = synthetic
    shutil.copytree(root, tmp_path / "root")
    return tmp_path / "root"


def test_missing_calibration_key_names_file_and_key(copy_of_synthetic):
    calib = copy_of_synthetic / "2011_01_01" / "calib_cam_to_cam.txt"
    calib.write_text(
        "\n".join(line for line in calib.read_text().splitlines() if not line.startswith("P_rect_02"))
    )
    with pytest.raises(InputError, match=r"calib_cam_to_cam\.txt has no key P_rect_02"):
        KittiRawDataset(copy_of_synthetic, _syn_lines(2))
    (calib).unlink()
    with pytest.raises(InputError, match=r"calibration file not found: .*calib_cam_to_cam\.txt"):
        KittiRawDataset(copy_of_synthetic, _syn_lines(2))


def test_missing_image_names_file(copy_of_synthetic):
    (copy_of_synthetic / SYN_DRIVE / "image_02" / "data" / "0000000002.png").unlink()
    with pytest.raises(InputError, match=r"image_02/data has no 0000000002\.jpg or 0000000002\.png"):
        KittiRawDataset(copy_of_synthetic, _syn_lines(2))
    # a missing neighbour only drops the samples that need it
    ds = KittiRawDataset(copy_of_synthetic, _syn_lines(1, 3))
    assert len(ds) == 0 and ds.num_without_neighbours == 2


def test_corrupt_jpeg_raises_naming_file_or_is_skipped(kitti_root, tmp_path, caplog):
    data = tmp_path / DRIVE / "image_02" / "data"
    data.mkdir(parents=True)
    shutil.copy(kitti_root / "2011_09_26" / "calib_cam_to_cam.txt", tmp_path / "2011_09_26")
    for frame in range(96, 102):  # real JPEGs: the fixture's three frames, each under two names
        shutil.copy(kitti_root / DRIVE / "image_02" / "data" / f"{99 + frame % 3:010d}.jpg", data / f"{frame:010d}.jpg")
    corrupt = data / "0000000097.jpg"
    corrupt.write_bytes(b"\xff\xd8\xff\xe0 this is not a JPEG" * 10)
    lines = _lines(97, 98, 99, 100)
    ds = KittiRawDataset(tmp_path, lines, height=48, width=160)
    with pytest.raises(InputError, match=r"cannot decode image .*0000000097\.jpg"):
        ds[0]
    skipping = KittiRawDataset(tmp_path, lines, height=48, width=160, skip_bad_samples=True)
    with caplog.at_level(logging.WARNING, logger="depthformer.data._frames"):
        sample = skipping[0]  # 97 (target) and 98 (context t − 1) are bad → 99
    assert sample.name.endswith("0000000099 l")
    assert sum("0000000097.jpg" in r.getMessage() for r in caplog.records) == 2
    assert skipping[3].name.endswith("0000000100 l")


def test_skip_bad_samples_counts_bad_entries_in_one_line(copy_of_synthetic, caplog):
    (copy_of_synthetic / SYN_DRIVE / "image_02" / "data" / "0000000004.png").unlink()
    lines = [*_syn_lines(1, 4), "2011_02_02/2011_02_02_drive_0001_sync 5 l", *_syn_lines(2)]
    with pytest.raises(InputError, match="no 0000000004"):
        KittiRawDataset(copy_of_synthetic, lines)
    with caplog.at_level(logging.WARNING, logger="depthformer.data.kitti"):
        ds = KittiRawDataset(copy_of_synthetic, lines, skip_bad_samples=True)
    assert [s.frame for s in ds.samples] == [1, 2] and ds.num_bad == 2 and ds.num_without_neighbours == 0
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "skipped 2 samples with bad or missing files" in warnings[0]
    assert "0000000004 l" in warnings[0] and "2011_02_02" in warnings[0]


def test_factory_builds_kitti_from_config(kitti_root, synthetic, tmp_path):
    from depthformer.config import DataConfig
    from depthformer.data.factory import build_dataset, build_eval_dataset

    cfg = DataConfig(
        dataset="kitti", root=str(kitti_root), split=str(kitti_root / "test_files.txt"), height=96, width=320
    )
    train = build_dataset(cfg, "train", seed=1)
    assert isinstance(train, KittiRawDataset) and len(train) == 1 and train.augmentation is not None
    assert train[0].target.shape == (3, 96, 320) and build_dataset(cfg, "val").augmentation is None
    with pytest.raises(InputError, match=r"data\.root"):
        build_dataset(DataConfig(dataset="kitti"), "train")
    _, root = synthetic
    split = tmp_path / "test_files.txt"
    split.write_text("\n".join(_syn_lines(1, 4)) + "\n")
    cfg = DataConfig(dataset="kitti", root=str(root), height=96, width=320)
    test = build_eval_dataset(cfg, split=str(split))  # annotated PNGs, contexts t − 1 only
    assert len(test) == 2 and test[1].context_offsets == (-1,) and test[1].depth_gt.shape == (1, 96, 320)

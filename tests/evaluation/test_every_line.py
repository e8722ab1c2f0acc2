"""Every line of a KITTI test split is scored: frames without ``t − 1`` with the single-frame
teacher (a drive's frame 0 of the Eigen split), all 652 ``eigen_benchmark`` maps, and bad
samples are errors naming the file or, with ``--skip-bad-samples``, counted."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from depthformer.cli import EXIT_INPUT_ERROR, main
from depthformer.data.kitti import read_split, split_path
from depthformer.evaluation.export_gt import export_ground_truth, save_ground_truth

DRIVE = "2011_09_26/2011_09_26_drive_0013_sync"
FRAME0 = f"{DRIVE} 0000000000 l"  # a line of the packaged Eigen test list


def _kitti_frame0_layout(kitti: Path, root: Path) -> Path:
    """Frames 0 and 1 of the Eigen drive 0013 (real images and a real Velodyne scan of the
    drive copied in as those frames) with the day's real calibration; returns the split file."""
    mini = kitti
    (root / "2011_09_26").mkdir(parents=True)
    for calib in (mini / "2011_09_26").glob("calib_*.txt"):
        shutil.copy(calib, root / "2011_09_26" / calib.name)
    source, drive = mini / DRIVE, root / DRIVE
    for folder in ("image_02/data", "velodyne_points/data"):
        (drive / folder).mkdir(parents=True)
    for frame, copied in ((0, 100), (1, 101)):
        shutil.copy(source / f"image_02/data/{copied:010d}.jpg", drive / f"image_02/data/{frame:010d}.jpg")
    shutil.copy(source / "velodyne_points/data/0000000100.bin", drive / "velodyne_points/data/0000000000.bin")
    shutil.copy(source / "velodyne_points/data/0000000100.bin", drive / "velodyne_points/data/0000000001.bin")
    split = root / "lines.txt"
    split.write_text(f"{FRAME0}\n{DRIVE} 0000000001 l\n")
    return split


def test_frame0_line_of_the_eigen_split_is_scored_with_the_teacher(kitti_fixture, tiny_checkpoint, tmp_path, capsys):
    assert FRAME0 in split_path("eigen", "test").read_text().splitlines()
    root = tmp_path / "kitti"
    split = _kitti_frame0_layout(kitti_fixture, root)
    gt = save_ground_truth(export_ground_truth(root, "eigen", split), tmp_path / "gt.npz")
    out = tmp_path / "both.json"
    argv = ["evaluate", "--checkpoint", str(tiny_checkpoint), "--split", "eigen", "--data", str(root),
            "--gt", str(gt), "--device", "cpu", "--batch-size", "2"]
    assert main([*argv, "--split-file", str(split), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "1 of the 2 images have no t-1 frame" in printed
    report = json.loads(out.read_text())
    assert report["num_images"] == 2 and report["num_teacher_fallback"] == 1
    assert report["teacher_fallback_samples"] == [FRAME0] and report["num_bad_samples"] == 0
    assert report["metrics"]["decoded_s0"] != report["metrics"]["teacher"]  # frame 1 is multi-frame

    # Frame 0 alone: every output is the teacher's depth, so every row equals the teacher's.
    alone, only = tmp_path / "frame0.txt", tmp_path / "frame0.json"
    alone.write_text(FRAME0 + "\n")
    gt0 = save_ground_truth(export_ground_truth(root, "eigen", alone), tmp_path / "gt0.npz")
    argv[argv.index(str(gt))] = str(gt0)
    assert main([*argv, "--split-file", str(alone), "--out", str(only), "--post-process"]) == 0
    report = json.loads(only.read_text())
    assert report["num_images"] == 1 and report["teacher_fallback_samples"] == [FRAME0]
    for name, values in report["metrics"].items():
        assert values == report["metrics"]["teacher"], name
    capsys.readouterr()


def _benchmark_layout(root: Path, without_previous: set[int], size: tuple[int, int] = (32, 96)) -> list[str]:
    """Tiny PNG frames ``t`` and ``t − 1`` and an annotated map for every line of the packaged
    ``eigen_benchmark`` list (no ``t − 1`` for the lines in ``without_previous``); returns the
    sample names. The frames' size is free under ``data.intrinsics=kitti_average``."""
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (*size, 3), dtype=np.uint8)
    depth = (rng.uniform(2.0, 60.0, size) * 256).astype(np.uint16)
    depth[rng.uniform(size=size) < 0.5] = 0
    infos = read_split(split_path("eigen_benchmark", "test"))
    for info in infos:
        drive = root / info.folder
        frames = drive / info.camera / "data"
        gt = drive / "proj_depth" / "groundtruth" / info.camera
        frames.mkdir(parents=True, exist_ok=True)
        gt.mkdir(parents=True, exist_ok=True)
        offsets = (0,) if info.index in without_previous else (0, -1)
        for offset in offsets:
            cv2.imwrite(str(frames / f"{info.frame + offset:010d}.png"), image)
        cv2.imwrite(str(gt / f"{info.frame:010d}.png"), depth)
    return [info.name for info in infos]


@pytest.fixture(scope="module")
def benchmark_root(tmp_path_factory) -> tuple[Path, list[str]]:
    root = tmp_path_factory.mktemp("kitti_benchmark")
    names = _benchmark_layout(root, without_previous={0, 300})
    return root, names


SMALL = ["--set", "data.intrinsics=kitti_average", "--set", "data.height=64", "--set", "data.width=64"]


@pytest.mark.slow  # ~70 s on 2 CPU cores: 652 forward passes
def test_eigen_benchmark_scores_its_652_maps(benchmark_root, tiny_checkpoint, tmp_path, capsys):
    root, names = benchmark_root
    out = tmp_path / "benchmark.json"
    assert main(["evaluate", "--checkpoint", str(tiny_checkpoint), "--split", "eigen_benchmark", "--data", str(root),
                 "--out", str(out), "--device", "cpu", "--batch-size", "32", "--backend", "torch", *SMALL]) == 0
    report = json.loads(out.read_text())
    assert len(names) == 652 and report["num_images"] == 652
    assert report["teacher_fallback_samples"] == [names[0], names[300]] and report["num_bad_samples"] == 0
    assert report["images_without_valid_gt"] == {} and set(report["median_scale_mean"]) == set(report["metrics"])
    capsys.readouterr()


def _error_line(capsys) -> str:
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in lines[0], lines
    return lines[0]


def test_a_missing_target_is_an_error_or_counted_with_skip_bad_samples(benchmark_root, tiny_checkpoint,
                                                                        tmp_path, capsys):
    root, names = benchmark_root
    root_copy = tmp_path / "kitti"
    lines = tmp_path / "lines.txt"
    lines.write_text("\n".join(names[:3]) + "\n")
    for name in names[:3]:
        folder = name.split()[0]
        if not (root_copy / folder).exists():
            shutil.copytree(root / folder, root_copy / folder)
    target = root_copy / names[1].split()[0] / "image_02" / "data" / f"{names[1].split()[1]}.png"
    target.unlink()
    out = tmp_path / "skip.json"
    argv = ["evaluate", "--checkpoint", str(tiny_checkpoint), "--split", "eigen_benchmark", "--data", str(root_copy),
            "--split-file", str(lines), "--out", str(out), "--device", "cpu", "--backend", "torch", *SMALL]
    assert main(argv) == EXIT_INPUT_ERROR
    assert str(target.parent) in _error_line(capsys) and not out.exists()
    assert main([*argv, "--skip-bad-samples"]) == 0
    report = json.loads(out.read_text())
    assert report["num_images"] == 2 and report["num_bad_samples"] == 1 and report["bad_samples"] == [names[1]]
    assert report["teacher_fallback_samples"] == [names[0]]
    capsys.readouterr()

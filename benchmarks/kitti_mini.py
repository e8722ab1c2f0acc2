"""Depth on real frames: self-supervised training on a KITTI raw snippet.

A **tiny, same-drive setting**: ``--data`` (default ``../shared/data/kitti_raw_mini``, see
``../shared/data/README.md``) holds 48 consecutive frames (96–143) of one drive,
``2011_09_26_drive_0013_sync`` (an Eigen test drive), both colour cameras, and the Velodyne scans
of its 9 Eigen test frames (100, 105, …, 140, listed in ``test_files.txt``). Training samples are
every frame with both neighbours on disk (``t−1, t, t+1`` triplets), from both cameras, except
the test frames as targets (``--include-test-frames`` keeps them); the test frames still appear
as the context of their neighbours, and every frame comes from the same street a few seconds
apart. The numbers therefore say whether training on real images brings depth out of the
photometric objective; they are not comparable with the paper's Eigen-split results (697 test
frames of 28 drives, trained on 39,810 frames of other drives).

Evaluation is ``depthformer evaluate``'s ``eigen`` protocol on the test list: ground truth
projected from the raw Velodyne scans by the project's ``export-gt`` code
(``depthformer.evaluation.export_gt``: nearest point per pixel at the raw 1242×375 size),
prediction resized to it, Garg crop, valid ``1e-3 < gt < 80`` m, per-image median scaling, every
output (decoded depth at 4 scales, high-response, context-adjusted, SAD and SSIM arg-min,
teacher).

Defaults (``configs/kitti_mini.yaml``) are the model of ``synthetic_depth.py`` (640×192, the paper's
input; D = 64; C = 64 in 4 heads of 16; 6 layers; batch 2; 500 steps, i.e. about
13 passes over the 74 training samples of the default data; constant learning rate; reference
backend), for the same shared-GPU budget (see that script's docstring).

    python -m benchmarks.kitti_mini --data DIR --steps 500 --max-minutes 6 --out OUT [--name NAME]
        [--set key=value ...] [--workers 2] [--device cuda] [--commit SHA]

Writes ``OUT/NAME.json``, ``OUT/NAME/depth/depth_*.png`` (panels at the raw image size, the
Velodyne points dilated for display), ``OUT/NAME/train_files.txt`` and ``OUT/NAME/gt_depths.npz``;
prints the table last.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from collections.abc import Set as AbstractSet
from pathlib import Path
from typing import Any

from benchmarks.depth_run import (
    REPO,
    add_run_arguments,
    build_record,
    check_run_arguments,
    eval_overrides,
    evaluate_run,
    run_config,
    run_folder,
    run_script,
    setup_device,
    train_for_budget,
    write_and_print,
)
from depthformer.data.kitti import IMAGE_EXTS, KittiSampleInfo, read_split
from depthformer.errors import InputError
from depthformer.evaluation.export_gt import export_ground_truth, save_ground_truth

DEFAULT_CONFIG = REPO / "configs" / "kitti_mini.yaml"
DEFAULT_OUT = REPO / "benchmarks" / "results" / "kitti_mini"
DEFAULT_DATA = REPO.parent / "shared" / "data" / "kitti_raw_mini"
CAMERAS = {"l": "image_02", "r": "image_03"}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser, DEFAULT_CONFIG, DEFAULT_OUT)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="KITTI raw root (default: %(default)s)")
    parser.add_argument("--test-list", type=Path, default=None,
                        help="split file of the test frames (default: DATA/test_files.txt)")
    parser.add_argument("--include-test-frames", action="store_true", help="train on the test frames as targets too")
    args = parser.parse_args(argv)
    check_run_arguments(parser, args)
    return args


def frame_numbers(folder: Path) -> set[int]:
    """Frame numbers of the images (``<frame:010d>.jpg|png``) in a camera's ``data`` folder."""
    if not folder.is_dir():
        return set()
    return {int(p.stem) for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS and p.stem.isdigit()}


def training_lines(
    root: Path, offsets: Sequence[int], excluded: AbstractSet[tuple[str, int]] = frozenset()
) -> list[str]:
    """Split lines ``folder frame side`` of every frame of every drive under ``root`` with all
    its context frames (``frame + offset``) on disk, both cameras, except ``(folder, frame)`` in
    ``excluded``."""
    lines = []
    for drive in sorted(p for p in root.glob("*/*_sync") if p.is_dir()):
        folder = drive.relative_to(root).as_posix()
        for side, camera in CAMERAS.items():
            frames = frame_numbers(drive / camera / "data")
            lines += [f"{folder} {f:010d} {side}" for f in sorted(frames)
                      if all(f + o in frames for o in offsets) and (folder, f) not in excluded]
    return lines


def prepare_data(
    root: Path, test_list: Path, offsets: Sequence[int], folder: Path, include_test: bool
) -> tuple[dict[str, Any], Path, Path, float]:
    """Write the training list and export the test frames' Velodyne ground truth into ``folder``.

    Returns:
        The data description for the record, the training list, the ground-truth ``.npz`` and
        the seconds it took.

    Raises:
        InputError: missing data, test list or scans; no training sample.
    """
    start = time.perf_counter()
    if not root.is_dir():
        raise InputError(f"--data {root}: KITTI raw folder not found")
    test: list[KittiSampleInfo] = read_split(test_list)
    excluded = set() if include_test else {(info.folder, info.frame) for info in test}
    lines = training_lines(root, offsets, excluded)
    if not lines:
        raise InputError(f"--data {root}: no frame with its neighbours at offsets {tuple(offsets)} under */*_sync/")
    folder.mkdir(parents=True, exist_ok=True)
    train_list = folder / "train_files.txt"
    train_list.write_text("\n".join(lines) + "\n")
    gt_path = save_ground_truth(export_ground_truth(root, "eigen", test_list), folder / "gt_depths.npz")
    drives = sorted({line.split()[0] for line in lines})
    description = {
        "dataset": "kitti", "root": str(root), "drives": drives, "train_list": str(train_list),
        "train_samples": len(lines), "test_list": str(test_list), "test_frames": [info.name for info in test],
        "test_frames_in_training_targets": include_test, "ground_truth": "velodyne (export-gt)",
    }
    return description, train_list, gt_path, time.perf_counter() - start


def setting(data: dict[str, Any]) -> str:
    """The one-line statement of what these numbers are (printed and recorded)."""
    targets = "including" if data["test_frames_in_training_targets"] else "excluding"
    return (f"tiny, same-drive setting: {data['train_samples']} training triplets from {', '.join(data['drives'])} "
            f"({targets} the test frames as targets) and {len(data['test_frames'])} test frames of the same drive "
            "with Velodyne ground truth; not comparable with the paper's Eigen-split numbers")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Prepare, train, evaluate, write the record and print the table; returns the record."""
    start = time.perf_counter()
    args = parse_args(argv)
    root = args.data.expanduser().resolve()
    test_list = (args.test_list or root / "test_files.txt").expanduser().resolve()
    cfg, _ = run_config(args, [])  # the context offsets of the training samples
    data, train_list, gt_path, prepare_seconds = prepare_data(
        root, test_list, cfg.data.context_offsets, run_folder(args), args.include_test_frames)
    cfg, overrides = run_config(args, ["data.dataset=kitti", f"data.root={root}", f"data.split={train_list}"])
    device = setup_device(args)
    training = train_for_budget(cfg, args.run_dir or run_folder(args) / "run", device, args.resume)
    folder = run_folder(args)
    evaluation = evaluate_run(training.result.checkpoint, "eigen", device, folder / "depth", args.images,
                              folder / "evaluation.json", eval_overrides(overrides), data_root=root, gt_path=gt_path,
                              split_file=test_list)
    command = ["python", "-m", "benchmarks.kitti_mini", *(sys.argv[1:] if argv is None else argv)]
    record = build_record("kitti_mini", setting(data), args, command, cfg, overrides, data, training, evaluation,
                          device, prepare_seconds, time.perf_counter() - start)
    write_and_print(record, args.out, f"DepthFormer on KITTI raw frames: {record['setting']}.")
    return record


if __name__ == "__main__":
    run_script(main)

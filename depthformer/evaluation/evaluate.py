"""Evaluate every output of a model on a dataset with ground truth (paper §4.3, Table 2).

Each output — the decoded depth at every scale, high-response ``D̂_H``, context-adjusted
``D̂_C``, the SAD and SSIM arg-min depths, and the single-frame teacher — goes through the same
per-image protocol (:func:`~depthformer.evaluation.metrics.evaluate_image`), optionally after
flip post-processing (:mod:`depthformer.evaluation.protocol`). The whole command
(``depthformer evaluate``: checkpoint, dataset, ground truth, table, JSON) is
:func:`run_evaluation`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from depthformer.config import Config, EvalConfig, config_to_dict, read_yaml
from depthformer.data.batch import FrameBatch, FrameSample, collate_frames
from depthformer.data.factory import build_dataset, build_eval_dataset
from depthformer.data.kitti import read_split, split_path
from depthformer.data.transforms import flip_frames
from depthformer.device import resolve_device
from depthformer.errors import InputError
from depthformer.evaluation.export_gt import load_ground_truth
from depthformer.evaluation.loading import load_model
from depthformer.evaluation.metrics import METRIC_NAMES, DepthMetrics, evaluate_image
from depthformer.evaluation.protocol import eval_preset, post_process_depths
from depthformer.models.depthformer import DepthFormer
from depthformer.models.outputs import DepthFormerOutput
from depthformer.training.checkpoint import git_commit
from depthformer.viz.files import write_json

logger = logging.getLogger(__name__)

# What each output is, in the words of the paper's Table 2 (rows of the printed table).
OUTPUT_DESCRIPTIONS = {
    "decoded_s0": "decoded depth, full resolution",
    "decoded_s1": "decoded depth, 1/2 resolution",
    "decoded_s2": "decoded depth, 1/4 resolution",
    "decoded_s3": "decoded depth, 1/8 resolution",
    "high_response": "high-response D_H (attention)",
    "context": "context-adjusted D_C",
    "sad_argmin": "SAD arg-min (plane sweep)",
    "ssim_argmin": "SSIM arg-min (plane sweep)",
    "teacher": "single-frame teacher",
}
_HEADER = {"abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "rmse_log": "RMSElog",
           "a1": "d<1.25", "a2": "d<1.25^2", "a3": "d<1.25^3"}


def output_depths(output: DepthFormerOutput) -> dict[str, torch.Tensor]:
    """Every evaluable depth of an output, name → (B, 1, h, w) z-depth in metres."""
    depths = {f"decoded_s{i}": d for i, d in enumerate(output.depths)}
    depths["high_response"] = output.high_response_depth
    depths["context"] = output.context_depth
    if output.sad_depth is not None:
        depths["sad_argmin"] = output.sad_depth
    if output.ssim_depth is not None:
        depths["ssim_argmin"] = output.ssim_depth
    depths["teacher"] = output.teacher_depths[0]
    return depths


@dataclass(frozen=True)
class EvaluationResult:
    """Mean metrics per output over ``num_images`` images, and per-image median scales.

    ``skipped`` counts, per output, images without any valid ground-truth pixel (not in the
    means).
    """

    metrics: dict[str, DepthMetrics]
    num_images: int
    median_scales: dict[str, list[float]]
    skipped: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {
            "num_images": self.num_images,
            "metrics": {k: m.as_dict() for k, m in self.metrics.items()},
            "median_scale_mean": {k: sum(v) / len(v) for k, v in self.median_scales.items() if v},
            "median_scale_std": {k: float(np.std(v)) for k, v in self.median_scales.items() if v},
            "images_without_valid_gt": self.skipped,
        }

    def table(self) -> str:
        """A text table in the layout of the paper's Tables 1–2 (lower is better for the
        first four columns, higher for the δ accuracies)."""
        header = f"{'output':16s}{'':32s}" + "".join(f"{_HEADER[n]:>10s}" for n in METRIC_NAMES)
        rows = [header, f"{'':48s}" + "".join(f"{n:>10s}" for n in METRIC_NAMES), "-" * len(header)]
        for name, m in self.metrics.items():
            label = f"{name:16s}{OUTPUT_DESCRIPTIONS.get(name, ''):32s}"
            rows.append(label + "".join(f"{getattr(m, n):10.4f}" for n in METRIC_NAMES))
        return "\n".join(rows)


def predict_all_outputs(
    model: DepthFormer, batch: FrameBatch, post_process: bool = False, backend: str | None = None
) -> dict[str, torch.Tensor]:
    """Every output's depth for a batch already on the model's device, flip-post-processed if asked.

    Returns:
        name → (B, 1, h, w) z-depth in metres (see :func:`output_depths`).
    """
    depths = output_depths(model(batch, backend=backend, compute_baselines=True))
    if post_process:
        flipped = output_depths(model(flip_frames(batch), backend=backend, compute_baselines=True))
        depths = post_process_depths(depths, flipped)
    return depths


GroundTruthMaps = Sequence[np.ndarray] | Mapping[str, np.ndarray]


def collate_evaluation(samples: list[FrameSample]) -> tuple[FrameBatch, list[np.ndarray] | None]:
    """Batch samples whose ground-truth maps may differ in size (KITTI dates do).

    Returns:
        The batch without ``depth_gt``, and the (H, W) float32 maps in metres (None if absent).
    """
    gts = None if samples[0].depth_gt is None else [s.depth_gt[0].numpy() for s in samples]
    return collate_frames([replace(s, depth_gt=None) for s in samples]), gts


def _ground_truth_of(
    batch: FrameBatch, maps: list[np.ndarray] | None, start: int, ground_truth: GroundTruthMaps | None
) -> list[np.ndarray]:
    """(H, W) ground-truth maps of the batch's samples: from the loader, by position, or by name."""
    if ground_truth is None:
        if maps is not None:
            return maps
        if batch.depth_gt is None:
            raise InputError("evaluate: the dataset has no ground-truth depth (give a ground-truth file)")
        return list(batch.depth_gt[:, 0].numpy())
    if isinstance(ground_truth, Mapping):
        keys = [sample_key(name) for name in batch.names]
        missing = [k for k in keys if k not in ground_truth]
        if missing:
            raise InputError(f"ground truth: no map for sample {missing[0]!r}")
        return [np.asarray(ground_truth[k], dtype=np.float32) for k in keys]
    if start + batch.batch_size > len(ground_truth):
        raise InputError(f"ground truth: {len(ground_truth)} maps for more samples")
    return [np.asarray(g, dtype=np.float32) for g in ground_truth[start : start + batch.batch_size]]


@torch.no_grad()
def evaluate_model(
    model: DepthFormer,
    loader: DataLoader,
    cfg: EvalConfig,
    device: torch.device,
    backend: str | None = None,
    ground_truth: GroundTruthMaps | None = None,
) -> EvaluationResult:
    """Run the model in eval mode over ``loader`` and evaluate every output.

    Args:
        model: the model (moved to ``device`` by the caller).
        loader: batches of :class:`FrameBatch` (``collate_frames``) or ``(batch, maps)``
            pairs (:func:`collate_evaluation`), not shuffled.
        cfg: the protocol (caps, crop, median scaling, flip post-processing).
        device: where the model runs.
        backend: epipolar attention backend (None: the model's default).
        ground_truth: (H, W) z-depth maps in metres (0 = invalid), e.g. from ``export-gt``:
            a sequence in loader order, or a mapping from :func:`sample_key` of the sample
            names; None to use the batches' ``depth_gt``.
    """
    model.eval()
    per_output: dict[str, list[DepthMetrics]] = {}
    scales: dict[str, list[float]] = {}
    skipped: dict[str, int] = {}
    images, start = 0, time.perf_counter()
    # A context manager closes the bar before an error message prints; no bar when not a TTY.
    with tqdm(loader, desc="evaluate", dynamic_ncols=True, leave=False, disable=None) as bar:
        for item in bar:
            batch, maps = item if isinstance(item, tuple) else (item, None)
            gts = _ground_truth_of(batch, maps, images, ground_truth)
            depths = predict_all_outputs(model, batch.to(device), cfg.post_process, backend)
            for name, depth in depths.items():
                for gt, pred in zip(gts, depth[:, 0].float().cpu()):
                    result = evaluate_image(gt, pred, cfg.min_depth, cfg.max_depth, cfg.garg_crop, cfg.median_scaling)
                    if result is None:
                        skipped[name] = skipped.get(name, 0) + 1
                        continue
                    per_output.setdefault(name, []).append(result[0])
                    scales.setdefault(name, []).append(result[1])
            images += len(gts)
    if ground_truth is not None and not isinstance(ground_truth, Mapping) and images != len(ground_truth):
        raise InputError(f"evaluate_model: {len(ground_truth)} ground-truth maps for {images} samples")
    _log_throughput(images, time.perf_counter() - start, device)
    metrics = {name: DepthMetrics.mean(items) for name, items in per_output.items()}
    return EvaluationResult(metrics, images, scales, skipped)


def _log_throughput(images: int, seconds: float, device: torch.device) -> None:
    memory = ""
    if device.type == "cuda":
        memory = f", peak GPU memory {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB"
    logger.info("evaluated %d images in %.1f s (%.2f images/s%s)", images, seconds, images / max(seconds, 1e-9), memory)


# --------------------------------------------------------------------------- the command


def evaluation_dataset(
    cfg: Config, split: str, root: str | Path | None, gt_path: str | Path | None = None,
    split_file: str | Path | None = None,
) -> Dataset:
    """The test samples of a split at the model's input size, with the matching context ``t−1`` only.

    * ``eigen``: the KITTI Eigen test list (or ``split_file``); ``gt_path`` (from ``export-gt``,
      one map per split line) is required.
    * ``eigen_benchmark``: the improved list; ground truth from ``gt_path`` or else the
      annotated PNGs in the raw layout.
    * ``ddad``: the DGP ``val`` split, LiDAR ground truth.
    * ``folder``: a folder of frames or a video (``root``; intrinsics in ``intrinsics.txt``),
      ground truth from ``gt_path`` (see :func:`run_evaluation`).
    * ``synthetic``: the validation seeds, exact depth.

    Raises:
        InputError: unknown split, missing root or ground truth.
    """
    _require_inputs(split, root, gt_path)
    data = replace(cfg.data, context_offsets=(-1,))
    if split == "synthetic":
        return build_eval_dataset(replace(data, dataset="synthetic"))
    kinds = {"eigen": "kitti", "eigen_benchmark": "kitti", "ddad": "ddad", "folder": "folder"}
    data = replace(data, dataset=kinds[split], root=str(root))
    if split == "folder":
        return build_dataset(data, "val")
    if split == "ddad":
        return build_eval_dataset(data)
    return build_eval_dataset(data, str(split_file if split_file is not None else split), gt_depths=gt_path)


def _require_inputs(split: str, root: str | Path | None, gt_path: str | Path | None) -> None:
    eval_preset(split)  # a known split
    if split != "synthetic" and not root:
        raise InputError(f"--data: the {split} split needs the dataset's root folder")
    if split == "eigen" and gt_path is None:
        raise InputError("--gt: the eigen split needs the projected Velodyne ground truth; write it once with "
                         f"`depthformer export-gt --data {root} --split eigen --out gt_depths.npz`")
    if split == "folder" and gt_path is None:
        raise InputError("--gt: the folder split needs a ground-truth .npz (one map per frame, key 'data')")


def check_evaluation_inputs(
    split: str, root: str | Path | None, gt_path: str | Path | None = None, split_file: str | Path | None = None
) -> None:
    """Fail fast, before a model is loaded: unknown split, missing root or ground truth, or a
    KITTI ground-truth file whose split lines are not those of the split being evaluated.

    Raises:
        InputError: naming the argument or file.
    """
    _require_inputs(split, root, gt_path)
    if gt_path is not None and split in ("eigen", "eigen_benchmark"):
        lines = split_file if split_file is not None else split
        _check_gt_lines(gt_path, [s.name for s in read_split(split_path(lines, "test"))])


def _check_gt_lines(gt_path: str | Path, lines: list[str]) -> None:
    gt = load_ground_truth(gt_path)
    if len(gt) != len(lines) or (gt.lines and [sample_key(x) for x in gt.lines] != [sample_key(x) for x in lines]):
        raise InputError(f"{gt_path}: ground truth of {len(gt)} samples ({gt.split}) does not match the "
                         f"{len(lines)} lines of the split being evaluated")


def sample_key(name: str) -> str:
    """Canonical form of a split line / sample name: ``folder frame side`` with the frame as an int."""
    parts = name.split()
    if len(parts) == 3 and parts[1].isdigit():
        return f"{parts[0]} {int(parts[1])} {parts[2]}"
    return " ".join(parts)


def _protocol(cfg: Config, split: str, post_process: bool, config_path: str | Path | None, overrides: Sequence[str]) -> EvalConfig:
    """The split's preset, with the ``eval.*`` values a config file or ``--set`` names explicitly."""
    preset = eval_preset(split, post_process)
    named = {item.split("=", 1)[0].strip().split(".", 1)[1] for item in overrides if item.strip().startswith("eval.")}
    if config_path is not None:
        named |= set(read_yaml(config_path).get("eval", {}) or {})
    explicit = {k: getattr(cfg.eval, k) for k in named if k != "post_process" or not post_process}
    return replace(preset, **explicit)


def _folder_ground_truth(root: str | Path, gt_path: str | Path) -> dict[str, np.ndarray]:
    """A folder's ``--gt`` maps (one per frame, in frame order) keyed by its sample names."""
    gt = load_ground_truth(gt_path)
    return {sample_key(f"{Path(root).name} {t:06d}"): depth for t, depth in enumerate(gt.depths)}


def run_evaluation(
    checkpoint: str | Path,
    split: str,
    data_root: str | Path | None = None,
    out: str | Path | None = "metrics.json",
    gt_path: str | Path | None = None,
    split_file: str | Path | None = None,
    post_process: bool = False,
    device: str | None = None,
    batch_size: int | None = None,
    config_path: str | Path | None = None,
    overrides: Sequence[str] = (),
    backend: str | None = None,
) -> tuple[EvaluationResult, dict[str, Any]]:
    """``depthformer evaluate``: every output of a checkpoint on a test split; writes JSON.

    Args:
        checkpoint: a checkpoint written by training.
        split: ``eigen``, ``eigen_benchmark``, ``ddad``, ``folder`` or ``synthetic`` (see
            :data:`~depthformer.evaluation.protocol.EVAL_PRESETS`).
        data_root: the dataset's root folder (unused for ``synthetic``).
        out: the JSON report's path (written atomically), or None.
        gt_path: ground-truth ``.npz`` of ``export-gt`` (or Monodepth2's), one map per split
            line: required for ``eigen``; for ``folder`` one map per frame in frame order.
        split_file: a KITTI split list used instead of the packaged one (``eigen*`` only).
        post_process: flip post-processing of every output.
        device: torch device (None: cuda if available).
        batch_size: evaluation batch size (None: the training batch size).
        config_path, overrides: differences applied on top of the checkpoint's config; ``eval.*``
            values named there override the split's preset.
        backend: epipolar attention backend.

    Returns:
        The result and the JSON report.
    """
    dev = resolve_device(device)
    check_evaluation_inputs(split, data_root, gt_path, split_file)
    loaded = load_model(checkpoint, dev, config_path, overrides)
    cfg = loaded.config
    protocol = _protocol(cfg, split, post_process, config_path, overrides)
    dataset = evaluation_dataset(cfg, split, data_root, gt_path, split_file)
    ground_truth = _folder_ground_truth(data_root, gt_path) if split == "folder" else None
    loader = DataLoader(dataset, batch_size=batch_size or cfg.train.batch_size, collate_fn=collate_evaluation,
                        num_workers=cfg.data.num_workers)
    logger.info("evaluating %s on %d %s samples (%s)", loaded.checkpoint, len(dataset), split, protocol)
    result = evaluate_model(loaded.model, loader, protocol, dev, backend, ground_truth)
    report = {
        "checkpoint": str(loaded.checkpoint), "step": loaded.step, "split": split,
        "data_root": None if data_root is None else str(data_root),
        "ground_truth": str(gt_path) if gt_path else "dataset",
        "protocol": asdict(protocol), "input_size": [cfg.data.height, cfg.data.width],
        "device": str(dev), "torch": torch.__version__, "commit": git_commit(),
        **result.as_dict(), "config": config_to_dict(cfg),
    }
    if out is not None:
        write_json(out, report)
    return result, report

"""Evaluate every output of a model on a dataset with ground truth (paper §4.3, Table 2).

Each output — the decoded depth at every scale, high-response ``D̂_H``, context-adjusted
``D̂_C``, the SAD and SSIM arg-min depths, and the single-frame teacher — goes through the same
per-image protocol (:func:`~depthformer.evaluation.metrics.evaluate_image`), optionally after
flip post-processing (:mod:`depthformer.evaluation.protocol`). The whole command
(``depthformer evaluate``: checkpoint, dataset, ground truth, table, JSON) is
:func:`run_evaluation`.

Every line of a KITTI test split is scored, as the published protocol scores all 697 Eigen
lines (22 of them a drive's frame 0) and all 652 ``eigen_benchmark`` maps:

* **Fallback for a frame without ``t − 1``** on disk: the single-frame teacher's depth (trained
  beside the multi-frame network), the model's own answer for a frame with no past, as
  ``depthformer predict`` gives for a sequence's first frame. The sample is loaded with the
  target standing in for its context and ``matching_augmented`` set (a well-formed input, see
  :class:`~depthformer.data.kitti.KittiRawDataset`), and every output row of the table takes
  the teacher's full-resolution depth for it, so each row is a mean over the same images.
  We do not match against ``t + 1`` instead: the cost volume is only ever trained against
  ``t − 1`` (``model.matching_offset``); for a camera moving forward a point's match in
  ``t + 1`` lies on the other side of its pixel along the epipolar line (away from the
  epipole, not towards it), a sweep the matcher has never seen.
* **Counted**: the JSON gives ``num_images`` (every output is averaged over them),
  ``num_teacher_fallback`` and ``teacher_fallback_samples``.
* **Nothing dropped silently**: a missing target image, calibration or annotated map is an
  :class:`~depthformer.errors.InputError` naming the file; with ``--skip-bad-samples`` such
  lines (and samples whose files fail to decode) are left out and counted in
  ``num_bad_samples`` / ``bad_samples``.

The other datasets (``ddad``, ``folder``, ``synthetic``) have no published per-line protocol;
their samples without ``t − 1`` are left out, with one log line and ``num_without_context``
in the JSON where the dataset counts them.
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
from depthformer.device import autocast, check_precision, resolve_device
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

    Attributes:
        metrics: output name → mean metrics.
        num_images: images scored (each output's mean is over them, less ``skipped``).
        median_scales: output name → per-image median scale.
        skipped: per output, images without any valid ground-truth pixel (not in the means).
        teacher_fallback: names of the images without ``t − 1`` scored with the single-frame
            teacher's depth for every output (see the module docstring); in ``num_images``.
        bad_samples: names of the samples left out as bad (``skip_bad_samples`` only); not in
            ``num_images``.
    """

    metrics: dict[str, DepthMetrics]
    num_images: int
    median_scales: dict[str, list[float]]
    skipped: dict[str, int] = field(default_factory=dict)
    teacher_fallback: tuple[str, ...] = ()
    bad_samples: tuple[str, ...] = ()

    def as_dict(self) -> dict:
        return {
            "num_images": self.num_images,
            "num_teacher_fallback": len(self.teacher_fallback),
            "teacher_fallback_samples": list(self.teacher_fallback),
            "num_bad_samples": len(self.bad_samples),
            "bad_samples": list(self.bad_samples),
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


@dataclass
class _Tally:
    """What :func:`evaluate_model` accumulates over the batches."""

    per_output: dict[str, list[DepthMetrics]] = field(default_factory=dict)
    scales: dict[str, list[float]] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    teacher_fallback: list[str] = field(default_factory=list)
    repeated: list[str] = field(default_factory=list)
    seen: set[str] = field(default_factory=set)
    images: int = 0

    def add(self, name: str, gt: np.ndarray, pred: torch.Tensor, cfg: EvalConfig) -> None:
        """Score one (h, w) prediction of output ``name`` against its (H, W) ground truth."""
        result = evaluate_image(gt, pred, cfg.min_depth, cfg.max_depth, cfg.garg_crop, cfg.median_scaling)
        if result is None:
            self.skipped[name] = self.skipped.get(name, 0) + 1
            return
        self.per_output.setdefault(name, []).append(result[0])
        self.scales.setdefault(name, []).append(result[1])


def _score_batch(
    tally: _Tally, batch: FrameBatch, gts: list[np.ndarray], depths: dict[str, torch.Tensor], cfg: EvalConfig,
    skip_bad_samples: bool,
) -> None:
    """Score every output of one batch; a sample without ``t − 1`` (``matching_augmented``) is
    scored with the teacher's depth for every output (module docstring)."""
    fallback = batch.matching_augmented.tolist()
    preds = {name: depth[:, 0].float().cpu() for name, depth in depths.items()}
    for i, gt in enumerate(gts):
        sample = batch.names[i] if batch.names else ""
        # A loader with skip_bad_samples replaces a sample that fails to load by the next one:
        # its second appearance is the stand-in of a bad sample, not a test line.
        if skip_bad_samples and sample and sample in tally.seen:
            tally.repeated.append(sample)
            continue
        tally.seen.add(sample)
        if fallback[i]:
            tally.teacher_fallback.append(sample)
        for name, pred in preds.items():
            tally.add(name, gt, preds["teacher"][i] if fallback[i] else pred[i], cfg)
        tally.images += 1


@torch.no_grad()
def evaluate_model(
    model: DepthFormer,
    loader: DataLoader,
    cfg: EvalConfig,
    device: torch.device,
    backend: str | None = None,
    ground_truth: GroundTruthMaps | None = None,
    skip_bad_samples: bool = False,
    precision: str = "fp32",
) -> EvaluationResult:
    """Run the model in eval mode over ``loader`` and evaluate every output.

    Samples flagged ``matching_augmented`` (evaluation data has no augmentation: a KITTI
    sample whose ``t − 1`` is missing, the target standing in for it) are scored with the
    single-frame teacher's depth for every output and listed in ``teacher_fallback``.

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
        skip_bad_samples: the loader's dataset replaces samples that fail to load by the next
            good one; a repeated sample name is then such a stand-in, left out and listed in
            ``bad_samples``.
        precision: ``"fp32"`` or ``"bf16"`` (autocast; see :func:`depthformer.device.autocast`);
            the depths are scored in float32 either way.
    """
    model.eval()
    tally, start = _Tally(), time.perf_counter()
    position = 0  # samples seen, the index into a sequence of ground-truth maps
    # A context manager closes the bar before an error message prints; no bar when not a TTY.
    with tqdm(loader, desc="evaluate", dynamic_ncols=True, leave=False, disable=None) as bar:
        for item in bar:
            batch, maps = item if isinstance(item, tuple) else (item, None)
            gts = _ground_truth_of(batch, maps, position, ground_truth)
            with autocast(device, precision):
                depths = predict_all_outputs(model, batch.to(device), cfg.post_process, backend)
            depths = {name: depth.float() for name, depth in depths.items()}
            _score_batch(tally, batch, gts, depths, cfg, skip_bad_samples)
            position += len(gts)
    if ground_truth is not None and not isinstance(ground_truth, Mapping) and position != len(ground_truth):
        raise InputError(f"evaluate_model: {len(ground_truth)} ground-truth maps for {position} samples")
    if tally.teacher_fallback:
        logger.info("%d of %d images have no t-1 frame: scored with the single-frame teacher (first: %s)",
                    len(tally.teacher_fallback), tally.images, ", ".join(tally.teacher_fallback[:3]))
    _log_throughput(tally.images, time.perf_counter() - start, device)
    metrics = {name: DepthMetrics.mean(items) for name, items in tally.per_output.items()}
    return EvaluationResult(metrics, tally.images, tally.scales, tally.skipped, tuple(tally.teacher_fallback),
                            tuple(tally.repeated))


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

    KITTI splits keep every line: one whose ``t − 1`` is not on disk has the target standing in
    for it and ``matching_augmented`` set (scored with the teacher, see the module docstring).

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
    lines = str(split_file if split_file is not None else split)
    return build_eval_dataset(data, lines, gt_depths=gt_path, keep_without_context=True)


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
    precision: str = "fp32",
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
        precision: ``"fp32"`` or ``"bf16"`` inference (see :func:`evaluate_model`).

    Returns:
        The result and the JSON report.
    """
    dev = resolve_device(device)
    check_precision(precision)
    check_evaluation_inputs(split, data_root, gt_path, split_file)
    loaded = load_model(checkpoint, dev, config_path, overrides)
    cfg = loaded.config
    protocol = _protocol(cfg, split, post_process, config_path, overrides)
    dataset = evaluation_dataset(cfg, split, data_root, gt_path, split_file)
    ground_truth = _folder_ground_truth(data_root, gt_path) if split == "folder" else None
    loader = DataLoader(dataset, batch_size=batch_size or cfg.train.batch_size, collate_fn=collate_evaluation,
                        num_workers=cfg.data.num_workers)
    logger.info("evaluating %s on %d %s samples (%s)", loaded.checkpoint, len(dataset), split, protocol)
    result = evaluate_model(loaded.model, loader, protocol, dev, backend, ground_truth, cfg.data.skip_bad_samples,
                            precision)
    # Lines the dataset left out as bad when it was built come before the ones replaced on load.
    result = replace(result, bad_samples=(*getattr(dataset, "bad_samples", ()), *result.bad_samples))
    without_context = {}
    if split not in ("eigen", "eigen_benchmark") and hasattr(dataset, "num_without_neighbours"):
        without_context = {"num_without_context": dataset.num_without_neighbours}
    report = {
        "checkpoint": str(loaded.checkpoint), "step": loaded.step, "split": split,
        "data_root": None if data_root is None else str(data_root),
        "ground_truth": str(gt_path) if gt_path else "dataset",
        "protocol": asdict(protocol), "input_size": [cfg.data.height, cfg.data.width],
        "device": str(dev), "precision": precision, "torch": torch.__version__, "commit": git_commit(),
        **result.as_dict(), **without_context, "config": config_to_dict(cfg),
    }
    if out is not None:
        write_json(out, report)
    return result, report

"""``depthformer predict``: depth for every frame of a folder of images or a video.

Frame ``t`` is predicted from itself and its previous frame ``t − 1`` (the cost volume's
context; docs/design.md: model): the output is the decoded multi-frame depth at full network
resolution (``depths[0]``), bilinearly resized to the input frame size. The first frame has no previous
frame; it gets the single-frame teacher's depth (docs/design.md: model), which the log, the printed
summary and ``predictions.json`` say.

Per frame ``NNNNNN`` (the frame's index in the source) the output folder receives
``NNNNNN_depth.png`` (colourised inverse depth), ``NNNNNN_depth.npy`` ((H, W) float32 z-depth
in metres, camera frame) and with ``ply`` ``NNNNNN.ply`` (the depth unprojected with K,
coloured by the frame, camera frame). ``accumulate`` writes ``cloud.ply``: every frame's
points moved into the first camera's frame by chaining the predicted poses,
``T_0t = T_0(t−1) · T_(t−1)t``, where ``T_(t−1)t`` is the model's target → context transform.
A video input also gives ``side_by_side.mp4`` (input | depth). Depth scale is the model's
(self-supervised: up to the scale it learned). Every file is written atomically.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from depthformer.data.batch import FrameBatch
from depthformer.data.folder import FolderFrames, load_intrinsics, read_frames
from depthformer.data.transforms import resize_frames
from depthformer.device import autocast, check_precision, resolve_device
from depthformer.errors import InputError
from depthformer.geometry import resize_intrinsics
from depthformer.evaluation.loading import load_model
from depthformer.models.depthformer import DepthFormer
from depthformer.viz.colormap import colorize_depth, write_png
from depthformer.viz.files import temporary_name, write_json, write_npy
from depthformer.viz.ply import depth_to_points, write_ply

logger = logging.getLogger(__name__)

TEACHER_NOTE = "no previous frame: single-frame teacher depth"


@dataclass(frozen=True)
class PredictOptions:
    """What ``predict`` writes besides the depth PNG and ``.npy`` of every frame.

    Attributes:
        ply: a coloured point cloud per frame.
        accumulate: one point cloud of the whole sequence in the first camera's frame.
        batch_size: frame pairs per forward pass.
        ply_stride: keep every ``ply_stride``-th pixel along each axis in the clouds.
        max_depth: drop cloud points at or beyond this depth (metres), or None.
        video_fps: frame rate of the side-by-side video when the input's is unknown.
        precision: ``"fp32"`` or ``"bf16"`` (autocast; see :func:`depthformer.device.autocast`).
    """

    ply: bool = False
    accumulate: bool = False
    batch_size: int = 4
    ply_stride: int = 1
    max_depth: float | None = None
    video_fps: float = 10.0
    precision: str = "fp32"

    def __post_init__(self) -> None:
        check_precision(self.precision)


@dataclass
class PredictionSummary:
    """What ``predict`` did: frames, which used the teacher, the files written."""

    input: str
    out_dir: Path
    num_frames: int = 0
    teacher_frames: list[int] = field(default_factory=list)
    files: list[Path] = field(default_factory=list)
    cloud: Path | None = None
    video: Path | None = None
    seconds: float = 0.0

    def describe(self) -> str:
        """The lines the CLI prints."""
        lines = [f"predicted depth for {self.num_frames} frames of {self.input} in {self.seconds:.1f} s "
                 f"({self.num_frames / max(self.seconds, 1e-9):.2f} frames/s) → {self.out_dir}"]
        if self.teacher_frames:
            lines.append(f"frame {', '.join(map(str, self.teacher_frames))}: {TEACHER_NOTE}")
        if self.cloud is not None:
            lines.append(f"accumulated point cloud: {self.cloud}")
        if self.video is not None:
            lines.append(f"side-by-side video: {self.video}")
        return "\n".join(lines)


@dataclass(frozen=True)
class _Frame:
    index: int
    raw: np.ndarray  # (H, W, 3) uint8 RGB at the input size
    net: torch.Tensor  # (3, h, w) float RGB in [0, 1] at the network size


def _frames(source: FolderFrames, size: tuple[int, int]) -> Iterator[_Frame]:
    for index, raw in source.frames():
        image = torch.from_numpy(raw).permute(2, 0, 1)[None].float() / 255.0  # (1, 3, H, W)
        net, _ = resize_frames(image, torch.eye(3), size)
        yield _Frame(index, raw, net[0])


def _chunks(frames: Iterator[_Frame], batch_size: int) -> Iterator[list[tuple[_Frame | None, _Frame]]]:
    """Batches of (previous, current) pairs; the first frame's previous is None."""
    previous, chunk = None, []
    for frame in frames:
        chunk.append((previous, frame))
        previous = frame
        if len(chunk) == batch_size or chunk[0][0] is None:  # the first frame runs alone (teacher)
            yield chunk
            chunk = []
    if chunk:
        yield chunk


@torch.no_grad()
def predict_pairs(
    model: DepthFormer, previous: torch.Tensor, current: torch.Tensor, K: torch.Tensor, backend: str | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Multi-frame depth and pose of frames ``current`` given their previous frames.

    Args:
        previous, current: (B, 3, h, w) RGB in [0, 1] at the network size (multiples of 32).
        K: (B, 3, 3) intrinsics at h×w.

    Returns:
        depth (B, 1, h, w) z-depth in metres (decoded, finest scale), and (B, 4, 4)
        ``T_prev_cur`` mapping points of the current camera frame into the previous one.
    """
    B = current.shape[0]
    contexts = previous[:, None]  # (B, 1, 3, h, w): the context at offset −1
    batch = FrameBatch(target=current, contexts=contexts, target_photo=current, contexts_photo=contexts, K=K,
                       context_offsets=(-1,), matching_augmented=torch.zeros(B, dtype=torch.bool, device=current.device))
    output = model(batch, backend=backend)
    return output.depths[0], output.T_ctx_tgt[:, 0]


class _Writer:
    """Writes the per-frame files, the accumulated cloud and the side-by-side video."""

    def __init__(self, out: Path, K: np.ndarray, options: PredictOptions, summary: PredictionSummary, video_fps: float | None):
        self.out, self.K, self.options, self.summary = out, K, options, summary
        self.T_world_cam = np.eye(4)
        self.cloud: list[tuple[np.ndarray, np.ndarray]] = []
        self.video_fps, self.video, self.video_tmp = video_fps, None, None

    def frame(self, frame: _Frame, depth: np.ndarray, T_prev_cur: np.ndarray | None) -> None:
        """Write one frame's outputs; ``depth`` (H, W) metres at the input size."""
        stem = f"{frame.index:06d}"
        colour = colorize_depth(depth)
        self.summary.files += [write_png(self.out / f"{stem}_depth.png", colour),
                               write_npy(self.out / f"{stem}_depth.npy", depth.astype(np.float32))]
        if self.options.ply or self.options.accumulate:
            points, colors = depth_to_points(depth, self.K, frame.raw, self.options.max_depth, self.options.ply_stride)
            if self.options.ply:
                self.summary.files.append(write_ply(self.out / f"{stem}.ply", points, colors))
            if self.options.accumulate:
                if T_prev_cur is not None:
                    self.T_world_cam = self.T_world_cam @ T_prev_cur
                R, t = self.T_world_cam[:3, :3], self.T_world_cam[:3, 3]
                self.cloud.append(((points @ R.T + t).astype(np.float32), colors))
        if self.video_fps is not None:
            self._video_frame(np.concatenate([frame.raw, colour], axis=1))

    def _video_frame(self, rgb: np.ndarray) -> None:
        if self.video is None:
            self.video_tmp = temporary_name(self.out / "side_by_side.mp4")
            self.video = cv2.VideoWriter(str(self.video_tmp), cv2.VideoWriter_fourcc(*"mp4v"), self.video_fps,
                                         (rgb.shape[1], rgb.shape[0]))
            if not self.video.isOpened():
                logger.warning("this OpenCV build cannot write mp4v video: no side-by-side video")
                self.video_fps = None
                return
        self.video.write(np.ascontiguousarray(rgb[..., ::-1]))

    def finish(self) -> None:
        if self.options.accumulate and self.cloud:
            points = np.concatenate([p for p, _ in self.cloud])
            colors = np.concatenate([c for _, c in self.cloud])
            self.summary.cloud = write_ply(self.out / "cloud.ply", points, colors)
        if self.video is not None and self.video_fps is not None:
            self.video.release()
            final = self.out / "side_by_side.mp4"
            os.replace(self.video_tmp, final)
            self.summary.video = final

    def abort(self) -> None:
        if self.video is not None:
            self.video.release()
        if self.video_tmp is not None and self.video_tmp.exists():
            self.video_tmp.unlink()


def _video_fps(path: Path, default: float) -> float:
    capture = cv2.VideoCapture(str(path))
    fps = capture.get(cv2.CAP_PROP_FPS)
    capture.release()
    return fps if fps and np.isfinite(fps) and fps > 0 else default


def check_intrinsics(K: np.ndarray, frame_hw: tuple[int, int], spec: str | Path) -> None:
    """Reject intrinsics that cannot belong to frames of ``frame_hw`` (principal point outside).

    Raises:
        InputError: naming the intrinsics and the frame size.
    """
    H, W = frame_hw
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (-0.5 <= cx <= W - 0.5 and -0.5 <= cy <= H - 0.5):
        raise InputError(f"intrinsics {spec}: principal point ({cx:g}, {cy:g}) lies outside the {W}x{H} input "
                         "frames (intrinsics of another camera or resolution?)")


def _to_input_size(depth: torch.Tensor, size: tuple[int, int]) -> np.ndarray:
    """(B, 1, h, w) → (B, H, W) float32 numpy, bilinear (align_corners=False, docs/design.md: geometry)."""
    if tuple(depth.shape[-2:]) != tuple(size):
        depth = F.interpolate(depth.float(), size=size, mode="bilinear", align_corners=False)
    return depth[:, 0].float().cpu().numpy()


def _predict_chunk(
    model: DepthFormer, chunk: list[tuple[_Frame | None, _Frame]], K_net: torch.Tensor, device: torch.device,
    backend: str | None, precision: str = "fp32",
) -> tuple[torch.Tensor, list[np.ndarray | None]]:
    """(B, 1, h, w) float32 depth of a chunk and each frame's ``T_prev_cur`` (None: the teacher,
    no previous frame), the model run in ``precision``."""
    current = torch.stack([c.net for _, c in chunk]).to(device)
    with autocast(device, precision):  # predict_sequence runs under no_grad
        if chunk[0][0] is None:  # the first frame: only the single-frame teacher can run
            return model.teacher(current)[0].float(), [None]
        previous = torch.stack([p.net for p, _ in chunk]).to(device)
        depth, T = predict_pairs(model, previous, current, K_net.expand(len(chunk), 3, 3), backend)
    return depth.float(), list(T.double().cpu().numpy())


@torch.no_grad()
def predict_sequence(
    model: DepthFormer,
    source: FolderFrames,
    K: np.ndarray,
    size: tuple[int, int],
    out_dir: str | Path,
    options: PredictOptions = PredictOptions(),
    device: torch.device = torch.device("cpu"),
    backend: str | None = None,
) -> PredictionSummary:
    """Predict and write every frame of ``source`` (see the module docstring).

    Args:
        model: the model, in eval mode on ``device``.
        source: the frames (folder or video).
        K: (3, 3) intrinsics in pixels of the source frames.
        size: network input (height, width), multiples of 32.
        out_dir: output folder (created).
        options: extra outputs and batching.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = PredictionSummary(str(source.path), out)
    fps = _video_fps(source.path, options.video_fps) if source.is_video else None
    writer = _Writer(out, K, options, summary, fps)
    K_net = torch.as_tensor(resize_intrinsics(np.asarray(K, dtype=np.float64), source.frame_hw, size), dtype=torch.float32)
    start, records = time.perf_counter(), []
    try:
        bar_args = dict(desc="predict", unit="frame", dynamic_ncols=True, leave=False, disable=None)
        with tqdm(total=len(source) or None, **bar_args) as bar:
            for chunk in _chunks(_frames(source, size), max(options.batch_size, 1)):
                depth, poses = _predict_chunk(model, chunk, K_net.to(device), device, backend, options.precision)
                if poses[0] is None:
                    logger.info("frame %d: %s", chunk[0][1].index, TEACHER_NOTE)
                    summary.teacher_frames.append(chunk[0][1].index)
                for (_, frame), d, T_prev_cur in zip(chunk, _to_input_size(depth, source.frame_hw), poses):
                    writer.frame(frame, d, T_prev_cur)
                    records.append({"index": frame.index, "depth": "teacher" if T_prev_cur is None else "multi-frame",
                                    "T_prev_cur": None if T_prev_cur is None else T_prev_cur.tolist()})
                bar.update(len(chunk))
        writer.finish()
    except BaseException:
        writer.abort()
        raise
    summary.num_frames, summary.seconds = len(records), time.perf_counter() - start
    write_json(out / "predictions.json", {
        "input": summary.input, "K": np.asarray(K).tolist(), "network_size": list(size),
        "note": f"frame {summary.teacher_frames}: {TEACHER_NOTE}" if summary.teacher_frames else "",
        "frames": records, "cloud": str(summary.cloud) if summary.cloud else None,
        "video": str(summary.video) if summary.video else None,
    })
    _log_throughput(summary, device)
    return summary


def _log_throughput(summary: PredictionSummary, device: torch.device) -> None:
    memory = ""
    if device.type == "cuda":
        memory = f", peak GPU memory {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB"
    logger.info("predicted %d frames in %.1f s (%.2f frames/s%s)", summary.num_frames, summary.seconds,
                summary.num_frames / max(summary.seconds, 1e-9), memory)


def run_prediction(
    checkpoint: str | Path,
    input_path: str | Path,
    intrinsics: str | Path,
    out_dir: str | Path,
    options: PredictOptions = PredictOptions(),
    device: str | None = None,
    config_path: str | Path | None = None,
    overrides: Sequence[str] = (),
) -> PredictionSummary:
    """``depthformer predict``: load a checkpoint and predict a folder of frames or a video.

    Args:
        checkpoint: a checkpoint written by training.
        input_path: a folder of ``.png/.jpg`` frames or a video file.
        intrinsics: a file (3×3 K, 3×4 P or ``fx fy cx cy``) or ``"fx,fy,cx,cy"``, in pixels of
            the input frames (or normalised, see :func:`~depthformer.data.folder.load_intrinsics`).
        out_dir: output folder.
        options: extra outputs and batching.
        device: torch device (None: cuda if available).
        config_path, overrides: differences on top of the checkpoint's config (e.g.
            ``data.height``/``data.width`` for another network input size).

    Raises:
        InputError: bad checkpoint, unreadable frames or video, or bad intrinsics (named).
    """
    dev = resolve_device(device)
    source = read_frames(input_path)  # inputs first: fail fast, before a model is loaded
    K = load_intrinsics(intrinsics, source.frame_hw)
    check_intrinsics(K, source.frame_hw, intrinsics)
    loaded = load_model(checkpoint, dev, config_path, overrides)
    size = (loaded.config.data.height, loaded.config.data.width)
    logger.info("predicting %s (%dx%d frames) at %dx%d with %s", source.path, source.frame_hw[1], source.frame_hw[0],
                size[1], size[0], loaded.checkpoint)
    return predict_sequence(loaded.model, source, K, size, out_dir, options, dev, loaded.config.model.attention_backend)

"""Your own frames: a folder of images or a video file, with intrinsics you supply.

What most users bring: a dash-cam video or a folder of frames. :func:`read_frames` lists the
frames, :func:`load_intrinsics` reads K from a file or ``"fx,fy,cx,cy"``, :class:`FolderDataset`
trains on the frames (samples ``(t, t + offsets)``), and :func:`iter_frame_pairs` streams
(previous, current) pairs for ``depthformer predict``.

Intrinsics in *normalised* form (``fx, cx`` divided by the width, ``fy, cy`` by the height, as
in Monodepth2's KITTI K) are recognised by a principal point inside the unit square
(``cx, cy <= 2``; in pixels that would be an image of at most 4 pixels) and converted with the
continuous image spanning ``[0, 1]``: ``fx·W``, ``fy·H``, ``cx·W − 0.5``, ``cy·H − 0.5`` (pixel
centres at integer coordinates, docs/design.md: geometry).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import torch

from depthformer.data._frames import FileFrameDataset, read_rgb, resize_rgb, to_tensor
from depthformer.data.batch import FrameSample
from depthformer.data.transforms import Augmentation
from depthformer.errors import InputError
from depthformer.geometry import resize_intrinsics

logger = logging.getLogger(__name__)

IMAGE_EXTS = (".png", ".jpg", ".jpeg")
_NORMALISED_MAX_PRINCIPAL_POINT = 2.0


def _natural_key(path: Path) -> list:
    """Sort key with numbers compared as numbers: ``frame2 < frame10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


class FolderFrames:
    """The frames of a folder of images or of a video file, read lazily.

    Folder frames are the ``.png/.jpg/.jpeg`` files directly inside the folder, in natural
    order (numbers compared as numbers, so ``img2`` precedes ``img10``). Video frames are decoded
    in order with ``cv2.VideoCapture`` (whatever codecs this OpenCV build has).

    Args:
        path: a folder of frames or a video file.

    Attributes:
        path: the source.
        is_video: True for a video file.
        files: the frame files of a folder (empty for a video).
        frame_hw: (height, width) of the first frame, pixels.

    Raises:
        InputError: missing path, a video that cannot be opened, or fewer than 2 frames.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if self.path.is_dir():
            self.is_video = False
            self.files = tuple(
                sorted(
                    (p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_EXTS and p.is_file()),
                    key=_natural_key,
                )
            )
            if len(self.files) < 2:
                raise InputError(
                    f"frame folder {self.path} has {len(self.files)} {'/'.join(IMAGE_EXTS)} "
                    "images; need at least 2"
                )
            first = read_rgb(self.files[0])
        elif self.path.is_file():
            self.is_video, self.files = True, ()
            head = list(self._decode(limit=2))
            if len(head) < 2:
                raise InputError(f"video {self.path} has {len(head)} readable frames; need at least 2")
            first = head[0]
        else:
            raise InputError(f"frames not found: {self.path} is neither a folder nor a video file")
        self.frame_hw: tuple[int, int] = first.shape[:2]

    def _capture(self) -> cv2.VideoCapture:
        capture = cv2.VideoCapture(str(self.path))
        if not capture.isOpened():
            raise InputError(
                f"cannot open video {self.path} (not a video, or a codec/container this "
                f"OpenCV build cannot read; a folder of {'/'.join(IMAGE_EXTS)} frames always works)"
            )
        return capture

    def _decode(self, limit: int | None = None) -> Iterator[np.ndarray]:
        capture = self._capture()
        try:
            count = 0
            while limit is None or count < limit:
                ok, frame = capture.read()
                if not ok:
                    return
                count += 1
                yield np.ascontiguousarray(frame[..., ::-1])  # BGR → RGB
        finally:
            capture.release()

    def __len__(self) -> int:
        """Number of frames (for a video, the container's count, which may be an estimate)."""
        if not self.is_video:
            return len(self.files)
        capture = self._capture()
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
        capture.release()
        return count

    def read(self, index: int) -> np.ndarray:
        """Frame ``index`` of a folder, (H, W, 3) uint8 RGB (videos only stream: use :meth:`frames`)."""
        if self.is_video:
            raise TypeError(
                "FolderFrames.read: random access is for folders; iterate over a video with frames()"
            )
        image = read_rgb(self.files[index])
        if image.shape[:2] != self.frame_hw:
            raise InputError(
                f"frame {self.files[index]} is {image.shape[1]}x{image.shape[0]}, the first frame "
                f"{self.frame_hw[1]}x{self.frame_hw[0]}: all frames must share one size (and K)"
            )
        return image

    def frames(
        self, size: tuple[int, int] | None = None, stride: int = 1
    ) -> Iterator[tuple[int, np.ndarray]]:
        """Stream ``(source index, frame)`` for every ``stride``-th frame.

        Args:
            size: (height, width) to resize each frame to on load, or None for full size.
            stride: keep frames ``0, stride, 2·stride, …``.

        Yields:
            The frame's index in the source and the (h, w, 3) uint8 RGB frame.
        """
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if self.is_video:
            source = enumerate(self._decode())
        else:
            source = ((i, self.read(i)) for i in range(0, len(self.files), stride))
        for i, frame in source:
            if i % stride == 0:
                yield i, frame if size is None else resize_rgb(frame, size)


def read_frames(path: str | Path) -> FolderFrames:
    """List the frames of a folder of images or a video file (see :class:`FolderFrames`)."""
    return FolderFrames(path)


def _parse_numbers(text: str, source: str) -> np.ndarray:
    lines = [line.split("#", 1)[0] for line in text.splitlines()]
    tokens = " ".join(lines).replace(",", " ").replace(";", " ").split()
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError as err:
        raise InputError(f"intrinsics {source}: not a list of numbers ({err})") from err


def load_intrinsics(spec: str | Path, image_size: tuple[int, int]) -> np.ndarray:
    """Camera intrinsics from a file or a command-line string.

    Args:
        spec: a text file holding a 3×3 K, a 3×4 projection matrix (its left 3×3 is used) or
            four numbers ``fx fy cx cy``; or the string ``"fx,fy,cx,cy"``. Numbers may be
            separated by spaces, commas or newlines; ``#`` starts a comment. Normalised values
            (module docstring) are scaled to pixels.
        image_size: (height, width) of the frames the intrinsics belong to, pixels.

    Returns:
        (3, 3) float64 K in pixels at ``image_size``.

    Raises:
        InputError: unreadable file or string, wrong count of numbers, or a K that is not a
            pinhole matrix with positive focal lengths.
    """
    H, W = image_size
    text, source = str(spec), repr(str(spec))
    path = Path(spec)
    if path.is_file():
        text, source = path.read_text(), f"file {path}"
    elif isinstance(spec, Path) or "," not in text:
        raise InputError(f"intrinsics {source}: no such file, and not 'fx,fy,cx,cy'")
    values = _parse_numbers(text, source)
    if values.size == 4:
        fx, fy, cx, cy = values
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    elif values.size in (9, 12):
        K = values.reshape(3, -1)[:, :3].copy()
    else:
        raise InputError(
            f"intrinsics {source}: expected 4 (fx fy cx cy), 9 (3x3) or 12 (3x4) numbers, got {values.size}"
        )
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise InputError(
            f"intrinsics {source}: not a pinhole K [[fx, s, cx], [0, fy, cy], [0, 0, 1]] "
            f"with fx, fy > 0: {K.tolist()}"
        )
    if max(K[0, 2], K[1, 2]) <= _NORMALISED_MAX_PRINCIPAL_POINT:
        K[0] *= W
        K[1] *= H
        K[0, 2] -= 0.5
        K[1, 2] -= 0.5
    return K


def _intrinsics_at(
    intrinsics: str | Path | np.ndarray, frames: FolderFrames, size: tuple[int, int]
) -> np.ndarray:
    """(3, 3) float64 K at the network ``size`` from a spec or a K at the frames' size."""
    if isinstance(intrinsics, (str, Path)):
        K = load_intrinsics(intrinsics, frames.frame_hw)
    else:
        K = np.asarray(intrinsics, dtype=np.float64)
        if K.shape != (3, 3):
            raise InputError(f"intrinsics: expected a (3, 3) matrix, got shape {K.shape}")
    return resize_intrinsics(K, frames.frame_hw, size)


class FolderDataset(FileFrameDataset):
    """Training samples ``(t, t + offsets)`` from a folder of frames or a video.

    Folder frames are read and resized when a sample is loaded. A video is decoded once, when
    the dataset is built, keeping every ``stride``-th frame resized to the network size in
    memory (``height · width · 3`` bytes a frame: 0.37 MB at 640×192, so ~370 MB per 1000
    frames; use ``stride`` or extract frames to a folder for long videos).

    Args:
        path: a folder of ``.png/.jpg/.jpeg`` frames or a video file.
        intrinsics: a file or ``"fx,fy,cx,cy"`` (:func:`load_intrinsics`), or a (3, 3) K in
            pixels of the original frames.
        height, width: network input size, pixels.
        context_offsets: context offsets in kept frames, e.g. ``(-1, 1)``.
        augmentation: colour jitter and flip (training); None for evaluation.
        stride: keep every ``stride``-th frame (e.g. 3 turns 30 fps into KITTI's 10 fps); the
            contexts of kept frame ``t`` are kept frames ``t + offset``.
        skip_bad_samples: replace samples with unreadable frames by the next good one.
        seed: base seed of the augmentation draws.

    Attributes:
        K: (3, 3) float64 intrinsics at the network size.
    """

    def __init__(
        self,
        path: str | Path,
        intrinsics: str | Path | np.ndarray,
        height: int = 192,
        width: int = 640,
        context_offsets: tuple[int, ...] = (-1, 1),
        augmentation: Augmentation | None = None,
        stride: int = 1,
        skip_bad_samples: bool = False,
        seed: int = 0,
    ) -> None:
        super().__init__(context_offsets, augmentation, seed, skip_bad_samples)
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        self.source = read_frames(path)
        self.size, self.stride = (height, width), stride
        self.K = _intrinsics_at(intrinsics, self.source, self.size)
        self._video: np.ndarray | None = None
        if self.source.is_video:
            self._video = np.stack(
                [frame for _, frame in self.source.frames(self.size, stride)]
            )  # (F, h, w, 3)
            num_frames = len(self._video)
            logger.info(
                "decoded %d frames of %s at %dx%d (%.0f MB in memory)",
                num_frames,
                self.source.path,
                width,
                height,
                self._video.nbytes / 2**20,
            )
        else:
            num_frames = len(range(0, len(self.source.files), stride))
        lo, hi = min(min(self.context_offsets), 0), max(max(self.context_offsets), 0)
        self.targets = list(range(-lo, num_frames - hi))
        logger.info(
            "%s: %d samples from %d frames (%d without all neighbours skipped)",
            self.source.path,
            len(self.targets),
            num_frames,
            num_frames - len(self.targets),
        )
        if not self.targets:
            raise InputError(
                f"{self.source.path}: {num_frames} frames (stride {stride}) give no sample with "
                f"contexts at offsets {self.context_offsets}"
            )

    def __len__(self) -> int:
        return len(self.targets)

    def _frame(self, kept: int) -> np.ndarray:
        if self._video is not None:
            return self._video[kept]
        return resize_rgb(self.source.read(kept * self.stride), self.size)

    def load_sample(self, index: int) -> FrameSample:
        t = self.targets[index]
        frames = to_tensor(
            [self._frame(k) for k in (t, *(t + o for o in self.context_offsets))]
        )  # (1 + N, 3, h, w)
        return FrameSample(
            target=frames[0],
            contexts=frames[1:],
            target_photo=frames[0],
            contexts_photo=frames[1:],
            K=torch.from_numpy(self.K).float(),
            context_offsets=self.context_offsets,
            name=f"{self.source.path.name} {t * self.stride:06d}",
        )


class FramePair(NamedTuple):
    """A frame with its predecessor, at the network size.

    Attributes:
        index: the current frame's index in the source (folder order or video order).
        previous: (3, H, W) float32 RGB in [0, 1], the previous kept frame (``t − 1``).
        current: (3, H, W) float32 RGB in [0, 1], frame ``t``.
        K: (3, 3) float32 intrinsics at H×W.
    """

    index: int
    previous: torch.Tensor
    current: torch.Tensor
    K: torch.Tensor


def iter_frame_pairs(
    path: str | Path,
    intrinsics: str | Path | np.ndarray,
    height: int,
    width: int,
    stride: int = 1,
) -> Iterator[FramePair]:
    """Stream (previous, current) frame pairs for prediction, one frame in memory at a time.

    The first frame has no previous frame: it is yielded with ``previous`` = ``current`` (the
    static-frame case of matching augmentation, where the cost volume carries no depth cue
    and the model falls back on its single-frame path), so every input frame gets an output.

    Args:
        path: a folder of frames or a video file.
        intrinsics: as for :class:`FolderDataset`.
        height, width: network input size, pixels.
        stride: use every ``stride``-th frame; ``previous`` is the previous kept frame.

    Yields:
        :class:`FramePair` for every kept frame, in order.
    """
    source = read_frames(path)
    K = torch.from_numpy(_intrinsics_at(intrinsics, source, (height, width))).float()
    previous = None
    for index, frame in source.frames((height, width), stride):
        current = to_tensor([frame])[0]
        yield FramePair(index, current if previous is None else previous, current, K)
        previous = current

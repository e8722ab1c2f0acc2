"""Plumbing shared by the file-backed datasets (KITTI raw, DDAD, folders of frames, videos).

Frames are decoded with OpenCV and resized on load, as uint8, to the network size: that keeps a
sample's memory at network resolution and lets one decode serve the network input and the
photometric copy. ``cv2.resize`` samples at pixel centres (destination ``x`` reads source
``(x + 0.5)·s − 0.5``), the convention of :func:`depthformer.geometry.resize_intrinsics`, so the
intrinsics of a resized frame are ``resize_intrinsics(K, raw_hw, size)``.

:class:`FileFrameDataset` holds what the datasets share: the per-sample augmentation draws
(reproducible from ``seed``, sample index and :meth:`~FileFrameDataset.set_epoch`) and the
handling of samples that fail to load.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from depthformer.data.batch import FrameSample
from depthformer.data.transforms import Augmentation, augment_sample
from depthformer.errors import InputError

logger = logging.getLogger(__name__)

# A bad sample is replaced by the next good one; give up after this many bad ones in a row.
_MAX_CONSECUTIVE_BAD = 16
_NAMES_SHOWN = 3


def read_rgb(path: str | Path) -> np.ndarray:
    """Decode an image file.

    Args:
        path: a PNG or JPEG file.

    Returns:
        (H, W, 3) uint8 RGB.

    Raises:
        InputError: the file is missing or cannot be decoded (the message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"image not found: {path}")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(f"cannot decode image {path} (corrupt or not an image)")
    return np.ascontiguousarray(image[..., ::-1])


def resize_rgb(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a uint8 image to ``size`` = (height, width) pixels (pixel-centre convention).

    Area averaging when shrinking in both directions (no aliasing), bilinear otherwise, as
    :func:`depthformer.data.transforms.resize_frames` does for float tensors.
    """
    h, w = size
    if image.shape[:2] == (h, w):
        return image
    shrink = h < image.shape[0] and w < image.shape[1]
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def to_tensor(images: Sequence[np.ndarray]) -> torch.Tensor:
    """Stack (H, W, 3) uint8 RGB frames into an (N, 3, H, W) float32 tensor in [0, 1]."""
    stacked = np.stack(images)  # (N, H, W, 3)
    return torch.from_numpy(stacked).permute(0, 3, 1, 2).float().div_(255.0)


def load_frames(
    paths: Sequence[str | Path], size: tuple[int, int], raw_hw: tuple[int, int] | None = None
) -> tuple[torch.Tensor, tuple[int, int]]:
    """Read frames of one camera and resize them to the network size.

    Args:
        paths: image files, target first.
        size: network (height, width).
        raw_hw: expected (height, width) of the files (e.g. from calibration), or None to
            take the first file's.

    Returns:
        (N, 3, height, width) float32 RGB in [0, 1], and the raw (height, width).

    Raises:
        InputError: a file is missing, corrupt, or not of the expected size.
    """
    frames = []
    for path in paths:
        image = read_rgb(path)
        if raw_hw is None:
            raw_hw = image.shape[:2]
        elif image.shape[:2] != tuple(raw_hw):
            raise InputError(
                f"image {path} is {image.shape[1]}x{image.shape[0]} pixels, expected "
                f"{raw_hw[1]}x{raw_hw[0]} (its calibration / the other frames)"
            )
        frames.append(resize_rgb(image, size))
    return to_tensor(frames), tuple(raw_hw)


def names_preview(names: Sequence[str], count: int = _NAMES_SHOWN) -> str:
    """``"a, b, c, …"``: the first ``count`` names of a list, for one-line log messages."""
    shown = ", ".join(names[:count])
    return shown + (", …" if len(names) > count else "")


def log_skipped(
    log: logging.Logger, level: int, reason: str, names: Sequence[str], what: str = "samples"
) -> None:
    """Write the one line that reports skipped samples (nothing when ``names`` is empty)."""
    if names:
        log.log(level, "skipped %d %s %s (first: %s)", len(names), what, reason, names_preview(names))


class FileFrameDataset(Dataset):
    """Base of the datasets that read samples from files.

    Subclasses implement :meth:`load_sample` (the un-augmented sample) and :meth:`__len__`;
    this class applies the augmentation and, with ``skip_bad_samples``, replaces a sample whose
    files fail to load (corrupt image, unreadable ground truth) by the next good one, with a
    warning that names the sample and the file. Bad samples are remembered per process.

    Args:
        context_offsets: non-zero frame offsets of the contexts, e.g. ``(-1, 1)``.
        augmentation: applied when given (training); None for evaluation.
        seed: base seed of the per-sample augmentation draws: sample ``i`` in epoch ``e`` draws
            from ``np.random.default_rng((seed, e, i))``.
        skip_bad_samples: skip samples that fail to load instead of raising.
    """

    def __init__(
        self,
        context_offsets: tuple[int, ...],
        augmentation: Augmentation | None,
        seed: int,
        skip_bad_samples: bool,
    ) -> None:
        if not context_offsets or 0 in context_offsets:
            raise ValueError(f"context_offsets: expected non-zero offsets, got {context_offsets}")
        self.context_offsets = tuple(int(o) for o in context_offsets)
        self.augmentation = augmentation
        self.seed = seed
        self.epoch = 0
        self.skip_bad_samples = skip_bad_samples
        self._bad: set[int] = set()

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation draws (call once per epoch)."""
        self.epoch = epoch

    def load_sample(self, index: int) -> FrameSample:
        """The un-augmented sample ``index``; raises :class:`InputError` on a bad file."""
        raise NotImplementedError

    def __getitem__(self, index: int) -> FrameSample:
        if not 0 <= index < len(self):
            raise IndexError(f"sample index {index} out of range for {len(self)} samples")
        sample = self._load_or_substitute(index)
        if self.augmentation is not None:
            rng = np.random.default_rng((self.seed, self.epoch, index))
            sample = augment_sample(sample, rng, self.augmentation)
        return sample

    def _load_or_substitute(self, index: int) -> FrameSample:
        tries = min(_MAX_CONSECUTIVE_BAD, len(self))
        for step in range(tries):
            j = (index + step) % len(self)
            if j in self._bad:
                continue
            try:
                return self.load_sample(j)
            except InputError as err:
                if not self.skip_bad_samples:
                    raise InputError(f"{err} (set data.skip_bad_samples=true to skip such samples)") from err
                self._bad.add(j)
                logger.warning(
                    "skipping bad sample %d (%d bad so far in this process): %s", j, len(self._bad), err
                )
        raise InputError(f"{tries} consecutive bad samples from index {index}; check the data")

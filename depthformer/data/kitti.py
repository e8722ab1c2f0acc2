"""KITTI raw sequences in the official folder layout, with the standard split lists (paper §4.1).

Layout under ``root``::

    <date>/calib_cam_to_cam.txt
    <date>/<date>_drive_XXXX_sync/image_02/data/<frame:010d>.jpg|png    left colour camera
    <date>/<date>_drive_XXXX_sync/image_03/data/<frame:010d>.jpg|png    right colour camera
    <date>/<date>_drive_XXXX_sync/proj_depth/groundtruth/image_0X/<frame:010d>.png
        optional improved (annotated) ground truth, uint16, metres · 256, 0 = invalid

A split file lists one sample per line, ``folder frame side`` (Monodepth2 format), e.g.
``2011_09_26/2011_09_26_drive_0013_sync 100 l``. The standard Eigen, Eigen benchmark and
Eigen–Zhou lists ship with the package (:func:`split_path`).

Intrinsics come from ``P_rect_02`` (side ``l``) / ``P_rect_03`` (side ``r``) at the rectified
size ``S_rect_0X`` and are rescaled to the network size with the pixel-centre convention of
:func:`depthformer.geometry.resize_intrinsics`; or, with ``intrinsics="kitti_average"``, the
normalised K common to Monodepth2-style code (:func:`kitti_average_intrinsics`).

Pixel convention (the one statement of it; the ground-truth export and the tests refer here):

* Our geometry puts pixel centres at integer, 0-based coordinates: column ``u`` of an image
  array is centred at ``x = u`` and spans ``[u − 0.5, u + 0.5]`` (:mod:`depthformer.geometry`).
* ``P_rect_0X`` is read as 0-based: the network's K is ``P_rect_0X[:, :3]`` unchanged (then
  resized), so a point that ``P_rect`` projects to ``(x, y)`` is taken to be seen at array
  column ``x``, row ``y``, the reading of OpenCV-style pinhole code.
* The Eigen ground truth (``depthformer export-gt --split eigen``,
  :func:`depthformer.evaluation.export_gt.project_velodyne`) alone keeps the published
  evaluation's rule ``column = round(x) − 1``, ``row = round(y) − 1`` (a MATLAB-heritage
  1-based reading of the same matrix), so that its maps are those every published Eigen number
  was scored against. A Velodyne point therefore sits one pixel up and left of where the
  training geometry projects it — about half a pixel of a 640×192 prediction, which the
  evaluation upsamples bilinearly to the raw size — a difference we keep for comparability.
  The annotated ``eigen_benchmark`` maps come as images and need no rule.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import torch

from depthformer.data._frames import FileFrameDataset, load_frames, log_skipped, names_preview
from depthformer.data.batch import FrameSample
from depthformer.data.kitti_calib import CAMERA_INDEX, calibrated_intrinsics, read_calibration
from depthformer.data.kitti_oxts import camera_motion
from depthformer.data.transforms import Augmentation
from depthformer.errors import InputError
from depthformer.geometry import resize_intrinsics

__all__ = [
    "KittiRawDataset",
    "KittiSampleInfo",
    "PrecomputedDepths",
    "available_splits",
    "calibrated_intrinsics",
    "kitti_average_intrinsics",
    "read_calibration",
    "read_depth_png",
    "read_split",
    "split_path",
]

logger = logging.getLogger(__name__)

SPLITS_DIR = Path(__file__).resolve().with_name("splits")
IMAGE_EXTS = (".jpg", ".png")
# Monodepth2's KITTI intrinsics normalised by the image width (row 0) and height (row 1).
KITTI_AVERAGE_NORMALISED = np.array([[0.58, 0.0, 0.5], [0.0, 1.92, 0.5], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class KittiSampleInfo:
    """One line of a split list.

    Attributes:
        folder: drive folder relative to the root, ``<date>/<date>_drive_XXXX_sync``.
        frame: frame number.
        side: ``"l"`` (image_02) or ``"r"`` (image_03).
        index: position of the line in the split list (0-based, counting non-empty lines),
            also the index of its map in a precomputed ground-truth file.
    """

    folder: str
    frame: int
    side: str
    index: int

    @property
    def name(self) -> str:
        return f"{self.folder} {self.frame:010d} {self.side}"

    @property
    def camera(self) -> str:
        """Image folder of the side, ``"image_02"`` or ``"image_03"``."""
        return f"image_{CAMERA_INDEX[self.side]}"


DepthFn = Callable[[KittiSampleInfo], np.ndarray]


class PrecomputedDepths:
    """Ground-truth depth maps stored per split line: the ``depth_fn`` for Velodyne ground truth.

    Reading and projecting Velodyne scans is the job of ``depthformer export-gt``; it writes an
    ``.npz`` with key ``data`` holding one (H, W) float map in metres (0 = invalid) per split
    line, in split-file order (the layout of Monodepth2's ``gt_depths.npz``, an object array
    when image sizes differ). Map ``i`` belongs to the split line with ``info.index == i``, so
    skipped samples do not shift the alignment.

    Args:
        maps: indexable by split line: a list, an object array or an (L, H, W) array.
        source: where the maps came from, for error messages.
    """

    def __init__(self, maps: Sequence[np.ndarray], source: str = "precomputed depths") -> None:
        self.maps = maps
        self.source = source

    @classmethod
    def from_npz(cls, path: str | Path, key: str = "data") -> PrecomputedDepths:
        """Load the maps from an ``export-gt`` file (``allow_pickle``: maps of mixed sizes are
        stored as an object array — only load files you made)."""
        path = Path(path)
        if not path.is_file():
            raise InputError(f"ground-truth file not found: {path} (write it with `depthformer export-gt`)")
        with np.load(path, allow_pickle=True, encoding="latin1") as npz:
            if key not in npz.files:
                raise InputError(f"ground-truth file {path} has no key {key!r} (keys: {npz.files})")
            return cls(npz[key], str(path))

    def __len__(self) -> int:
        return len(self.maps)

    def __call__(self, info: KittiSampleInfo) -> np.ndarray:
        if not 0 <= info.index < len(self.maps):
            raise InputError(f"{self.source} has {len(self.maps)} maps, no map for split line {info.index}")
        return np.asarray(self.maps[info.index], dtype=np.float32)


def available_splits() -> dict[str, tuple[str, ...]]:
    """Packaged split names → their parts, e.g. ``{"eigen_zhou": ("train", "val"), ...}``."""
    return {
        d.name: tuple(sorted(f.name[: -len("_files.txt")] for f in d.glob("*_files.txt")))
        for d in sorted(SPLITS_DIR.iterdir())
        if d.is_dir()
    }


def split_path(name: str | Path, part: str = "train") -> Path:
    """Resolve a split to its list file.

    Args:
        name: a packaged split (``"eigen"``, ``"eigen_benchmark"``, ``"eigen_zhou"``), a folder
            holding ``<part>_files.txt``, or a split file (returned as is, whatever ``part``).
        part: ``"train"``, ``"val"`` or ``"test"``.

    Raises:
        InputError: unknown split, or a split without that part.
    """
    splits = available_splits()
    if str(name) in splits:
        if part not in splits[str(name)]:
            raise InputError(f"split {name!r} has no {part!r} part (it has: {', '.join(splits[str(name)])})")
        return SPLITS_DIR / str(name) / f"{part}_files.txt"
    path = Path(name)
    if path.is_file():
        return path
    if path.is_dir():
        candidate = path / f"{part}_files.txt"
        if candidate.is_file():
            return candidate
        raise InputError(f"split folder {path} has no {candidate.name}")
    raise InputError(f"split {str(name)!r}: not a split file and not a packaged split ({', '.join(splits)})")


def kitti_average_intrinsics(height: int, width: int) -> np.ndarray:
    """The averaged KITTI K of Monodepth2, in pixels at ``height × width``.

    The normalised matrix ``[[0.58, 0, 0.5], [0, 1.92, 0.5]]`` is read with the continuous
    image spanning ``[0, 1]``: ``fx = 0.58·W``, ``fy = 1.92·H``, and the principal point at the
    image centre, which under our convention (pixel centres at integers, edges at −0.5 and
    W − 0.5) is ``cx = 0.5·W − 0.5``, ``cy = 0.5·H − 0.5``.

    Returns:
        (3, 3) float64.
    """
    K = KITTI_AVERAGE_NORMALISED.copy()
    K[0] *= width
    K[1] *= height
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def read_split(
    split_file_or_lines: str | Path | Sequence[str], side_default: str = "l"
) -> list[KittiSampleInfo]:
    """Parse a split list (``folder frame [side]`` per line; blank lines and ``#`` comments are
    ignored, a missing side is ``side_default``).

    Raises:
        InputError: the file is missing or a line is malformed (names the file and line).
    """
    if isinstance(split_file_or_lines, (str, Path)):
        path = Path(split_file_or_lines)
        if not path.is_file():
            raise InputError(f"split file not found: {path}")
        lines, source = path.read_text().splitlines(), str(path)
    else:
        lines, source = list(split_file_or_lines), "split lines"
    infos = []
    for number, line in enumerate(lines, 1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        side = fields[2] if len(fields) > 2 else side_default
        if len(fields) not in (2, 3) or not fields[1].isdigit() or side not in CAMERA_INDEX:
            raise InputError(f"{source}:{number}: expected 'folder frame [l|r]', got {line.strip()!r}")
        infos.append(KittiSampleInfo(fields[0].strip("/"), int(fields[1]), side, len(infos)))
    return infos


@dataclass(frozen=True)
class _Entry:
    """What loading one sample needs, resolved when the dataset is built."""

    info: KittiSampleInfo
    paths: tuple[str, ...]  # target image first, then the contexts in offset order
    K: np.ndarray  # (3, 3) at the network size
    raw_hw: tuple[int, int] | None  # rectified size from the calibration (checked on load)
    depth_path: str | None  # annotated ground truth
    poses: np.ndarray | None = None  # (N, 4, 4) OXTS T_ctx_tgt per context (load_poses)
    context_missing: bool = False  # the target stands in for missing contexts (keep_without_context)


def read_depth_png(path: str | Path) -> np.ndarray:
    """Read a KITTI-depth ground-truth PNG.

    Returns:
        (H, W) float32 z-depth in metres (uint16 value / 256; 0 = no measurement).

    Raises:
        InputError: missing, undecodable, or not a 16-bit single-channel PNG.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"ground-truth depth not found: {path}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise InputError(f"cannot decode ground-truth depth {path}")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise InputError(
            f"ground-truth depth {path}: expected a 16-bit single-channel PNG, got {raw.dtype} {raw.shape}"
        )
    return raw.astype(np.float32) / 256.0


class KittiRawDataset(FileFrameDataset):
    """KITTI raw samples ``(t, t + offsets)`` of a split list, resized to ``height × width``.

    Samples whose context frames are not on disk (the first and last frames of a drive, or a
    split made for other offsets) are skipped and counted in one log line — or, with
    ``keep_without_context``, kept with the target standing in for each missing context and
    ``matching_augmented`` set, so that the model matches the target against itself with the
    identity pose (a well-formed input whose multi-frame depths mean nothing: the evaluation
    scores such samples with the single-frame teacher, see
    :mod:`depthformer.evaluation.evaluate`). A bad entry — image
    or calibration file missing, calibration key missing, malformed split line, annotated
    depth missing — raises :class:`InputError` naming the file, unless ``skip_bad_samples``,
    which skips and counts it (one warning line). Corrupt images are found when loaded: they
    raise, or with ``skip_bad_samples`` are replaced by the next good sample with a warning.

    Ground truth (``load_depth``), at the raw image resolution, never resized:

    * ``"annotated"``: ``<drive>/proj_depth/groundtruth/image_0X/<frame:010d>.png``
      (the improved KITTI-depth maps, :func:`read_depth_png`);
    * ``"velodyne"``: ``depth_fn(info)`` gives the map of a split line — projecting Velodyne
      scans is the evaluation's job; pass :class:`PrecomputedDepths` for an ``export-gt`` file.

    Args:
        root: KITTI raw root (the folder holding the date folders).
        split_file_or_lines: a split file, or its lines (``folder frame side``).
        height, width: network input size, pixels.
        context_offsets: context frame offsets, e.g. ``(-1, 1)``.
        augmentation: colour jitter and flip (training); None for evaluation.
        side_default: side of split lines that give none.
        intrinsics: ``"calibration"`` (``P_rect_0X`` of the day) or ``"kitti_average"``.
        image_ext: extension tried first (``.jpg`` or ``.png``); the other is tried next.
        load_depth: None, ``"velodyne"`` (needs ``depth_fn``) or ``"annotated"``.
        depth_fn: ``KittiSampleInfo → (H, W)`` float metres, 0 = invalid.
        load_poses: give every sample ``T_ctx_tgt_gt``, the camera motion to each context from
            the drive's OXTS packets (:func:`depthformer.data.kitti_oxts.camera_motion`); a
            missing packet is a bad entry.
        skip_bad_samples: skip and count bad entries instead of raising.
        seed: base seed of the augmentation draws.
        keep_without_context: keep samples whose context frames are missing (see above)
            instead of skipping them; evaluation only (no augmentation).

    Attributes:
        samples: the :class:`KittiSampleInfo` of every sample, in dataset order.
        num_without_neighbours: split lines with a missing context frame (skipped, or kept
            with the target standing in under ``keep_without_context``).
        without_neighbours: their sample names, in split order.
        num_bad: split lines skipped as bad (only with ``skip_bad_samples``).
        bad_samples: their sample names, in split order.
    """

    def __init__(
        self,
        root: str | Path,
        split_file_or_lines: str | Path | Sequence[str],
        height: int = 192,
        width: int = 640,
        context_offsets: tuple[int, ...] = (-1, 1),
        augmentation: Augmentation | None = None,
        side_default: str = "l",
        intrinsics: Literal["calibration", "kitti_average"] = "calibration",
        image_ext: str = ".jpg",
        load_depth: Literal["velodyne", "annotated"] | None = None,
        depth_fn: DepthFn | None = None,
        load_poses: bool = False,
        skip_bad_samples: bool = False,
        seed: int = 0,
        keep_without_context: bool = False,
    ) -> None:
        super().__init__(context_offsets, augmentation, seed, skip_bad_samples)
        if keep_without_context and augmentation is not None:
            raise ValueError("keep_without_context is for evaluation: it takes no augmentation")
        self.keep_without_context = keep_without_context
        self.root = Path(root)
        if not self.root.is_dir():
            raise InputError(f"KITTI root folder not found: {self.root}")
        ext = image_ext.lower() if image_ext.startswith(".") else f".{image_ext.lower()}"
        if ext not in IMAGE_EXTS or intrinsics not in ("calibration", "kitti_average"):
            raise InputError(
                f"image_ext must be one of {IMAGE_EXTS} and intrinsics 'calibration' or "
                f"'kitti_average', got {image_ext!r}, {intrinsics!r}"
            )
        needs_fn = load_depth == "velodyne"
        if load_depth not in (None, "velodyne", "annotated") or needs_fn != (depth_fn is not None):
            raise ValueError(f"load_depth={load_depth!r}: 'velodyne' needs depth_fn and only it takes one")
        self.exts = (ext, *(e for e in IMAGE_EXTS if e != ext))
        self.size = (height, width)
        self.intrinsics, self.load_depth, self.depth_fn = intrinsics, load_depth, depth_fn
        self.load_poses = load_poses
        infos = read_split(split_file_or_lines, side_default)
        if isinstance(depth_fn, PrecomputedDepths) and len(depth_fn) != len(infos):
            raise InputError(
                f"{depth_fn.source} has {len(depth_fn)} maps but the split has {len(infos)} lines"
            )
        self.entries = self._resolve_all(infos)
        self.samples = [e.info for e in self.entries]
        logger.info(
            "KITTI: %d samples from %d split lines under %s", len(self.entries), len(infos), self.root
        )

    def _resolve_all(self, infos: list[KittiSampleInfo]) -> list[_Entry]:
        self._listings: dict[Path, frozenset[str]] = {}
        self._calibrations: dict[tuple[Path, str], tuple[np.ndarray, tuple[int, int]]] = {}
        entries, edge, bad, reasons = [], [], [], []
        for info in infos:
            try:
                entry = self._resolve(info)
            except InputError as err:
                if not self.skip_bad_samples:
                    raise InputError(
                        f"{err} (split line {info.index}: {info.name}; set "
                        "data.skip_bad_samples=true to skip such samples)"
                    ) from err
                bad.append(info.name)
                reasons.append(f"{info.name} [{err}]" if not reasons else info.name)
                continue
            if entry is None or entry.context_missing:
                edge.append(info.name)
            if entry is not None:
                entries.append(entry)
        # listings and calibrations are only needed here; keep them out of the workers
        self._listings, self._calibrations = {}, {}
        self.num_without_neighbours, self.num_bad = len(edge), len(bad)
        self.without_neighbours, self.bad_samples = tuple(edge), tuple(bad)
        missing = f"without context frames at offsets {self.context_offsets} on disk"
        if self.keep_without_context:
            if edge:
                logger.info("kept %d samples %s, the target standing in for the missing frames (first: %s)",
                            len(edge), missing, names_preview(edge))
        else:
            log_skipped(logger, logging.INFO, missing, edge)
        log_skipped(logger, logging.WARNING, "with bad or missing files", reasons)
        return entries

    def _listing(self, folder: Path) -> frozenset[str]:
        if folder not in self._listings:
            try:
                self._listings[folder] = frozenset(os.listdir(folder))
            except (FileNotFoundError, NotADirectoryError):
                self._listings[folder] = frozenset()
        return self._listings[folder]

    def _find_image(self, drive: Path, camera: str, frame: int) -> str | None:
        folder = drive / camera / "data"
        names = self._listing(folder)
        for ext in self.exts:
            if f"{frame:010d}{ext}" in names:
                return str(folder / f"{frame:010d}{ext}")
        return None

    def _resolve(self, info: KittiSampleInfo) -> _Entry | None:
        """The entry of a split line; None if a context frame is missing; InputError if bad."""
        drive = self.root / info.folder
        K, raw_hw = self._intrinsics(drive, info.side)
        target = self._find_image(drive, info.camera, info.frame)
        if target is None:
            tried = " or ".join(f"{info.frame:010d}{e}" for e in self.exts)
            raise InputError(f"image not found: {drive / info.camera / 'data'} has no {tried}")
        contexts = [self._find_image(drive, info.camera, info.frame + o) for o in self.context_offsets]
        context_missing = any(c is None for c in contexts)
        if context_missing and not self.keep_without_context:
            return None
        depth_path = None
        if self.load_depth == "annotated":
            folder = drive / "proj_depth" / "groundtruth" / info.camera
            depth_path = str(folder / f"{info.frame:010d}.png")
            if f"{info.frame:010d}.png" not in self._listing(folder):
                raise InputError(f"annotated ground-truth depth not found: {depth_path}")
        poses = None
        if self.load_poses:
            camera = int(info.camera[-1])
            poses = np.stack([camera_motion(drive, drive.parent, info.frame, info.frame + o, camera)
                              if c is not None else np.eye(4)  # a stand-in: the target itself
                              for o, c in zip(self.context_offsets, contexts)])  # fmt: skip
        contexts = [target if c is None else c for c in contexts]
        return _Entry(info, (target, *contexts), K, raw_hw, depth_path, poses, context_missing)

    def _intrinsics(self, drive: Path, side: str) -> tuple[np.ndarray, tuple[int, int] | None]:
        """(3, 3) float64 K at the network size, and the raw size to check images against."""
        if self.intrinsics == "kitti_average":
            return kitti_average_intrinsics(*self.size), None
        key = (drive.parent / "calib_cam_to_cam.txt", side)
        if key not in self._calibrations:
            K_raw, raw_hw = calibrated_intrinsics(*key)
            self._calibrations[key] = (resize_intrinsics(K_raw, raw_hw, self.size), raw_hw)
        return self._calibrations[key]

    def __len__(self) -> int:
        return len(self.entries)

    def _depth(self, entry: _Entry) -> torch.Tensor | None:
        if self.load_depth is None:
            return None
        if self.load_depth == "annotated":
            depth = read_depth_png(entry.depth_path)
        else:
            depth = np.asarray(self.depth_fn(entry.info), dtype=np.float32)
            if depth.ndim != 2:
                raise InputError(
                    f"depth_fn returned shape {depth.shape} for {entry.info.name}, expected (H, W)"
                )
        return torch.from_numpy(np.ascontiguousarray(depth))[None]  # (1, H_gt, W_gt)

    def load_sample(self, index: int) -> FrameSample:
        entry = self.entries[index]
        frames, _ = load_frames(entry.paths, self.size, entry.raw_hw)  # (1 + N, 3, H, W)
        return FrameSample(
            target=frames[0],
            contexts=frames[1:],
            target_photo=frames[0],
            contexts_photo=frames[1:],
            K=torch.from_numpy(entry.K).float(),
            context_offsets=self.context_offsets,
            depth_gt=self._depth(entry),
            T_ctx_tgt_gt=None if entry.poses is None else torch.from_numpy(entry.poses).float(),
            matching_augmented=entry.context_missing,
            name=entry.info.name,
        )

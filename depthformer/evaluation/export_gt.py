"""Ground-truth depth of the KITTI test splits (paper §4.3): Velodyne projection and annotated maps.

``eigen`` (697 frames): each raw Velodyne scan ``<folder>/velodyne_points/data/<frame>.bin``
(float32 ``x, y, z, reflectance``; x forward, y left, z up) is projected into the rectified
colour camera with the day's calibration, exactly as the published evaluations do (Eigen et
al., Monodepth2 ``export_gt_depth.py``), so that numbers stay comparable:

* ``P_velo→img = P_rect_0c · R_rect_00 · [R | T]_velo→cam`` (c = 2 for image_02, 3 for image_03);
* points with ``x_velo < 0`` (behind the sensor) are dropped, and so are points with projected
  depth ``z ≤ 0`` (a few points beside the car that lie behind the camera plane; the published
  code let them through and zeroed their pixels afterwards);
* pixel coordinates are ``u/z, v/z`` **rounded** (NumPy's round-half-to-even, as published)
  **then shifted by −1 pixel**, the published rule: a point projecting to ``(u, v) = (10.4,
  20.6)`` lands in column 9, row 20 of the array. Why the ground truth alone keeps this shift,
  while the training K reads ``P_rect`` 0-based, is the pixel convention stated in
  :mod:`depthformer.data.kitti` (and tested end to end in
  ``tests/data/test_kitti_pixel_convention.py``);
* the depth stored is the third homogeneous coordinate after ``P_rect``, i.e. the z-depth in
  metres in the frame of the chosen rectified camera (the ``P_rect`` baseline term included);
* where several points land on one pixel the nearest (smallest depth) wins;
* the map has the raw image size ``S_rect_0c`` (width, height), falling back to the image's
  size; 0 marks pixels without a point.

``eigen_benchmark`` (652 frames, the "improved" ground truth of Uhrig et al.): the depth
benchmark's annotated maps ``<folder>/proj_depth/groundtruth/image_02/<frame>.png`` (uint16,
``value / 256`` metres, 0 invalid), also looked up as ``<root>/{train,val}/<drive>/proj_depth/...``
(the layout of the KITTI depth download).

The output ``.npz`` holds ``data`` (a stacked ``(N, H, W)`` float32 array when every map has the
same size, else an object array of ``(H, W)`` arrays — Monodepth2's format), ``lines`` (the split
lines, ``folder frame side``), ``split`` and ``source``; it is written atomically.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from depthformer.data.kitti import KittiSampleInfo, read_calibration, read_depth_png, read_split, split_path
from depthformer.errors import InputError
from depthformer.geometry import nearest_depth_map
from depthformer.viz.files import atomic_path

logger = logging.getLogger(__name__)

SPLITS = {"eigen": "velodyne", "eigen_benchmark": "annotated"}


@dataclass(frozen=True)
class VelodyneProjection:
    """The day's Velodyne → image projection of one rectified camera.

    Attributes:
        P_velo_img: (3, 4) float64 projection of homogeneous Velodyne points to homogeneous
            pixels (the published 1-based reading, see :mod:`depthformer.data.kitti`), depth
            in metres as the third row.
        height, width: raw image size in pixels.
    """

    P_velo_img: np.ndarray
    height: int
    width: int


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth depth maps of a split, in split order.

    Attributes:
        depths: per sample an (H, W) float32 z-depth map in metres (0 = invalid).
        lines: the split lines ``folder frame side`` (frame as 10 digits).
        split: split name (``eigen``, ``eigen_benchmark`` or the split file's name).
        source: ``velodyne`` or ``annotated``.
    """

    depths: list[np.ndarray]
    lines: list[str]
    split: str
    source: str

    def __len__(self) -> int:
        return len(self.depths)


def _require(calib: dict[str, np.ndarray], key: str, size: int, path: Path) -> np.ndarray:
    if key not in calib or calib[key].size != size:
        raise InputError(f"{path}: expected {size} values for {key!r}")
    return calib[key]


def velodyne_projection(calib_dir: str | Path, camera: int = 2, image_path: Path | None = None) -> VelodyneProjection:
    """The projection of a day's calibration folder (``calib_velo_to_cam.txt``, ``calib_cam_to_cam.txt``).

    Args:
        calib_dir: the date folder, e.g. ``<root>/2011_09_26``.
        camera: rectified camera index (2 = left colour, 3 = right colour).
        image_path: an image of that camera, read for its size when ``S_rect_0c`` is missing.
    """
    calib_dir = Path(calib_dir)
    velo_path, cam_path = calib_dir / "calib_velo_to_cam.txt", calib_dir / "calib_cam_to_cam.txt"
    velo, cam = read_calibration(velo_path), read_calibration(cam_path)
    T_cam_velo = np.eye(4)
    T_cam_velo[:3, :3] = _require(velo, "R", 9, velo_path).reshape(3, 3)
    T_cam_velo[:3, 3] = _require(velo, "T", 3, velo_path)
    R_rect = np.eye(4)
    R_rect[:3, :3] = _require(cam, "R_rect_00", 9, cam_path).reshape(3, 3)
    P_rect = _require(cam, f"P_rect_0{camera}", 12, cam_path).reshape(3, 4)
    size_key = f"S_rect_0{camera}"
    if size_key in cam and cam[size_key].size == 2:
        width, height = (int(round(x)) for x in cam[size_key])
    elif image_path is not None:
        image = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise InputError(f"{image_path}: unreadable image (and no {size_key} in {cam_path})")
        height, width = image.shape[:2]
    else:
        raise InputError(f"{cam_path}: no {size_key} image size")
    return VelodyneProjection(P_rect @ R_rect @ T_cam_velo, height, width)


def load_velodyne_points(path: str | Path) -> np.ndarray:
    """(N, 4) float32 ``x, y, z, reflectance`` of a raw scan; InputError naming a missing/bad file."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: Velodyne scan not found")
    data = np.fromfile(path, dtype="<f4")
    if data.size % 4:
        raise InputError(f"{path}: not a Velodyne scan ({data.size} floats is not a multiple of 4)")
    return data.reshape(-1, 4)


def project_velodyne(points: np.ndarray, projection: VelodyneProjection) -> np.ndarray:
    """Sparse depth map of a scan: nearest point per pixel, published pixel convention.

    Args:
        points: (N, 3+) Velodyne points in metres (extra columns ignored).
        projection: the camera's projection and image size.

    Returns:
        (H, W) float32 z-depth in metres in the rectified camera frame, 0 without a point.
    """
    xyz = points[:, :3].astype(np.float64)
    xyz = xyz[xyz[:, 0] >= 0]  # in front of the sensor (published rule)
    homogeneous = np.concatenate([xyz, np.ones((len(xyz), 1))], axis=1)
    image = homogeneous @ projection.P_velo_img.T  # (N, 3): u·z, v·z, z
    z = image[:, 2]
    front = z > 0
    image, z = image[front], z[front]
    u = np.round(image[:, 0] / z) - 1  # the published shift (pixel convention: data.kitti)
    v = np.round(image[:, 1] / z) - 1
    return nearest_depth_map(u, v, z, projection.height, projection.width)


def split_lines(split: str, lines_path: str | Path | None = None) -> list[KittiSampleInfo]:
    """The samples of a packaged split's test list, or of a split file given instead.

    Raises:
        InputError: unknown split, missing file or malformed line (named).
    """
    if split not in SPLITS:
        raise InputError(f"--split: expected one of {sorted(SPLITS)}, got {split!r}")
    return read_split(lines_path if lines_path is not None else split_path(split, "test"))


def velodyne_depth(root: Path, info: KittiSampleInfo) -> np.ndarray:
    """(H, W) float32 projected Velodyne depth of one split line (see the module docstring)."""
    drive = root / info.folder
    points = load_velodyne_points(drive / "velodyne_points" / "data" / f"{info.frame:010d}.bin")
    images = sorted((drive / info.camera / "data").glob(f"{info.frame:010d}.*"))
    camera = int(info.camera[-1])
    return project_velodyne(points, velodyne_projection(drive.parent, camera, images[0] if images else None))


def annotated_depth(root: Path, info: KittiSampleInfo) -> np.ndarray:
    """(H, W) float32 depth of the depth benchmark's annotated map of one split line."""
    tail = Path("proj_depth") / "groundtruth" / info.camera / f"{info.frame:010d}.png"
    drive = Path(info.folder).name
    candidates = [root / info.folder / tail, root / "train" / drive / tail, root / "val" / drive / tail]
    path = next((p for p in candidates if p.is_file()), None)
    if path is None:
        raise InputError(f"{candidates[0]}: annotated depth map not found (nor under {root}/train|val/{drive})")
    return read_depth_png(path)


def export_ground_truth(root: str | Path, split: str = "eigen", lines_path: str | Path | None = None) -> GroundTruth:
    """Ground truth of every sample of a split.

    Args:
        root: KITTI raw root (the folder holding the date folders).
        split: ``eigen`` (Velodyne projection) or ``eigen_benchmark`` (annotated maps).
        lines_path: a split file to use instead of the packaged ``<split>/test_files.txt``.

    Raises:
        InputError: missing root, split file, scan, calibration or annotated map (named).
    """
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: KITTI root folder not found")
    samples = split_lines(split, lines_path)
    source = SPLITS[split]
    read = velodyne_depth if source == "velodyne" else annotated_depth
    depths = []
    # A context manager closes the bar before an error message prints; no bar when not a TTY.
    with tqdm(samples, desc=f"export-gt {split}", dynamic_ncols=True, leave=False, disable=None) as bar:
        for info in bar:
            depths.append(read(root, info))
    lines = [info.name for info in samples]
    valid = [int((d > 0).sum()) for d in depths]
    logger.info("%s ground truth of %d frames from %s: %.0f valid pixels per frame on average",
                source, len(depths), root, np.mean(valid) if valid else 0.0)
    return GroundTruth(depths, lines, split, source)


def save_ground_truth(gt: GroundTruth, path: str | Path) -> Path:
    """Write ``gt`` as ``.npz`` (see the module docstring), atomically."""
    path = Path(path)
    shapes = {d.shape for d in gt.depths}
    if len(shapes) == 1:
        data = np.stack(gt.depths).astype(np.float32)
    else:
        data = np.empty(len(gt.depths), dtype=object)
        for i, d in enumerate(gt.depths):
            data[i] = d.astype(np.float32)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, data=data, lines=np.array(gt.lines, dtype=str), split=gt.split, source=gt.source)
    return path


def load_ground_truth(path: str | Path) -> GroundTruth:
    """Read a ground-truth ``.npz`` of :func:`save_ground_truth` (or Monodepth2's ``data``-only file).

    Object arrays (maps of different sizes) need pickle; only open files you trust.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: ground-truth file not found")
    try:
        with np.load(path, allow_pickle=True) as npz:
            data = npz["data"]
            lines = [str(x) for x in npz["lines"]] if "lines" in npz else []
            split = str(npz["split"]) if "split" in npz else path.stem
            source = str(npz["source"]) if "source" in npz else "unknown"
    except (OSError, ValueError, KeyError) as err:
        raise InputError(f"{path}: not a ground-truth .npz with a 'data' array ({err})") from None
    depths = [np.asarray(d, dtype=np.float32) for d in data]
    if any(d.ndim != 2 for d in depths):
        raise InputError(f"{path}: expected (H, W) depth maps in 'data'")
    return GroundTruth(depths, lines, split, source)

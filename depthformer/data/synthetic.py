"""Procedural driving-like video sequences with exact depth, ego-motion and motion masks.

The embedded default dataset of the library (demo, tests, smoke training): a seeded generator
renders a forward drive down a textured street (road with lane markings and a zebra crossing,
sidewalks, building facades with gaps, parked and moving vehicles, crates, a far backdrop of
sky and hills) by vectorised analytic ray casting in numpy. Textures are world-anchored and
mip-mapped and shading is fixed per surface, so brightness constancy holds exactly between
frames except on moving objects: a network can learn depth and pose from it with the
photometric objective (paper §3.4), and the geometry is exact in the conventions of
docs/design.md (geometry): pixel centres at integer coordinates, z-depth in metres,
``T_ctx_tgt`` maps target-camera points to the context camera.

``write_kitti_layout`` stores a sequence in the KITTI raw layout (images, calibration text
files, KITTI-depth-style 16-bit ground-truth PNGs and poses) so the KITTI loader can read it.
"""

from __future__ import annotations

import datetime
import functools
import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from depthformer.data import _synthetic_scene as scene
from depthformer.data import _synthetic_textures as tex

__all__ = ["SyntheticSceneSpec", "SyntheticSequence", "generate_sequence", "write_kitti_layout"]

logger = logging.getLogger(__name__)

_LIGHT = np.array([0.45, -1.0, -0.35]) / np.linalg.norm([0.45, -1.0, -0.35])  # towards the sun
_AMBIENT, _DIFFUSE = 0.55, 0.45
_MARKING_RGB = np.array([0.9, 0.9, 0.85], np.float32)


@dataclass(frozen=True)
class SyntheticSceneSpec:
    """Knobs of a synthetic sequence.

    Attributes:
        height, width: image size in pixels.
        num_frames: N, frames in the sequence.
        num_boxes: vehicles and crates (buildings come in addition).
        moving_fraction: fraction of the boxes that move (rounded to a count).
        static_frames: length of one stretch of frames with identical camera pose (0 = none).
        far_depth: distance of the backdrop ahead of the last camera along the road, metres
            (the backdrop is a sphere of radius ``far_depth`` + half the path length around
            the middle of the drive).
        camera_height: height of the camera above the road, metres.
        focal_scale: ``fx = fy = focal_scale · width`` (0.58 is KITTI-like).
        speed_range: (min, max) forward speed, metres per frame.
        rotation_amplitude_deg: (yaw, pitch, roll) wobble amplitudes, degrees.
    """

    height: int = 192
    width: int = 640
    num_frames: int = 24
    num_boxes: int = 6
    moving_fraction: float = 0.34
    static_frames: int = 3
    far_depth: float = 250.0
    camera_height: float = 1.65
    focal_scale: float = 0.58
    speed_range: tuple[float, float] = (0.5, 1.5)
    rotation_amplitude_deg: tuple[float, float, float] = (1.5, 0.4, 0.3)

    def intrinsics(self) -> np.ndarray:
        """(3, 3) float64 pinhole intrinsics at ``height × width``, pixels."""
        f = self.focal_scale * self.width
        return np.array([[f, 0.0, 0.5 * self.width - 0.5],
                         [0.0, f, 0.5 * self.height - 0.5],
                         [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class SyntheticSequence:
    """A rendered sequence with its exact ground truth.

    Attributes:
        images: (N, H, W, 3) uint8 RGB.
        depths: (N, H, W) float32 z-depth in metres, camera frame of each image; finite, > 0.
        dynamic: (N, H, W) bool, pixels on moving objects.
        K: (3, 3) float64 intrinsics at H×W, pixel centres at integer coordinates.
        T_world_cam: (N, 4, 4) float64 camera-to-world poses.
    """

    images: np.ndarray
    depths: np.ndarray
    dynamic: np.ndarray
    K: np.ndarray
    T_world_cam: np.ndarray

    def T_ctx_tgt(self, ctx: int, tgt: int) -> np.ndarray:
        """(4, 4) float64 pose mapping points in camera ``tgt``'s frame to camera ``ctx``'s.

        ``T_ctx_tgt = inv(T_world_cam[ctx]) @ T_world_cam[tgt]``.
        """
        T_cam_world = np.eye(4)
        R, t = self.T_world_cam[ctx, :3, :3], self.T_world_cam[ctx, :3, 3]
        T_cam_world[:3, :3], T_cam_world[:3, 3] = R.T, -R.T @ t
        return T_cam_world @ self.T_world_cam[tgt]


@dataclass(frozen=True)
class _Materials:
    """Mip-mapped textures of one scene (see ``_synthetic_textures``)."""

    asphalt: tex.MipTexture
    sidewalk: tex.MipTexture
    facades: tuple[tex.MipTexture, ...]
    objects: tuple[tex.MipTexture, ...]
    sky: tex.MipTexture
    sky_v0: float


@functools.lru_cache(maxsize=4)
def _make_materials(seed: int) -> _Materials:
    """Textures of a scene, from their own random stream (cached: they take ~0.5 s)."""
    rng = np.random.default_rng([seed, 0x7E7])

    def mip(tile_texel: tuple[np.ndarray, float]) -> tex.MipTexture:
        tile, texel = tile_texel
        return tex.make_mip(tile, (texel, texel))

    facade_makers = (tex.brick_tile, tex.plaster_tile, tex.panel_tile)
    sky_tile, sky_texel, sky_v0 = tex.sky_tile(rng)
    return _Materials(
        asphalt=mip(tex.asphalt_tile(rng)),
        sidewalk=mip(tex.sidewalk_tile(rng)),
        facades=tuple(mip(make(rng)) for make in facade_makers),
        objects=tuple(mip(tex.object_tile(rng, k)) for k in range(scene.N_OBJECT_MATERIALS)),
        sky=tex.make_mip(sky_tile, sky_texel),
        sky_v0=sky_v0,
    )


def _box_coverage(d: np.ndarray, half_width: float, footprint: np.ndarray) -> np.ndarray:
    """Fraction of a pixel footprint (1-D box, metres) centred at offset ``d`` covered by
    the band ``|d| < half_width`` — exact box-filtered, hence alias-free, markings."""
    lo = np.maximum(d - 0.5 * footprint, -half_width)
    hi = np.minimum(d + 0.5 * footprint, half_width)
    return np.clip(hi - lo, 0.0, None) / footprint


def _periodic_coverage(s: np.ndarray, period: float, half_width: float,
                       footprint: np.ndarray) -> np.ndarray:
    """Box-filtered coverage of bands of ``2·half_width`` repeating every ``period`` metres,
    fading to their mean density once the footprint spans a period."""
    d = np.mod(s + 0.5 * period, period) - 0.5 * period
    fade = np.clip(footprint / period * 2.0 - 1.0, 0.0, 1.0)
    return (1 - fade) * _box_coverage(d, half_width, footprint) + fade * (2 * half_width / period)


def _road_markings(x: np.ndarray, z: np.ndarray, fp_x: np.ndarray, fp_z: np.ndarray,
                   zebra_z: float) -> np.ndarray:
    """Paint coverage in [0, 1] of lane markings at road points (x, z), world metres."""
    dashes = _periodic_coverage(z, 9.0, 1.5, fp_z)
    cov = sum(_box_coverage(x - c, 0.06, fp_x) for c in (-scene.LANE / 2, scene.LANE / 2)) * dashes
    edge = 1.5 * scene.LANE
    cov = cov + sum(_box_coverage(x - c, 0.08, fp_x) for c in (-edge, edge))
    zebra = _periodic_coverage(x, 1.0, 0.25, fp_x) * _box_coverage(z - zebra_z, 2.0, fp_z)
    zebra = zebra * _box_coverage(x, edge - 0.3, fp_x)
    return np.clip(cov + zebra, 0.0, 1.0)


@dataclass(frozen=True)
class _Hits:
    """Flattened per-pixel hit data of one frame (P = H·W pixels)."""

    point: np.ndarray  # (P, 3) world hit point, metres
    dirs: np.ndarray  # (P, 3) world ray directions (camera z = 1)
    ray_norm: np.ndarray  # (P,) |dirs|
    ray_len: np.ndarray  # (P,) distance from the camera to the hit, metres
    hit: np.ndarray  # (P,) -1 backdrop, -2 road, m >= 0 box m
    axis: np.ndarray  # (P,) face axis of box hits
    pixel_angle: float  # radians per pixel at the principal point (1 / fx)


def _sample_anisotropic(texture: tex.MipTexture, x: np.ndarray, z: np.ndarray,
                        fp_minor: np.ndarray, fp_major: np.ndarray, major: np.ndarray,
                        taps: int = 4) -> np.ndarray:
    """Ground-plane lookup averaging ``taps`` mip samples along the footprint's long axis.

    Args:
        texture: the material.
        x, z: (P,) ground coordinates, world metres.
        fp_minor, fp_major: (P,) footprint across / along the viewing direction, metres.
        major: (P, 2) unit (x, z) direction of the footprint's long axis.
        taps: samples along the long axis.

    Returns:
        (P, 3) float32 albedo.
    """
    fp = np.maximum(fp_minor, fp_major / taps)
    out = np.zeros((x.size, 3), np.float32)
    for k in range(taps):
        off = ((k + 0.5) / taps - 0.5) * fp_major
        out += texture.sample(x + off * major[:, 0], z + off * major[:, 1], fp)
    return out / taps


def _shade_ground(h: _Hits, idx: np.ndarray, mats: _Materials, zebra_z: float) -> np.ndarray:
    """(len(idx), 3) colour of road/sidewalk pixels."""
    x, z = h.point[idx, 0], h.point[idx, 2]
    fp_x = h.ray_len[idx] * h.pixel_angle
    d = h.dirs[idx]
    cos = np.maximum(d[:, 1] / h.ray_norm[idx], 1e-3)
    fp_z = fp_x / cos  # the footprint stretches along the ray's horizontal direction
    major = d[:, [0, 2]] / np.maximum(np.hypot(d[:, 0], d[:, 2]), 1e-12)[:, None]
    road = np.abs(x) < scene.ROAD_HALF
    rgb = np.empty((len(idx), 3), np.float32)
    for sel, texture in ((road, mats.asphalt), (~road, mats.sidewalk)):
        rgb[sel] = _sample_anisotropic(texture, x[sel], z[sel], fp_x[sel], fp_z[sel],
                                       major[sel])
    paint = (_road_markings(x, z, fp_x, fp_z, zebra_z) * road)[:, None].astype(np.float32)
    rgb = rgb * (1 - paint) + _MARKING_RGB * paint
    return rgb * np.float32(_AMBIENT + _DIFFUSE * max(-_LIGHT[1], 0.0))


def _shade_boxes(h: _Hits, idx: np.ndarray, mats: _Materials, boxes: scene.Boxes,
                 lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(len(idx), 3) colour of box pixels; textures on face coordinates (metres)."""
    m, ax = h.hit[idx], h.axis[idx].astype(np.int64)
    building = boxes.is_building[m]
    local = h.point[idx] - np.where(building[:, None], 0.0, lo[m])  # objects: own corner
    height = hi[m, 1] - h.point[idx, 1]  # height above the box's base
    u = np.where(ax == 0, local[:, 2], local[:, 0])
    v = np.where(ax == 1, local[:, 2], height)
    d = h.dirs[idx]
    d_ax = np.take_along_axis(d, ax[:, None], axis=1)[:, 0]
    cos = np.maximum(np.abs(d_ax) / h.ray_norm[idx], 1e-3)
    footprint = h.ray_len[idx] * h.pixel_angle / cos
    rgb = np.zeros((len(idx), 3), np.float32)
    # one texture slot per box: facade materials first, then object materials
    slot = np.where(boxes.is_building, boxes.material, scene.N_FACADE_MATERIALS + boxes.material)
    slot = slot[m]
    for k, texture in enumerate(mats.facades + mats.objects):
        sel = np.flatnonzero(slot == k)
        if sel.size:
            rgb[sel] = texture.sample(u[sel], v[sel], footprint[sel])
    rgb *= boxes.tint[m]
    n_dot_l = -np.sign(d_ax) * _LIGHT[ax]  # the entered face's normal points against the ray
    return rgb * (_AMBIENT + _DIFFUSE * np.maximum(n_dot_l, 0.0))[:, None].astype(np.float32)


def _shade_backdrop(h: _Hits, idx: np.ndarray, mats: _Materials, center: np.ndarray,
                    radius: float) -> np.ndarray:
    """(len(idx), 3) colour of backdrop pixels, textured by direction from the sphere centre."""
    q = h.point[idx] - center
    az = np.arctan2(q[:, 0], q[:, 2])
    el = np.arctan2(-q[:, 1], np.hypot(q[:, 0], q[:, 2]))
    footprint = h.ray_len[idx] * h.pixel_angle / radius
    return mats.sky.sample(az, mats.sky_v0 - el, footprint)


@dataclass(frozen=True)
class _Scene:
    """Everything fixed over a sequence."""

    spec: SyntheticSceneSpec
    K: np.ndarray
    poses: np.ndarray
    boxes: scene.Boxes
    mats: _Materials
    center: np.ndarray
    radius: float
    zebra_z: float
    cam_dirs: np.ndarray  # (H, W, 3) K⁻¹ [u, v, 1]ᵀ
    cam_norm: np.ndarray  # (H·W,) |K⁻¹ [u, v, 1]ᵀ| (rotation-invariant)


def _render_frame(s: _Scene, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render frame i -> (image (H, W, 3) uint8, depth (H, W) float32, dynamic (H, W) bool)."""
    R, origin = s.poses[i, :3, :3], s.poses[i, :3, 3]
    dirs = s.cam_dirs @ R.T  # (H, W, 3) world directions
    lo, hi = s.boxes.at_frame(i)
    t, hit, axis = scene.cast_rays(origin, dirs, R.T, s.K, lo, hi, s.spec.camera_height,
                                   s.center, s.radius)
    flat_dirs = dirs.reshape(-1, 3)
    flat_t = t.reshape(-1)
    h = _Hits(point=origin + flat_t[:, None] * flat_dirs, dirs=flat_dirs,
              ray_norm=s.cam_norm, ray_len=flat_t * s.cam_norm, hit=hit.reshape(-1),
              axis=axis.reshape(-1), pixel_angle=1.0 / s.K[0, 0])
    rgb = np.zeros((flat_t.size, 3), np.float32)
    idx = np.flatnonzero(h.hit == -2)
    rgb[idx] = _shade_ground(h, idx, s.mats, s.zebra_z)
    idx = np.flatnonzero(h.hit >= 0)
    rgb[idx] = _shade_boxes(h, idx, s.mats, s.boxes, lo, hi)
    idx = np.flatnonzero(h.hit == -1)
    rgb[idx] = _shade_backdrop(h, idx, s.mats, s.center, s.radius)
    image = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8).reshape(*t.shape, 3)
    dynamic = (hit >= 0) & s.boxes.moving[np.maximum(hit, 0)]
    return image, t.astype(np.float32), dynamic


def _check_spec(spec: SyntheticSceneSpec) -> None:
    if spec.height < 8 or spec.width < 8:
        raise ValueError(f"spec.height/width must be >= 8, got {spec.height}×{spec.width}")
    if spec.num_frames < 1:
        raise ValueError(f"spec.num_frames must be >= 1, got {spec.num_frames}")
    if not 0 <= spec.static_frames <= spec.num_frames:
        raise ValueError(f"spec.static_frames must be in [0, num_frames={spec.num_frames}], "
                         f"got {spec.static_frames}")
    if not 0.0 <= spec.moving_fraction <= 1.0:
        raise ValueError(f"spec.moving_fraction must be in [0, 1], got {spec.moving_fraction}")
    if spec.num_boxes < 0:
        raise ValueError(f"spec.num_boxes must be >= 0, got {spec.num_boxes}")
    if not 0.0 < spec.speed_range[0] <= spec.speed_range[1]:
        raise ValueError(f"spec.speed_range must be 0 < min <= max, got {spec.speed_range}")
    if spec.far_depth <= 10.0 or spec.camera_height <= 0.0:
        raise ValueError("spec.far_depth must be > 10 m and spec.camera_height > 0 m, got "
                         f"{spec.far_depth}, {spec.camera_height}")


def generate_sequence(seed: int,
                      spec: SyntheticSceneSpec = SyntheticSceneSpec()) -> SyntheticSequence:
    """Render a deterministic synthetic driving sequence.

    Args:
        seed: seed of ``np.random.default_rng``; the same seed and spec give bit-identical
            output, different seeds give different scenes.
        spec: scene knobs.

    Returns:
        The sequence: N images, z-depths, motion masks, K and camera-to-world poses.
    """
    _check_spec(spec)
    rng = np.random.default_rng(seed)
    K = spec.intrinsics()
    poses = scene.make_trajectory(rng, spec.num_frames, spec.static_frames, spec.speed_range,
                                  spec.rotation_amplitude_deg)
    path = float(poses[-1, 2, 3] - poses[0, 2, 3])
    center = np.array([0.0, 0.0, 0.5 * (poses[0, 2, 3] + poses[-1, 2, 3])])
    radius = spec.far_depth + 0.5 * path
    num_moving = int(round(spec.num_boxes * spec.moving_fraction))
    boxes = scene.make_boxes(rng, poses, spec.num_boxes, num_moving, spec.camera_height,
                             view_ahead=min(150.0, 0.8 * spec.far_depth))
    mats = _make_materials(seed)
    zebra_z = float(poses[0, 2, 3] + rng.uniform(8.0, 12.0 + path))
    v, u = np.mgrid[0:spec.height, 0:spec.width].astype(np.float64)
    # K⁻¹ [u, v, 1]ᵀ written out so that the z component is exactly 1 (t = z-depth)
    cam_dirs = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    s = _Scene(spec=spec, K=K, poses=poses, boxes=boxes, mats=mats, center=center,
               radius=radius, zebra_z=zebra_z, cam_dirs=cam_dirs,
               cam_norm=np.sqrt((cam_dirs**2).sum(-1)).reshape(-1))
    frames = [_render_frame(s, i) for i in range(spec.num_frames)]
    logger.debug("rendered %d synthetic frames of %dx%d", spec.num_frames, spec.height,
                 spec.width)
    return SyntheticSequence(images=np.stack([f[0] for f in frames]),
                             depths=np.stack([f[1] for f in frames]),
                             dynamic=np.stack([f[2] for f in frames]), K=K, T_world_cam=poses)


def _calib_line(key: str, values: np.ndarray | list[float]) -> str:
    return f"{key}: " + " ".join(f"{float(x):e}" for x in np.ravel(values))


def _calib_time(date: str) -> str:
    try:
        day = datetime.datetime.strptime(date, "%Y_%m_%d")
    except ValueError:
        day = datetime.datetime(2011, 1, 1)
    return day.strftime("%d-%b-%Y") + " 12:00:00"


def _write_calibration(date_dir: Path, K: np.ndarray, width: int, height: int,
                       date: str) -> None:
    """Write KITTI raw calibration files: every camera gets K, no distortion, no baseline."""
    size = [width, height]
    P = np.concatenate([K, np.zeros((3, 1))], axis=1)
    lines = [f"calib_time: {_calib_time(date)}", _calib_line("corner_dist", [9.95e-02])]
    for cam in ("00", "01", "02", "03"):
        lines += [_calib_line(f"S_{cam}", size), _calib_line(f"K_{cam}", K),
                  _calib_line(f"D_{cam}", np.zeros(5)), _calib_line(f"R_{cam}", np.eye(3)),
                  _calib_line(f"T_{cam}", np.zeros(3)), _calib_line(f"S_rect_{cam}", size),
                  _calib_line(f"R_rect_{cam}", np.eye(3)), _calib_line(f"P_rect_{cam}", P)]
    (date_dir / "calib_cam_to_cam.txt").write_text("\n".join(lines) + "\n")
    # nominal velodyne (x forward, y left, z up) to camera (x right, y down, z forward) axes
    velo_R = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    velo = [f"calib_time: {_calib_time(date)}", _calib_line("R", velo_R),
            _calib_line("T", np.zeros(3)), _calib_line("delta_f", np.zeros(2)),
            _calib_line("delta_c", np.zeros(2))]
    (date_dir / "calib_velo_to_cam.txt").write_text("\n".join(velo) + "\n")
    imu = [f"calib_time: {_calib_time(date)}", _calib_line("R", np.eye(3)),
           _calib_line("T", np.zeros(3))]
    (date_dir / "calib_imu_to_velo.txt").write_text("\n".join(imu) + "\n")


def write_kitti_layout(sequence: SyntheticSequence, root: str | Path, date: str = "2011_01_01",
                       drive: int = 1) -> Path:
    """Write a sequence in the KITTI raw layout (plus KITTI-depth-style ground truth).

    Layout under ``root``::

        <date>/calib_cam_to_cam.txt, calib_velo_to_cam.txt, calib_imu_to_velo.txt
        <date>/<date>_drive_<drive:04d>_sync/image_02/data/<frame:010d>.png   RGB images
        <date>/<date>_drive_<drive:04d>_sync/image_02/timestamps.txt         10 Hz
        <date>/<date>_drive_<drive:04d>_sync/proj_depth/groundtruth/image_02/<frame:010d>.png
            uint16 depth, value = round(depth · 256) clipped to 65535 (0 = invalid)
        <date>/<date>_drive_<drive:04d>_sync/poses.txt   top 3×4 of T_world_cam per frame

    All cameras (00–03) get ``P_rect = [K | 0]``; only image_02 is written.

    Args:
        sequence: the sequence to write.
        root: dataset root folder (created if missing).
        date: KITTI date folder name, ``YYYY_MM_DD``.
        drive: drive number.

    Returns:
        Path of the drive folder ``<root>/<date>/<date>_drive_<drive:04d>_sync``.
    """
    n, height, width = sequence.depths.shape
    date_dir = Path(root) / date
    drive_dir = date_dir / f"{date}_drive_{drive:04d}_sync"
    image_dir = drive_dir / "image_02" / "data"
    depth_dir = drive_dir / "proj_depth" / "groundtruth" / "image_02"
    for folder in (image_dir, depth_dir):
        folder.mkdir(parents=True, exist_ok=True)
    _write_calibration(date_dir, sequence.K, width, height, date)
    for i in range(n):
        name = f"{i:010d}.png"
        if not cv2.imwrite(str(image_dir / name), sequence.images[i][..., ::-1]):
            raise OSError(f"could not write {image_dir / name}")
        depth_png = np.clip(np.rint(sequence.depths[i].astype(np.float64) * 256.0), 0, 65535)
        cv2.imwrite(str(depth_dir / name), depth_png.astype(np.uint16))
    start = _calib_time(date).split()[0]
    day = datetime.datetime.strptime(start, "%d-%b-%Y").replace(hour=12)
    stamps = [(day + datetime.timedelta(seconds=0.1 * i)).strftime("%Y-%m-%d %H:%M:%S.%f")
              + "000" for i in range(n)]
    (drive_dir / "image_02" / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    rows = [" ".join(f"{x:.12e}" for x in T[:3].ravel()) for T in sequence.T_world_cam]
    (drive_dir / "poses.txt").write_text("\n".join(rows) + "\n")
    logger.info("wrote %d synthetic frames to %s", n, drive_dir)
    return drive_dir

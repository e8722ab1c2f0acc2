"""Scene layout, camera trajectory and analytic ray casting for ``synthetic.py``.

World frame: the first camera's frame at the start of the drive (x right, y down, z forward).
The road is the plane ``y = camera_height``; buildings and objects are axis-aligned boxes
standing on it; a sphere of large radius around the middle of the drive is the far backdrop
(sky and distant hills), so every ray hits something at a finite depth.

Rays are parametrised as ``P = o + t · R K⁻¹ [u, v, 1]ᵀ``; since the camera-frame direction
has unit z, the ray parameter ``t`` of the nearest hit *is* the z-depth of that pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

NEAR = 0.05  # metres; hits closer than this along z are ignored
LANE = 3.5  # metres; lane width, the camera drives in the lane x ∈ [-1.75, 1.75]
ROAD_HALF = 7.0  # metres; road edge (two lanes each side + a parking strip up to 7 m)
N_FACADE_MATERIALS = 3
N_OBJECT_MATERIALS = 2


@dataclass(frozen=True)
class Boxes:
    """Axis-aligned boxes (buildings first, then objects) of a scene.

    Attributes:
        lo: (M, 3) minimum corner at frame 0, world frame, metres.
        hi: (M, 3) maximum corner at frame 0, world frame, metres.
        velocity: (M, 3) displacement per frame, world frame, metres (zero for static boxes).
        material: (M,) int, facade material for buildings, object material for objects.
        tint: (M, 3) float32 RGB multiplier of the material's albedo.
        is_building: (M,) bool; building textures are world-anchored, object textures are
            anchored to the box's own corner (they move with it).
    """

    lo: np.ndarray
    hi: np.ndarray
    velocity: np.ndarray
    material: np.ndarray
    tint: np.ndarray
    is_building: np.ndarray

    @property
    def moving(self) -> np.ndarray:
        """(M,) bool, boxes with a non-zero velocity."""
        return np.any(self.velocity != 0.0, axis=1)

    def at_frame(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi), each (M, 3) world metres, of the boxes at frame ``i``."""
        shift = self.velocity * float(i)
        return self.lo + shift, self.hi + shift


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Camera-to-world rotation ``R_y(yaw) R_x(pitch) R_z(roll)`` (radians) -> (3, 3)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    r_y = np.array([[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])
    r_x = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    r_z = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])
    return r_y @ r_x @ r_z


def make_trajectory(rng: np.random.Generator, num_frames: int, static_frames: int,
                    speed_range: tuple[float, float],
                    amplitudes_deg: tuple[float, float, float]) -> np.ndarray:
    """Forward drive with smooth speed changes, yaw/pitch/roll wobble and one static stretch.

    Rotations are sinusoids of the distance driven in frames (``tau``), so they freeze while
    the car stands still: the ``static_frames`` frames of the stretch have identical poses.

    Args:
        rng: random generator.
        num_frames: N.
        static_frames: length of the static stretch (0 or 1: none).
        speed_range: (min, max) speed in metres per frame.
        amplitudes_deg: (yaw, pitch, roll) amplitudes in degrees.

    Returns:
        (N, 4, 4) float64 camera-to-world poses ``T_world_cam``.
    """
    moving = np.ones(num_frames - 1, bool)  # step i moves the camera from frame i to i + 1
    if static_frames > 1:
        lo = min(num_frames // 4, num_frames - static_frames)
        start = int(rng.integers(lo, num_frames - static_frames + 1))
        moving[start:start + static_frames - 1] = False
    tau = np.concatenate([[0.0], np.cumsum(moving)])
    s_lo, s_hi = speed_range
    base = rng.uniform(s_lo + 0.25 * (s_hi - s_lo), s_hi - 0.25 * (s_hi - s_lo))
    speed = base + 0.25 * (s_hi - s_lo) * np.sin(2 * np.pi * tau / rng.uniform(15, 30)
                                                 + rng.uniform(0, 2 * np.pi))
    speed = np.clip(speed, s_lo, s_hi)
    periods = (rng.uniform(25, 40), rng.uniform(8, 16), rng.uniform(10, 20))
    angles = [np.deg2rad(a * rng.uniform(0.6, 1.0))
              * np.sin(2 * np.pi * tau / p + rng.uniform(0, 2 * np.pi))
              for a, p in zip(amplitudes_deg, periods)]
    poses = np.tile(np.eye(4), (num_frames, 1, 1))
    pos = np.zeros(3)
    for i in range(num_frames):
        poses[i, :3, :3] = _rotation(angles[0][i], angles[1][i], angles[2][i])
        poses[i, :3, 3] = pos
        if i < num_frames - 1 and moving[i]:
            yaw = angles[0][i]
            pos = pos + speed[i] * np.array([np.sin(yaw), 0.0, np.cos(yaw)])
    return poses


def _buildings(rng: np.random.Generator, z_start: float, z_end: float,
               ground_y: float) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Rows of buildings on both sides with gaps: list of (lo, hi, material)."""
    out = []
    for side in (-1.0, 1.0):
        z = z_start - rng.uniform(0, 10)
        while z < z_end:
            length = rng.uniform(8, 30)
            setback = rng.uniform(ROAD_HALF + 2.0, ROAD_HALF + 9.0)
            height = rng.uniform(6, 25)
            x_near, x_far = side * setback, side * (setback + rng.uniform(8, 15))
            lo = np.array([min(x_near, x_far), ground_y - height, z])
            hi = np.array([max(x_near, x_far), ground_y, z + length])
            out.append((lo, hi, int(rng.integers(N_FACADE_MATERIALS))))
            z += length + (rng.uniform(3, 15) if rng.random() < 0.6 else 0.0)
    return out


def _objects(rng: np.random.Generator, num_boxes: int, num_moving: int, num_frames: int,
             z_mid: float, z_end: float, ground_y: float) -> list[tuple]:
    """Vehicles and street furniture: list of (lo, hi, velocity) at frame 0.

    Moving boxes drive in the two lanes beside the camera's (oncoming on the left, same
    direction on the right; one speed per lane, so they never run into each other) and are
    ahead of the camera around the middle of the sequence, so they are seen. Static boxes are
    parked cars on the parking strip and crates/pillars on the sidewalk.
    """
    out = []
    lane_speed = {-1: -rng.uniform(0.4, 1.2), 1: rng.uniform(0.3, 1.5)}
    lane_next = {-1: z_mid + rng.uniform(10, 25), 1: z_mid + rng.uniform(8, 20)}
    for k in range(num_moving):
        side = -1 if k % 2 == 0 else 1
        w, h, length = rng.uniform(1.6, 1.9), rng.uniform(1.3, 1.8), rng.uniform(3.5, 4.8)
        x = side * LANE + rng.uniform(-0.3, 0.3)
        z = lane_next[side] - lane_speed[side] * (num_frames // 2)  # position at frame 0
        lane_next[side] += length + rng.uniform(6, 15)
        lo = np.array([x - w / 2, ground_y - h, z])
        out.append((lo, lo + np.array([w, h, length]), np.array([0.0, 0.0, lane_speed[side]])))
    for _ in range(num_boxes - num_moving):
        side = rng.choice([-1.0, 1.0])
        z = rng.uniform(z_mid - 5, z_end)
        if rng.random() < 0.6:  # parked car
            w, h, length = rng.uniform(1.6, 1.8), rng.uniform(1.3, 1.7), rng.uniform(3.5, 4.8)
            x = side * (ROAD_HALF - 0.95)
        else:  # crate / pillar on the sidewalk
            w = h = rng.uniform(0.5, 1.2)
            length, h = w, rng.uniform(0.6, 2.5)
            x = side * (ROAD_HALF + rng.uniform(0.8, 1.6))
        lo = np.array([x - w / 2, ground_y - h, z])
        out.append((lo, lo + np.array([w, h, length]), np.zeros(3)))
    return out


def make_boxes(rng: np.random.Generator, poses: np.ndarray, num_boxes: int, num_moving: int,
               ground_y: float, view_ahead: float) -> Boxes:
    """Lay out buildings and objects along the trajectory.

    Args:
        rng: random generator.
        poses: (N, 4, 4) camera-to-world poses.
        num_boxes: number of objects (vehicles, crates), buildings not included.
        num_moving: how many of the objects move.
        ground_y: world y of the road plane, metres.
        view_ahead: how far beyond the last camera buildings are placed, metres.
    """
    z_first, z_last = poses[0, 2, 3], poses[-1, 2, 3]
    builds = _buildings(rng, z_first - 20.0, z_last + view_ahead, ground_y)
    objs = _objects(rng, num_boxes, num_moving, len(poses), 0.5 * (z_first + z_last),
                    z_last + 40.0, ground_y)
    lo = np.array([b[0] for b in builds] + [o[0] for o in objs]).reshape(-1, 3)
    hi = np.array([b[1] for b in builds] + [o[1] for o in objs]).reshape(-1, 3)
    vel = np.array([np.zeros(3) for _ in builds] + [o[2] for o in objs]).reshape(-1, 3)
    material = np.array([b[2] for b in builds]
                        + list(rng.integers(N_OBJECT_MATERIALS, size=len(objs))), int)
    tint = np.concatenate([rng.uniform(0.65, 1.1, (len(builds), 3)),
                           rng.uniform(0.3, 1.3, (len(objs), 3))]).astype(np.float32)
    is_building = np.arange(len(lo)) < len(builds)
    return Boxes(lo=lo, hi=hi, velocity=vel, material=material, tint=tint,
                 is_building=is_building)


_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if bin(a ^ b).count("1") == 1])  # the 12 edges of a box, corner indices


def box_pixel_bounds(lo: np.ndarray, hi: np.ndarray, R_cam_world: np.ndarray,
                     origin: np.ndarray, K: np.ndarray, height: int,
                     width: int) -> tuple[int, int, int, int] | None:
    """Pixel rectangle covering a box's image (clipped at the near plane), or None if unseen.

    Args:
        lo, hi: (3,) box corners, world metres.
        R_cam_world: (3, 3) world-to-camera rotation.
        origin: (3,) camera centre, world metres.
        K: (3, 3) intrinsics.
        height, width: image size.

    Returns:
        (row0, row1, col0, col1), half-open, or None.
    """
    bits = (np.arange(8)[:, None] >> np.arange(3)) & 1
    corners = np.where(bits == 1, hi, lo)  # (8, 3)
    cam = (corners - origin) @ R_cam_world.T
    z = cam[:, 2]
    pts = [cam[z >= NEAR]]
    a, b = _EDGES[:, 0], _EDGES[:, 1]
    cross = (z[a] - NEAR) * (z[b] - NEAR) < 0
    if cross.any():
        s = ((NEAR - z[a][cross]) / (z[b][cross] - z[a][cross]))[:, None]
        pts.append(cam[a][cross] + s * (cam[b][cross] - cam[a][cross]))
    pts = np.concatenate(pts)
    if len(pts) == 0:
        return None
    uv = pts @ K.T
    u, v = uv[:, 0] / uv[:, 2], uv[:, 1] / uv[:, 2]
    c0, c1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, width)
    r0, r1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, height)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


def cast_rays(origin: np.ndarray, dirs: np.ndarray, R_cam_world: np.ndarray, K: np.ndarray,
              lo: np.ndarray, hi: np.ndarray, ground_y: float, sphere_center: np.ndarray,
              sphere_radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest hit of every pixel's ray with the backdrop sphere, the road and the boxes.

    Args:
        origin: (3,) camera centre, world metres.
        dirs: (H, W, 3) world-frame ray directions ``R K⁻¹ [u, v, 1]ᵀ`` (camera z = 1).
        R_cam_world: (3, 3) world-to-camera rotation (for box culling).
        K: (3, 3) intrinsics.
        lo, hi: (M, 3) box corners at this frame, world metres.
        ground_y: world y of the road plane, metres.
        sphere_center: (3,) backdrop centre, world metres.
        sphere_radius: backdrop radius, metres (the camera is inside).

    Returns:
        t: (H, W) float64 z-depth of the nearest hit, metres.
        hit: (H, W) int32: -1 backdrop, -2 road, ``m ≥ 0`` box m.
        axis: (H, W) int8 axis (0, 1, 2) of the box face that was hit (-1 if not a box).
    """
    height, width = dirs.shape[:2]
    oc = origin - sphere_center
    a = dirs[..., 0] ** 2 + dirs[..., 1] ** 2 + dirs[..., 2] ** 2
    b = dirs @ oc
    c = oc @ oc - sphere_radius**2
    t = (-b + np.sqrt(b * b - a * c)) / a  # larger root (camera inside the sphere)
    hit = np.full((height, width), -1, np.int32)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = (ground_y - origin[1]) / dirs[..., 1]
    on_ground = (dirs[..., 1] > 0) & (t_ground > NEAR) & (t_ground < t)
    t = np.where(on_ground, t_ground, t)
    hit[on_ground] = -2
    axis = np.full((height, width), -1, np.int8)
    for m in range(len(lo)):
        bounds = box_pixel_bounds(lo[m], hi[m], R_cam_world, origin, K, height, width)
        if bounds is None:
            continue
        r0, r1, c0, c1 = bounds
        d = dirs[r0:r1, c0:c1]  # (h', w', 3)
        with np.errstate(divide="ignore"):
            inv = 1.0 / np.where(d == 0.0, 1e-30, d)
        t1, t2 = (lo[m] - origin) * inv, (hi[m] - origin) * inv
        t_in, t_out = np.minimum(t1, t2), np.maximum(t1, t2)
        # max/min over the 3 slabs written out: numpy reductions over a last axis of 3 are slow
        t_near = np.maximum(np.maximum(t_in[..., 0], t_in[..., 1]), t_in[..., 2])
        t_far = np.minimum(np.minimum(t_out[..., 0], t_out[..., 1]), t_out[..., 2])
        t_sub = t[r0:r1, c0:c1]
        sel = (t_near <= t_far) & (t_near > NEAR) & (t_near < t_sub)
        if not sel.any():
            continue
        t_sub[sel] = t_near[sel]
        hit[r0:r1, c0:c1][sel] = m
        axis[r0:r1, c0:c1][sel] = t_in[sel].argmax(axis=-1)
    return t, hit, axis

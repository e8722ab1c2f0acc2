"""Procedural, world-anchored textures for the synthetic driving scenes (``synthetic.py``).

Every material is a periodic RGB tile (albedo in ``[0, 1]``) with a physical texel size, stored
as a mip pyramid. Surfaces look textures up by their own surface coordinates in metres (or
radians for the sky backdrop), so the same world point has the same colour in every frame.
Sampling is trilinear: the mip level follows the pixel's footprint on the surface, which keeps
distant surfaces free of aliasing and therefore consistent under warping between frames.

Tiles are built from periodic fractal noise (white noise shaped by a ``1/f^beta`` amplitude
spectrum in the Fourier domain) plus bricks, paving tiles, windows, panels and stripes.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

TILE = 512  # texels per tile side (a power of two, so the pyramid halves exactly)
_REMAP_COLS = 1024  # cv2.remap needs maps below SHRT_MAX per side: points are laid out in rows


@dataclass(frozen=True)
class MipTexture:
    """A periodic RGB tile with its mip pyramid, packed into one atlas.

    Level ``l`` (``h0 / 2**l × w0 / 2**l`` texels) sits in the atlas at rows
    ``row0[l] … row0[l] + h_l - 1`` and columns ``1 … w_l``, with a one-texel border copied
    from the opposite edge, so bilinear lookups wrap inside the atlas and one ``cv2.remap``
    serves pixels of different levels.

    Attributes:
        atlas: (sum(h_l + 2), w0 + 2, 3) float32 albedo.
        texel: size of one level-0 texel in surface units (metres, or radians for the sky),
            along ``(u, v)``.
        sizes: (L, 2) int, (h_l, w_l) of each level.
        row0: (L,) float64, atlas row of texel row 0 of each level (inside its border).
    """

    atlas: np.ndarray
    texel: tuple[float, float]
    sizes: np.ndarray
    row0: np.ndarray

    def sample(self, u: np.ndarray, v: np.ndarray, footprint: np.ndarray) -> np.ndarray:
        """Trilinearly sample the tile at surface coordinates.

        Args:
            u: (P,) surface coordinate along the tile's width, surface units.
            v: (P,) surface coordinate along the tile's height, surface units.
            footprint: (P,) size of the pixel's footprint on the surface, surface units.

        Returns:
            (P, 3) float32 albedo.
        """
        if u.size == 0:
            return np.zeros((0, 3), np.float32)
        top = len(self.sizes) - 1
        level = np.clip(np.log2(np.maximum(footprint / self.texel[0], 1.0)), 0.0, top)
        lvl0 = np.minimum(level.astype(np.int64), top)
        frac = (level - lvl0).astype(np.float32)[:, None]
        a_u, a_v = u / self.texel[0], v / self.texel[1]  # level-0 texel units
        fine = self._lookup(a_u, a_v, lvl0)
        coarse = self._lookup(a_u, a_v, np.minimum(lvl0 + 1, top))
        return fine + frac * (coarse - fine)

    def _lookup(self, a_u: np.ndarray, a_v: np.ndarray, lvl: np.ndarray) -> np.ndarray:
        """Bilinear lookup at (P,) level-0 texel coordinates and integer levels -> (P, 3)."""
        inv_scale = np.ldexp(1.0, -lvl)
        # texel centres sit at (i + 0.5) texels, cv2 puts them at integer coordinates
        x = np.mod(a_u * inv_scale - 0.5, self.sizes[0, 1] * inv_scale) + 1.0
        y = np.mod(a_v * inv_scale - 0.5, self.sizes[0, 0] * inv_scale) + self.row0[lvl]
        return _remap_points(self.atlas, x, y)


def _remap_points(atlas: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear lookup of ``atlas`` (h, w, 3) at (P,) texel coordinates -> (P, 3)."""
    n = x.size
    rows = -(-n // _REMAP_COLS)
    mx = np.zeros(rows * _REMAP_COLS, np.float32)
    my = np.zeros(rows * _REMAP_COLS, np.float32)
    mx[:n] = x
    my[:n] = y
    shape = (rows, _REMAP_COLS)
    res = cv2.remap(atlas, mx.reshape(shape), my.reshape(shape), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return res.reshape(-1, 3)[:n]


def make_mip(tile: np.ndarray, texel: tuple[float, float], min_size: int = 4) -> MipTexture:
    """Build the mip pyramid of a periodic tile by 2×2 box averaging (keeps it periodic).

    Args:
        tile: (h0, w0, 3) albedo in [0, 1], h0 and w0 powers of two.
        texel: level-0 texel size in surface units along (u, v).
        min_size: smallest level's shorter side in texels.
    """
    levels = [np.ascontiguousarray(np.clip(tile, 0.0, 1.0), dtype=np.float32)]
    while min(levels[-1].shape[:2]) > min_size:
        prev = levels[-1]
        size = (prev.shape[1] // 2, prev.shape[0] // 2)  # (w, h); INTER_AREA = 2×2 mean here
        levels.append(cv2.resize(prev, size, interpolation=cv2.INTER_AREA))
    sizes = np.array([lv.shape[:2] for lv in levels])
    row0 = np.concatenate([[0], np.cumsum(sizes[:, 0] + 2)[:-1]])
    atlas = np.zeros((int(np.sum(sizes[:, 0] + 2)), int(sizes[0, 1]) + 2, 3), np.float32)
    for lv, r in zip(levels, row0):
        padded = np.pad(lv, ((1, 1), (1, 1), (0, 0)), mode="wrap")
        atlas[r:r + padded.shape[0], :padded.shape[1]] = padded
    return MipTexture(atlas=atlas, texel=texel, sizes=sizes, row0=row0 + 1.0)


def fractal_noise(rng: np.random.Generator, shape: tuple[int, int], beta: float = 1.0,
                  min_freq: float = 1.0, max_freq: float | None = None) -> np.ndarray:
    """Periodic fractal noise of zero mean and unit standard deviation.

    Args:
        rng: random generator.
        shape: (h, w) of the tile in texels.
        beta: amplitude spectrum exponent, ``|F(f)| ~ f^-beta`` (1 = equal energy per octave).
        min_freq: lowest frequency kept, cycles per tile.
        max_freq: highest frequency kept, cycles per tile (default: Nyquist).

    Returns:
        (h, w) float32 noise.
    """
    h, w = shape
    fy = np.fft.fftfreq(h)[:, None] * h
    fx = np.fft.rfftfreq(w)[None, :] * w
    freq = np.sqrt(fx**2 + fy**2)
    keep = freq >= min_freq
    if max_freq is not None:
        keep &= freq <= max_freq
    amp = np.where(keep, np.maximum(freq, 1e-6) ** -beta, 0.0)
    spec = np.fft.rfft2(rng.standard_normal(shape)) * amp
    noise = np.fft.irfft2(spec, s=shape)
    noise -= noise.mean()
    return (noise / max(float(noise.std()), 1e-12)).astype(np.float32)


def _grid(texel: float) -> tuple[np.ndarray, np.ndarray]:
    """Texel-centre coordinates (x, y) in metres of a TILE×TILE tile, each (TILE, TILE)."""
    c = (np.arange(TILE) + 0.5) * texel
    return np.meshgrid(c, c)


def _rgb(gray: np.ndarray, color: tuple[float, float, float]) -> np.ndarray:
    """(h, w) intensity times an RGB colour -> (h, w, 3)."""
    return gray[..., None] * np.asarray(color, np.float32)


def _windows(x: np.ndarray, y: np.ndarray, size: float, nx: int, ny: int,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Window grid: returns (glass mask, frame mask), each (TILE, TILE) float32 in {0, 1}."""
    cw, ch = size / nx, size / ny
    fx, fy = np.mod(x, cw) / cw, np.mod(y, ch) / ch
    wx, wy = rng.uniform(0.22, 0.32), rng.uniform(0.2, 0.3)
    frame_x, frame_y = 0.06 / cw, 0.06 / ch  # 6 cm frames, in cell units
    outer = (np.abs(fx - 0.5) < wx + frame_x) & (np.abs(fy - 0.55) < wy + frame_y)
    glass = (np.abs(fx - 0.5) < wx) & (np.abs(fy - 0.55) < wy)
    return glass.astype(np.float32), (outer & ~glass).astype(np.float32)


def _with_windows(base: np.ndarray, x: np.ndarray, y: np.ndarray, size: float,
                  rng: np.random.Generator) -> np.ndarray:
    """Overlay a window grid (dark glass with reflections, light frames) on a facade tile."""
    glass, frame = _windows(x, y, size, nx=4, ny=3, rng=rng)
    refl = 0.5 + 0.5 * np.tanh(fractal_noise(rng, (TILE, TILE), beta=1.3, min_freq=2))
    glass_rgb = _rgb(0.12 + 0.25 * refl, (0.75, 0.85, 1.0))
    out = base * (1 - glass - frame)[..., None] + glass_rgb * glass[..., None]
    return out + _rgb(frame, (0.85, 0.85, 0.82))


def asphalt_tile(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Road asphalt: patches, cracks-like mid frequencies and fine grain. Returns (tile, texel m)."""
    n_low = fractal_noise(rng, (TILE, TILE), beta=1.2, min_freq=1)
    n_mid = fractal_noise(rng, (TILE, TILE), beta=0.8, min_freq=8)
    grain = fractal_noise(rng, (TILE, TILE), beta=0.2, min_freq=64)
    patches = (fractal_noise(rng, (TILE, TILE), beta=1.5, min_freq=2) > 1.0).astype(np.float32)
    gray = 0.36 + 0.06 * n_low + 0.05 * n_mid + 0.05 * grain - 0.07 * cv2.blur(patches, (5, 5))
    return _rgb(gray, (1.0, 1.0, 0.97)), 0.02


def sidewalk_tile(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Paving stones of 0.512 m with grout lines and per-stone brightness. (tile, texel m)."""
    texel = 0.02
    x, y = _grid(texel)
    stone = 0.512
    n = int(round(TILE * texel / stone))
    ix, iy = (x // stone).astype(int) % n, (y // stone).astype(int) % n
    per_stone = rng.uniform(-0.08, 0.08, (n, n))[iy, ix]
    grout = (np.minimum(np.mod(x, stone), np.mod(y, stone)) < 0.03).astype(np.float32)
    noise = fractal_noise(rng, (TILE, TILE), beta=0.7, min_freq=4)
    gray = 0.58 + per_stone + 0.05 * noise - 0.25 * cv2.blur(grout, (3, 3))
    return _rgb(gray, (1.0, 0.97, 0.92)), texel


def brick_tile(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Staggered bricks with mortar and windows, 10.24 m tile. Returns (tile, texel m)."""
    texel = 0.02
    x, y = _grid(texel)
    size = TILE * texel
    cols, rows = 40, 120
    bw, bh = size / cols, size / rows
    row = (y // bh).astype(int)
    xs = x + (row % 2) * bw / 2
    col = (xs // bw).astype(int) % cols
    per_brick = rng.uniform(-0.12, 0.12, (rows, cols))[row % rows, col]
    mortar = ((np.mod(xs, bw) < 0.02) | (np.mod(y, bh) < 0.02)).astype(np.float32)
    noise = fractal_noise(rng, (TILE, TILE), beta=1.0, min_freq=2)
    gray = (0.62 + per_brick + 0.06 * noise) * (1 - mortar) + 0.85 * mortar
    base = _rgb(gray, (0.78, 0.45, 0.33)) + _rgb(mortar, (0.0, 0.2, 0.3)) * 0.5
    return _with_windows(base, x, y, size, rng), texel


def plaster_tile(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Plaster with stains, floor bands and windows, 10.24 m tile. Returns (tile, texel m)."""
    texel = 0.02
    x, y = _grid(texel)
    size = TILE * texel
    noise = fractal_noise(rng, (TILE, TILE), beta=1.1, min_freq=1)
    fine = fractal_noise(rng, (TILE, TILE), beta=0.4, min_freq=32)
    band = (np.mod(y, size / 3) < 0.25).astype(np.float32)  # floor slabs
    gray = 0.7 + 0.08 * noise + 0.04 * fine - 0.15 * band
    return _with_windows(_rgb(gray, (0.95, 0.92, 0.85)), x, y, size, rng), texel


def panel_tile(rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Concrete panels with seams and vertical stripes, plus windows. Returns (tile, texel m)."""
    texel = 0.02
    x, y = _grid(texel)
    size = TILE * texel
    pw, ph = size / 8, size / 6
    ix, iy = (x // pw).astype(int) % 8, (y // ph).astype(int) % 6
    per_panel = rng.uniform(-0.1, 0.1, (6, 8))[iy, ix]
    seam = ((np.mod(x, pw) < 0.04) | (np.mod(y, ph) < 0.04)).astype(np.float32)
    stripes = 0.5 + 0.5 * np.sin(2 * np.pi * x / (size / 64))
    noise = fractal_noise(rng, (TILE, TILE), beta=0.9, min_freq=2)
    gray = (0.55 + per_panel + 0.05 * noise + 0.05 * stripes) * (1 - 0.6 * seam)
    return _with_windows(_rgb(gray, (0.9, 0.92, 0.95)), x, y, size, rng), texel


def object_tile(rng: np.random.Generator, pattern: int) -> tuple[np.ndarray, float]:
    """Box/vehicle surface: noise plus diagonal stripes (0) or a checker (1), 5.12 m tile."""
    texel = 0.01
    x, y = _grid(texel)
    size = TILE * texel
    noise = fractal_noise(rng, (TILE, TILE), beta=0.9, min_freq=2)
    if pattern == 0:
        motif = 0.5 + 0.5 * np.sign(np.sin(2 * np.pi * (x + y) / (size / 16)))
    else:
        c = size / 16
        motif = ((x // c + y // c) % 2).astype(np.float32)
    gray = 0.45 + 0.2 * cv2.blur(motif.astype(np.float32), (3, 3)) + 0.1 * noise
    return _rgb(gray, (1.0, 1.0, 1.0)), texel


def sky_tile(rng: np.random.Generator) -> tuple[np.ndarray, tuple[float, float], float]:
    """Backdrop over azimuth (2π across) × elevation: sky, clouds, distant hills and towers.

    Rows map to elevation ``el = v - v0`` (radians, up positive); ``v0`` is returned so the
    horizon sits in the middle of the tile.

    Returns:
        (tile (TILE, 4·TILE, 3) albedo, texel (rad, rad), v0 rad).
    """
    h, w = TILE, 4 * TILE
    texel = 2 * np.pi / w
    v0 = h / 2 * texel
    el = v0 - (np.arange(h)[:, None] + 0.5) * texel  # row 0 is the highest elevation
    clouds = fractal_noise(rng, (h, w), beta=1.1, min_freq=2)
    cover = np.clip(clouds - 0.2, 0.0, 1.0)
    sky = _rgb(np.ones((h, w), np.float32), (0.45, 0.62, 0.9)) + 0.25 * np.clip(el, 0, 1)[..., None]
    sky = sky * (1 - cover[..., None]) + _rgb(0.8 + 0.15 * clouds, (1.0, 1.0, 1.0)) * cover[..., None]
    ridge = fractal_noise(rng, (1, w), beta=1.3, min_freq=1)[0]
    hill_top = 0.025 + 0.015 * ridge  # radians above the horizon
    towers = (fractal_noise(rng, (1, w), beta=0.3, min_freq=32)[0] > 1.2) * 0.03
    top = np.maximum(hill_top, towers.astype(np.float32))[None, :]
    ground = fractal_noise(rng, (h, w), beta=0.8, min_freq=4)
    land = _rgb(0.4 + 0.08 * ground, (0.55, 0.65, 0.5))
    is_land = (el < top)[..., None].astype(np.float32)
    tile = sky * (1 - is_land) + land * is_land
    return tile.astype(np.float32), (texel, texel), v0

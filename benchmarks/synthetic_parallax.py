"""How far the synthetic scenes' pixels move between frames on the matching grid (issue 7).

The cost volume can only tell depths apart where a pixel's epipolar candidates land on
different places of the context feature map. This measures that parallax with the exact depth
and poses of the synthetic test sequence (seed 1000): for each target frame ``t`` and its
context ``t − 1``, every pixel of the quarter-resolution matching grid is back-projected with
its true depth, moved by the true ``T_ctx_tgt`` and projected; the parallax is the distance in
grid pixels between where it lands and where it started. Pixels beyond 80 m (the evaluation cap)
or behind the context camera are left out; static stretches of the sequence count as 0 px.

    python benchmarks/synthetic_parallax.py [--frames 8] [--speed-range 3 5] [--out benchmarks/results/synthetic_parallax.json]

Prints, per input size, the 10th / 50th / 90th / 99th percentile and the fraction of pixels under
1 px. ``--speed-range`` sets the camera's forward speed (metres per frame; default the
generator's 0.5-1.5) as ``data.synthetic.speed_range`` does.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.geometry.camera import scale_intrinsics

SIZES = ((64, 192), (96, 320), (192, 640))  # input height, width; the matching grid is a quarter


def grid_parallax(
    height: int, width: int, frames: int, seed: int = 1000, max_depth: float = 80.0,
    speed_range: tuple[float, float] = SyntheticSceneSpec.speed_range,
) -> np.ndarray:
    """(N,) parallax in matching-grid pixels of every kept pixel of frames 1 … frames−1."""
    spec = SyntheticSceneSpec(height=height, width=width, num_frames=frames, speed_range=speed_range)
    seq = generate_sequence(seed, spec)
    h, w = height // 4, width // 4
    K = np.asarray(scale_intrinsics(seq.K, w / width, h / height), dtype=np.float64)
    v, u = np.mgrid[0:h, 0:w]
    pix = np.stack([u, v, np.ones_like(u)]).reshape(3, -1).astype(np.float64)  # (3, h·w)
    rays = np.linalg.inv(K) @ pix
    moves = []
    for t in range(1, frames):
        depth = seq.depths[t][2::4, 2::4][:h, :w].reshape(1, -1).astype(np.float64)  # grid-cell centres
        T = seq.T_ctx_tgt(t - 1, t)
        x = K @ (T[:3, :3] @ (rays * depth) + T[:3, 3:4])
        keep = (depth[0] < max_depth) & (x[2] > 0.1)
        moves.append(np.linalg.norm(x[:2] / x[2:] - pix[:2], axis=0)[keep])
    return np.concatenate(moves)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument("--speed-range", type=float, nargs=2, default=SyntheticSceneSpec.speed_range,
                        metavar=("MIN", "MAX"), help="forward speed of the camera, metres per frame")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "synthetic_parallax.json")
    args = parser.parse_args()
    speed = tuple(args.speed_range)
    record = {"seed": 1000, "frames": args.frames, "speed_range_m_per_frame": list(speed), "sizes": []}
    for height, width in SIZES:
        p = grid_parallax(height, width, args.frames, speed_range=speed)
        row = {"input": f"{width}x{height}", "grid": f"{width // 4}x{height // 4}",
               "p10_p50_p90_px": [round(float(q), 3) for q in np.percentile(p, [10, 50, 90])],
               "p99_px": round(float(np.percentile(p, 99)), 3),
               "fraction_below_1px": round(float((p < 1).mean()), 4), "pixels": int(p.size)}  # fmt: skip
        record["sizes"].append(row)
        print(f"{row['input']:>8} (grid {row['grid']}): parallax p10/p50/p90 {row['p10_p50_p90_px']} px, "
              f"p99 {row['p99_px']} px, "
              f"{100 * row['fraction_below_1px']:.0f} % under 1 px")  # fmt: skip
    args.out.write_text(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()

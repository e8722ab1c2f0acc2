"""How well can plain matching resolve depth on the synthetic benchmark? (issue 7)

The learned cost volume can only beat the single-frame teacher where matching itself carries
depth. This probe removes learning: on test sequences of the synthetic generator it builds the
SAD and SSIM plane sweeps (:mod:`depthformer.models.plane_sweep`) of the RGB images, downsampled
to the matching grid (input / 4, area average), with the **true** relative pose and
intrinsics, and evaluates their arg-min depth with the benchmark's protocol (median scaling,
0.001–80 m, no Garg crop). It also reports the *bin floor*: the true depth rounded to the
nearest bin (what a perfect matcher would score with those bins).

Compared per setting (``--bins`` D, SID range ``--range`` in metres or ``gt`` for the range of
the true depth of each frame, ``--scale`` multiplying the true translation, which is what a
self-supervised model with the wrong metric scale sees against fixed bins):

    python benchmarks/oracle_cost_volume.py --seeds 1000 1001 --frames 6 --out oracle.json

Writes JSON with the per-setting means and prints a table. CPU is enough (seconds per frame).
"""

from __future__ import annotations

import argparse
import datetime
import json
import subprocess
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
if str(REPO) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(REPO))

import numpy as np
import torch
import torch.nn.functional as F

from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.evaluation.metrics import DepthMetrics, evaluate_image
from depthformer.geometry.bins import depth_bins
from depthformer.models.plane_sweep import sad_argmin_depth, ssim_argmin_depth
from depthformer.ops import EpipolarSource

PROTOCOL = {"min_depth": 1e-3, "max_depth": 80.0, "garg_crop": False, "median_scaling": True}


def _grid(image: np.ndarray, factor: int = 4) -> torch.Tensor:
    """(H, W, 3) uint8 → (1, 3, H/4, W/4) float64 in [0, 1], area average."""
    x = torch.from_numpy(image).permute(2, 0, 1)[None].double() / 255.0
    return F.avg_pool2d(x, factor)


def _grid_intrinsics(K: np.ndarray, factor: int = 4) -> torch.Tensor:
    """K at H×W (pixel centres at integers) → K at H/f×W/f, (1, 3, 3) float64."""
    K = torch.from_numpy(K).clone()
    K[:2] /= factor
    K[0, 2] -= 0.5 - 0.5 / factor  # centre of the first pooled pixel: (f − 1)/2 in full pixels
    K[1, 2] -= 0.5 - 0.5 / factor
    return K[None]


def _bins(setting: dict, gt: np.ndarray) -> torch.Tensor:
    lo, hi = setting["range"] if setting["range"] != "gt" else (float(gt.min()), float(min(gt.max(), 100.0)))
    return depth_bins(setting["bins"], lo, hi, dtype=torch.float64)[None]


def _bin_floor(gt: np.ndarray, bins: torch.Tensor) -> np.ndarray:
    """The true depth snapped to its nearest bin in log depth."""
    b = bins[0].numpy()
    idx = np.abs(np.log(gt[..., None]) - np.log(b)).argmin(-1)
    return b[idx]


def probe(seeds: list[int], frames: int, settings: list[dict], spec: SyntheticSceneSpec) -> list[dict]:
    results = []
    for setting in settings:
        scores: dict[str, list[DepthMetrics]] = {"sad": [], "ssim": [], "bin_floor": []}
        for seed in seeds:
            seq = generate_sequence(seed, spec)
            K = _grid_intrinsics(seq.K)
            for tgt in range(1, min(frames + 1, len(seq.images))):
                T = torch.from_numpy(seq.T_ctx_tgt(tgt - 1, tgt))[None].clone()
                if float(T[0, :3, 3].norm()) < 1e-6:
                    continue  # static stretch: no parallax, nothing to match
                T[0, :3, 3] *= setting["scale"]
                gt = seq.depths[tgt]
                bins = _bins(setting, gt) * (setting["scale"] if setting["range"] == "gt" else 1.0)
                source = EpipolarSource(_grid(seq.images[tgt - 1]), K, T, bins)
                target = _grid(seq.images[tgt])
                preds = {
                    "sad": sad_argmin_depth(target, source)[0, 0],
                    "ssim": ssim_argmin_depth(target, source)[0, 0],
                    "bin_floor": torch.from_numpy(_bin_floor(gt, bins / setting["scale"])),
                }
                for name, pred in preds.items():
                    out = evaluate_image(gt, pred.float(), **PROTOCOL)
                    if out is not None:
                        scores[name].append(out[0])
        row = {"setting": setting, "frames": len(scores["sad"])}
        row.update({name: DepthMetrics.mean(items).as_dict() for name, items in scores.items() if items})
        results.append(row)
        print(_line(row), flush=True)
    return results


def _line(row: dict) -> str:
    s = row["setting"]
    cells = [f"D={s['bins']:<4d}", f"range={s['range']!s:<12}", f"scale={s['scale']:<6g}"]
    for name in ("sad", "ssim", "bin_floor"):
        m = row.get(name)
        cells.append(f"{name} AbsRel {m['abs_rel']:.3f} d1 {m['a1']:.3f}" if m else f"{name} -")
    return " | ".join(cells)


def _commit() -> str:
    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def parse_args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1000, 1001], help="test-sequence seeds")
    p.add_argument("--frames", type=int, default=6, help="target frames per sequence (context t-1)")
    p.add_argument("--height", type=int, default=192)
    p.add_argument("--width", type=int, default=640)
    p.add_argument(
        "--speed",
        type=float,
        nargs=2,
        default=None,
        metavar=("MIN", "MAX"),
        help="speed range in m/frame (default: the generator's)",
    )
    p.add_argument("--bins", type=int, nargs="+", default=[128], help="values of D to probe")
    p.add_argument(
        "--scales",
        type=float,
        nargs="+",
        default=[1.0, 0.1, 0.01],
        help="translation scales to probe against fixed 0.1-100 m bins",
    )
    p.add_argument("--out", type=Path, default=None, help="JSON path")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    spec = SyntheticSceneSpec(height=args.height, width=args.width)
    if args.speed is not None:
        spec = SyntheticSceneSpec(height=args.height, width=args.width, speed_range=tuple(args.speed))
    settings = []
    for D in args.bins:
        settings.append({"bins": D, "range": "gt", "scale": 1.0})
        settings.extend({"bins": D, "range": (0.1, 100.0), "scale": s} for s in args.scales)
    record = {
        "benchmark": "benchmarks/oracle_cost_volume.py (plane sweeps of RGB with the true pose, issue 7)",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": _commit(),
        "torch": torch.__version__,
        "spec": {"height": spec.height, "width": spec.width, "speed_range": list(spec.speed_range)},
        "seeds": args.seeds,
        "protocol": PROTOCOL,
        "grid": "input / 4, area average; intrinsics rescaled to the pooled pixel centres",
        "results": probe(args.seeds, args.frames, settings, spec),
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=1) + "\n")
    return record


if __name__ == "__main__":
    main()

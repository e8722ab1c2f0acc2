"""How well can plain matching resolve depth with the true pose? (synthetic or real KITTI frames)

The learned cost volume can only beat the single-frame teacher where matching itself carries
depth. This probe removes learning: on test sequences of the synthetic generator it builds the
SAD and SSIM plane sweeps (:mod:`depthformer.models.plane_sweep`) of the RGB images, downsampled
to the matching grid (input / 4, area average), with the **true** relative pose and
intrinsics, and evaluates their arg-min depth with the benchmark's protocol (median scaling,
0.001–80 m, no Garg crop). It also reports the *bin floor*: the true depth rounded to the
nearest bin (what a perfect matcher would score with those bins).

Settings, for each ``--bins`` D: SID bins over each frame's true depth range, and fixed SID
0.1–100 m bins with the true translation (and depth) multiplied by each of ``--scales`` — what a
self-supervised model whose scale is that fraction of the truth sees against fixed bins:

    python -m benchmarks.tools.oracle_cost_volume --seeds 1000 1001 --frames 6 --out oracle.json

On real frames, ``--kitti ROOT`` takes the test lines of ``--kitti-lines`` (default
``ROOT/test_files.txt``: the 9 Eigen test frames of ``kitti_raw_mini``), each with its previous
frame, the motion of the rectified camera from the drive's OXTS packets
(:mod:`depthformer.data.kitti_oxts`) and the projected Velodyne scan as ground truth, evaluated
with the Eigen protocol (Garg crop, median scaling, 0.001–80 m):

    python -m benchmarks.tools.oracle_cost_volume --kitti ../shared/data/kitti_raw_mini --out oracle_kitti.json

With ``--by-parallax`` (synthetic frames) each setting also reports the AbsRel of every output
per band of true parallax on the matching grid (``true_pose_eval.PARALLAX_BANDS``, each image
median-scaled over all its pixels first): whether plain matching, like the learned volume
of the frozen-matcher runs (docs/results.md), fails where pixels move most.

Where every frame has the same size, each setting also reports every output's frame-specific r
(:func:`benchmarks.tools.probe_layout.frame_specific_r`): how much of each frame's own depth,
beyond the layout the frames share, matching with the true pose explains.

Writes JSON with the per-setting means and prints a table. CPU is enough (seconds per frame).
"""

from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from benchmarks.tools.probe_layout import frame_specific_r
from depthformer.config import EvalConfig
from depthformer.data.kitti import KittiRawDataset
from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.evaluation.export_gt import velodyne_depth
from depthformer.evaluation.metrics import DepthMetrics, evaluate_image, protocol_pixels
from depthformer.geometry import scale_intrinsics
from depthformer.geometry.bins import depth_bins
from depthformer.models.plane_sweep import sad_argmin_depth, ssim_argmin_depth
from depthformer.ops import EpipolarSource
from depthformer.training.checkpoint import git_commit

PROTOCOL = {"min_depth": 1e-3, "max_depth": 80.0, "garg_crop": False, "median_scaling": True}
KITTI_PROTOCOL = {**PROTOCOL, "garg_crop": True}  # Eigen


def _grid(image: np.ndarray | torch.Tensor, factor: int = 4) -> torch.Tensor:
    """(H, W, 3) uint8 or (3, H, W) float in [0, 1] → (1, 3, H/4, W/4) float64, area average."""
    if isinstance(image, np.ndarray):
        x = torch.from_numpy(image).permute(2, 0, 1).double() / 255.0
    else:
        x = image.double()
    return F.avg_pool2d(x[None], factor)


def _bins(setting: dict, depth: np.ndarray) -> torch.Tensor:
    """(1, D) SID bins: the fixed range of ``setting``, or that of ``depth`` (metres) for ``"gt"``."""
    if setting["range"] == "gt":
        known = depth[depth > 0]  # sparse ground truth (Velodyne) has holes at 0
        lo, hi = float(known.min()), float(min(known.max(), 100.0 * setting["scale"]))
    else:
        lo, hi = setting["range"]
    return depth_bins(setting["bins"], lo, hi, dtype=torch.float64)[None]


def _bin_floor(depth: np.ndarray, bins: torch.Tensor) -> np.ndarray:
    """``depth`` snapped to its nearest bin in log depth."""
    b = bins[0].numpy()
    idx = np.abs(np.log(np.where(depth > 0, depth, 1.0)[..., None]) - np.log(b)).argmin(-1)
    return np.where(depth > 0, b[idx], 0.0)


def _frame_pairs(seeds: list[int], frames: int, spec: SyntheticSceneSpec) -> list[dict]:
    """Rendered once: per moving (t−1, t) pair, the grid images, K at the grid, T and the depth."""
    pairs = []
    for seed in seeds:
        seq = generate_sequence(seed, spec)
        K = scale_intrinsics(torch.from_numpy(seq.K), 0.25, 0.25)[None]  # the matching grid's K
        for tgt in range(1, min(frames + 1, len(seq.images))):
            T = torch.from_numpy(seq.T_ctx_tgt(tgt - 1, tgt))[None]
            if float(T[0, :3, 3].norm()) < 1e-6:
                continue  # static stretch: no parallax, nothing to match
            pairs.append({"context": _grid(seq.images[tgt - 1]), "target": _grid(seq.images[tgt]),
                          "K": K, "T": T, "depth": seq.depths[tgt],
                          "K_full": torch.from_numpy(seq.K).double()})  # fmt: skip
    return pairs


def _kitti_pairs(root: Path, lines: Path, height: int, width: int) -> list[dict]:
    """Per split line: the grid images of (t−1, t), K at the grid, the OXTS camera motion
    ``T_ctx_tgt`` and the projected Velodyne depth (raw size), through :class:`KittiRawDataset`."""
    dataset = KittiRawDataset(root, lines, height, width, context_offsets=(-1,), load_depth="velodyne",
                              depth_fn=lambda info: velodyne_depth(root, info), load_poses=True)  # fmt: skip
    pairs = []
    for index in range(len(dataset)):
        sample = dataset[index]
        pairs.append({"context": _grid(sample.contexts[0]), "target": _grid(sample.target),
                      "K": scale_intrinsics(sample.K.double(), 0.25, 0.25)[None],
                      "T": sample.T_ctx_tgt_gt[:1].double(), "depth": sample.depth_gt[0].numpy()})  # fmt: skip
    return pairs


def _at_size(pred: torch.Tensor, size: tuple[int, int]) -> np.ndarray:
    """(h, w) depth resized bilinearly to ``size``, floored at 1 mm (for a log)."""
    up = F.interpolate(pred.double()[None, None], size=size, mode="bilinear", align_corners=False)[0, 0]
    return np.maximum(up.numpy(), 1e-3)


def _band_abs_rel(gt: np.ndarray, pred: torch.Tensor, band: np.ndarray, protocol: dict, bands: int):
    """Sums of AbsRel and pixel counts per parallax band of one image, scored as the protocol
    scores it (``band``: (H, W) band index of every pixel, at ``gt``'s size)."""
    pixels = protocol_pixels(gt, pred.float(), **protocol)
    if pixels is None:
        return np.zeros(bands), np.zeros(bands)
    mask, g, d, _scale = pixels
    sums = np.bincount(band[mask], weights=np.abs(d - g) / g, minlength=bands)
    return sums, np.bincount(band[mask], minlength=bands)


def probe(pairs: list[dict], settings: list[dict], protocol: dict = PROTOCOL, by_parallax: bool = False) -> list[dict]:
    """The arg-min depths of both plane sweeps and the bin floor, per setting, over ``pairs``
    (with ``by_parallax``, also their AbsRel per band of true grid parallax: module docstring)."""
    if by_parallax:
        from benchmarks.tools.true_pose_eval import PARALLAX_BANDS, grid_parallax

        for pair in pairs:
            parallax = grid_parallax(torch.from_numpy(pair["depth"]).double(), pair["K_full"], pair["T"][0]).numpy()
            pair["band"] = np.digitize(parallax, PARALLAX_BANDS[1:])
    results = []
    for setting in settings:
        scale = setting["scale"]
        scores: dict[str, list[DepthMetrics]] = {"sad": [], "ssim": [], "bin_floor": []}
        maps: dict[str, list[np.ndarray]] = {name: [] for name in scores}  # at the truth's size, for r
        band_sums = {name: np.zeros(len(PARALLAX_BANDS)) for name in scores} if by_parallax else None
        band_counts = np.zeros(len(PARALLAX_BANDS)) if by_parallax else None
        for pair in pairs:
            T = pair["T"].clone()
            T[0, :3, 3] *= scale  # the model's units: depth and translation both × scale
            gt = pair["depth"]
            bins = _bins(setting, gt * scale)
            source = EpipolarSource(pair["context"], pair["K"], T, bins)
            preds = {
                "sad": sad_argmin_depth(pair["target"], source)[0, 0],
                "ssim": ssim_argmin_depth(pair["target"], source)[0, 0],
                "bin_floor": torch.from_numpy(_bin_floor(gt * scale, bins)),
            }
            for name, pred in preds.items():
                maps[name].append(_at_size(pred, gt.shape))
                out = evaluate_image(gt, pred.float(), **protocol)  # median scaling undoes × scale
                if out is not None:
                    scores[name].append(out[0])
                if by_parallax:
                    sums, counts = _band_abs_rel(gt, pred, pair["band"], protocol, len(PARALLAX_BANDS))
                    band_sums[name] += sums
                    if name == "sad":
                        band_counts += counts
        row = {"setting": setting, "frames": len(scores["sad"])}
        row.update({name: DepthMetrics.mean(items).as_dict() for name, items in scores.items() if items})
        truths = [pair["depth"] for pair in pairs]
        if len({t.shape for t in truths}) == 1:  # one frame size: a per-pixel layout exists
            eval_protocol = EvalConfig(**protocol)
            row["frame_specific_r"] = {name: frame_specific_r(np.stack(v), np.stack(truths), eval_protocol)
                                       for name, v in maps.items()}  # fmt: skip
        if by_parallax:
            edges = [*PARALLAX_BANDS, None]
            row["by_parallax"] = {
                "bands": [[lo, hi] for lo, hi in zip(edges[:-1], edges[1:])],
                "pixels": band_counts.astype(int).tolist(),
                "abs_rel": {name: (band_sums[name] / np.maximum(band_counts, 1)).tolist() for name in band_sums},
            }
            print("  AbsRel by grid parallax " + " ".join(f"{lo:g}+" for lo in PARALLAX_BANDS), flush=True)
            for name, values in row["by_parallax"]["abs_rel"].items():
                print(f"  {name:10s}" + "".join(f"{v:8.3f}" for v in values), flush=True)
        results.append(row)
        print(_line(row), flush=True)
    return results


def _line(row: dict) -> str:
    s = row["setting"]
    cells = [f"D={s['bins']:<4d}", f"range={s['range']!s:<12}", f"scale={s['scale']:<6g}"]
    for name in ("sad", "ssim", "bin_floor"):
        m = row.get(name)
        cells.append(f"{name} AbsRel {m['abs_rel']:.3f} d1 {m['a1']:.3f}" if m else f"{name} -")
    if "frame_specific_r" in row:
        cells.append("frame-specific r " + " ".join(f"{k} {v:.2f}" for k, v in row["frame_specific_r"].items()))
    return " | ".join(cells)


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
    p.add_argument("--kitti", type=Path, default=None, help="KITTI raw root: real frames instead of synthetic")
    p.add_argument("--kitti-lines", type=Path, default=None, help="split lines (default ROOT/test_files.txt)")
    p.add_argument("--by-parallax", action="store_true",
                   help="also the AbsRel per band of true grid parallax (synthetic frames only)")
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
        "benchmark": "benchmarks/tools/oracle_cost_volume.py (plane sweeps of RGB with the true pose)",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": git_commit(),
        "torch": torch.__version__,
        "grid": "input / 4, area average; intrinsics rescaled to the pooled pixel centres",
    }
    if args.kitti is not None:
        if args.by_parallax:
            raise SystemExit("--by-parallax: synthetic frames only (it needs dense true depth)")
        lines = args.kitti_lines or args.kitti / "test_files.txt"
        pairs = _kitti_pairs(args.kitti, lines, args.height, args.width)
        record.update(data={"kitti_root": str(args.kitti), "lines": str(lines), "height": args.height,
                            "width": args.width, "pose": "OXTS (depthformer.data.kitti_oxts)",
                            "ground_truth": "projected Velodyne scan, raw size"},
                      protocol=KITTI_PROTOCOL)  # fmt: skip
        record["results"] = probe(pairs, settings, KITTI_PROTOCOL)
    else:
        record.update(spec={"height": spec.height, "width": spec.width, "speed_range": list(spec.speed_range)},
                      seeds=args.seeds, protocol=PROTOCOL)  # fmt: skip
        record["results"] = probe(_frame_pairs(args.seeds, args.frames, spec), settings, by_parallax=args.by_parallax)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=1) + "\n")
    return record


if __name__ == "__main__":
    main()

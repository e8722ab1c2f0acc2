"""How much of the fused kernels' gather traffic is reuse (issue 6: is the L2 the limit?), on the CPU.

Every candidate's bilinear sample reads four taps of the context map, ``4·D`` taps per target
pixel, each a row of ``C`` channels. Consecutive bins of one pixel often land on the same taps,
and so do neighbouring pixels, whose epipolar lines lie about a pixel apart. This script counts,
at the headline geometry of ``bench_reference.transformer_inputs`` (KITTI-like intrinsics at
48×160, the context one metre behind, SID bins 0.1–100 m, D = 128), the distinct context pixels
that one program touches when it handles ``n`` consecutive target pixels (``pixels_fwd`` /
``pixels_bwd`` of ``kernels.launch``), against the tap loads it issues.

If the L1 holds what a program touched (a footprint of ``distinct × C × bytes``), only the
distinct rows come from the L2, so ``distinct / taps`` bounds the L2 → SM traffic from above
(the L1 may also keep rows between programs on one SM). Geometry only: no GPU, no timing.

    python benchmarks/gather_reuse.py --out benchmarks/results/gather_reuse_headline.json
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path

BENCH = Path(__file__).resolve().parent
for path in (str(BENCH.parent), str(BENCH)):
    if path not in sys.path:
        sys.path.insert(0, path)

import torch
from bench_reference import FULL, Shape, environment, transformer_inputs

from depthformer.ops import EpipolarSource, epipolar_coordinates


def tap_indices(source: EpipolarSource) -> torch.Tensor:
    """(B, P, 4·D) int64 row-major context pixel of every bilinear tap; −1 where masked.

    Taps as the kernels take them (``kernels/candidates.py``: ``bilinear_taps``): corner
    ``⌊(u', v')⌋`` and its three neighbours, masked outside the map or for invalid candidates.
    """
    uv, valid = epipolar_coordinates(source)  # (B, P, D, 2), (B, P, D)
    h, w = source.context.shape[-2:]
    zero = torch.zeros((), dtype=uv.dtype)
    x0 = torch.floor(torch.where(valid, uv[..., 0], zero)).long()
    y0 = torch.floor(torch.where(valid, uv[..., 1], zero)).long()
    taps = []
    for dy in (0, 1):
        for dx in (0, 1):
            x, y = x0 + dx, y0 + dy
            inside = valid & (x >= 0) & (x < w) & (y >= 0) & (y < h)
            taps.append(torch.where(inside, y * w + x, torch.full_like(x, -1)))
    B, P, D = valid.shape
    return torch.stack(taps, dim=-1).reshape(B, P, 4 * D)


def reuse(taps: torch.Tensor, pixels: int) -> dict[str, float]:
    """Distinct context pixels per program of ``pixels`` consecutive rows of ``taps`` (B, P, T),
    the rows running over ``B·P`` as the kernels' programs do (a program may span two samples:
    their taps are told apart)."""
    B, P, T = taps.shape
    h_w = int(taps.max()) + 1
    flat = torch.where(taps >= 0, taps + h_w * torch.arange(B).view(B, 1, 1), taps).reshape(B * P, T)
    loads = int((flat >= 0).sum())
    distinct = 0
    for start in range(0, B * P, pixels):
        group = flat[start : start + pixels].reshape(-1)
        distinct += int(torch.unique(group[group >= 0]).numel())
    return {
        "pixels_per_program": pixels,
        "tap_loads": loads,
        "distinct": distinct,
        "distinct_per_target_pixel": round(distinct / (B * P), 2),
        "distinct_over_loads": round(distinct / max(loads, 1), 4),
    }


def run(shape: Shape, counts: tuple[int, ...]) -> dict:
    _, source, _ = transformer_inputs(replace(shape, channels=1), torch.device("cpu"), seed=1)
    taps = tap_indices(source)
    _, valid = epipolar_coordinates(source)
    return {
        "benchmark": "gather_reuse",
        "environment": environment(torch.device("cpu"), None),
        "shape": {"h": shape.h, "w": shape.w, "bins": shape.bins, "batch": shape.batch},
        "geometry": "bench_reference.transformer_inputs: KITTI-like K, context 1 m behind, SID 0.1-100 m",
        "valid_fraction": round(float(valid.float().mean()), 4),
        "rows": [reuse(taps, n) for n in counts],
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--pixels", type=int, nargs="+", default=[1, 2, 4, 8], help="pixels per program")
    parser.add_argument("--bins", type=int, default=FULL.bins)
    parser.add_argument("--out", type=Path, default=None, help="JSON record")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    record = run(replace(FULL, bins=args.bins), tuple(args.pixels))
    for row in record["rows"]:
        print(f"{row['pixels_per_program']} pixels/program: {row['distinct_per_target_pixel']:7.1f} distinct context "
              f"pixels per target pixel, {row['distinct_over_loads']:.3f} of the tap loads")  # fmt: skip
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2) + "\n")
        print(f"wrote {args.out}")
    return record


if __name__ == "__main__":
    main()

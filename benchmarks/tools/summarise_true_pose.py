"""One markdown table (and a JSON summary) of ``true_pose_eval.py`` records: multi-frame against single-frame.

One row per record (a run's last checkpoint evaluated on the same test frames): the steps it
trained; the decoded depth's and its own teacher's AbsRel / δ<1.25 with the pose network's own
motion; the decoded depth's relative gain over the teacher (negative: multi-frame is better); the
decoded depth with the true motion; the paper's other Table 2 outputs (the decoded depth at 1/2,
1/4 and 1/8 resolution, ``D̂_H``, ``D̂_C``, SAD and SSIM arg-min; AbsRel, own motion); and, where
the record has ``--by-parallax`` bands, decoded and teacher on the largest band of true grid
parallax. Below the table: the mean gain, and how many runs beat their teacher, are level with
it (within ``LEVEL``, 1 % of its AbsRel) or trail it.

    python -m benchmarks.tools.summarise_true_pose RECORD.json [RECORD2.json ...] [--names a b ...]
        [--markdown FILE] [--out SUMMARY.json]
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

# the paper's Table 2 rows besides the full-resolution decoded depth and the teacher
OTHER_OUTPUTS = ("decoded_s1", "decoded_s2", "decoded_s3",
                 "high_response", "context", "sad_argmin", "ssim_argmin")  # fmt: skip
LEVEL = 0.01  # a decoded AbsRel within 1 % of the teacher's is level with it
OTHER_LABELS = {"decoded_s1": "decoded 1/2", "decoded_s2": "decoded 1/4", "decoded_s3": "decoded 1/8",
                "high_response": "D̂_H", "context": "D̂_C", "sad_argmin": "SAD", "ssim_argmin": "SSIM"}


def run_name(path: Path) -> str:
    """``frozen_adaptive_hints_s2`` for ``.../frozen_adaptive_hints_s2_true_pose.json``."""
    return path.stem.removesuffix("_true_pose")


def summarise(record: dict[str, Any], name: str) -> dict[str, Any]:
    """One run's row: own-motion decoded and teacher, the relative gain, true motion, the other outputs.

    Raises:
        ValueError: ``record`` is not a ``true_pose_eval`` record.
    """
    if record.get("benchmark") != "true_pose_eval":
        raise ValueError(f"{name}: not a true_pose_eval record (benchmark {record.get('benchmark')!r})")
    own, true = record["own_pose"], record["true_pose"]
    decoded, teacher = own["decoded_s0"], own["teacher"]
    row = {"name": name, "step": record["step"], "frames": record["frames"],
           "decoded": {"abs_rel": decoded["abs_rel"], "a1": decoded["a1"]},
           "teacher": {"abs_rel": teacher["abs_rel"], "a1": teacher["a1"]},
           "gain": decoded["abs_rel"] / teacher["abs_rel"] - 1.0,
           "decoded_true_pose": true["decoded_s0"]["abs_rel"],
           "outputs": {o: own[o]["abs_rel"] for o in OTHER_OUTPUTS if o in own}}
    bands = record.get("true_pose_by_parallax")
    if bands is not None:
        lo, hi = bands["bands"][-1]
        row["largest_band"] = {"band_px": [lo, hi], "pixel_share": bands["pixels"][-1] / sum(bands["pixels"]),
                               "decoded": bands["abs_rel"]["decoded_s0"][-1],
                               "teacher": bands["abs_rel"]["teacher"][-1]}
    return row


def overall(rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The mean of the runs' relative gains, the mean AbsRels and their relative gain, and how many
    decoded depths beat, are level with or trail their teacher."""
    n = len(rows)
    decoded = sum(r["decoded"]["abs_rel"] for r in rows) / n
    teacher = sum(r["teacher"]["abs_rel"] for r in rows) / n
    return {"runs": n, "level": LEVEL, "beat_teacher": sum(r["gain"] < -LEVEL for r in rows),
            "level_with_teacher": sum(abs(r["gain"]) <= LEVEL for r in rows),
            "behind_teacher": sum(r["gain"] > LEVEL for r in rows),
            "mean_gain": sum(r["gain"] for r in rows) / n,
            "mean_decoded_abs_rel": decoded, "mean_teacher_abs_rel": teacher,
            "gain_of_means": decoded / teacher - 1}


def markdown_table(rows: Sequence[dict[str, Any]]) -> str:
    """The table (GitHub markdown) and one line of totals."""
    band = next((r["largest_band"] for r in rows if "largest_band" in r), None)
    header = ["run", "steps", "decoded AbsRel / δ<1.25", "teacher", "decoded vs teacher",
              "decoded, true motion"]
    header += [OTHER_LABELS[o] for o in OTHER_OUTPUTS]
    if band is not None:
        lo, hi = band["band_px"]
        header.append(f"{f'{lo:g}-{hi:g}' if hi else f'≥ {lo:g}'} grid px, true motion: decoded / teacher")
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(["---"] * len(header)) + " |"]
    for r in rows:
        cells = [r["name"], str(r["step"]), f"{r['decoded']['abs_rel']:.3f} / {r['decoded']['a1']:.3f}",
                 f"{r['teacher']['abs_rel']:.3f} / {r['teacher']['a1']:.3f}", f"{100 * r['gain']:+.1f} %",
                 f"{r['decoded_true_pose']:.3f}"]
        cells += [f"{r['outputs'][o]:.3f}" if o in r["outputs"] else "–" for o in OTHER_OUTPUTS]
        if band is not None:
            b = r.get("largest_band")
            cells.append(f"{b['decoded']:.3f} / {b['teacher']:.3f}" if b else "–")
        lines.append("| " + " | ".join(cells) + " |")
    total = overall(rows)
    lines.append("")
    level = f"level with it (within {100 * LEVEL:g} %)"
    counts = (f"beats its own teacher in {total['beat_teacher']}, is {level} in "
              f"{total['level_with_teacher']} and trails it in {total['behind_teacher']}")
    lines.append(f"- of {total['runs']} runs the decoded depth {counts}; mean AbsRel "
                 f"{total['mean_decoded_abs_rel']:.3f} against {total['mean_teacher_abs_rel']:.3f} "
                 f"({100 * total['gain_of_means']:+.1f} %), mean of the runs' relative gains "
                 f"{100 * total['mean_gain']:+.1f} %")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Print the table (write it with ``--markdown``, the summary with ``--out``); returns the summary."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", nargs="+", type=Path, help="true_pose_eval.py --out records")
    parser.add_argument("--names", nargs="+", default=None, help="row names (default: from the file names)")
    parser.add_argument("--markdown", type=Path, default=None, help="also write the table to this file")
    parser.add_argument("--out", type=Path, default=None, help="write the summary (rows and totals) as JSON")
    args = parser.parse_args(argv)
    if args.names is not None and len(args.names) != len(args.records):
        parser.error(f"{len(args.names)} --names for {len(args.records)} records")
    names = args.names or [run_name(p) for p in args.records]
    rows = []
    for path, name in zip(args.records, names, strict=True):
        if not path.is_file():
            parser.error(f"{path}: no such record")
        try:
            rows.append(summarise(json.loads(path.read_text()), name))
        except ValueError as err:
            parser.error(str(err))
    summary = {"benchmark": "summarise_true_pose", "records": [str(p) for p in args.records], "rows": rows,
               "overall": overall(rows)}
    text = markdown_table(rows)
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(summary, indent=1) + "\n")
    sys.stdout.write(text)
    return summary


if __name__ == "__main__":
    main()

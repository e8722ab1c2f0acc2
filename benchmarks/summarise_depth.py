"""One markdown table of the depth benchmark records (``synthetic_depth.py``, ``kitti_mini.py``).

Reads every record ``*.json`` in the given folders (or the given files), one row per run: its
setting (self-attention mode, D, C, input size, steps done) and, for each chosen output, the
chosen metrics. Runs stopped early by ``--max-minutes`` are marked: they did fewer steps than
asked, so their budget is not equal to the others'. Below the table: the cards, commits and
evaluation protocols the records name.

    python -m benchmarks.summarise_depth OUT [OUT2 ...] [--outputs decoded_s0 high_response ...]
        [--metrics abs_rel a1] [--markdown FILE] [--bars]

``--bars`` adds whether each run learnt a cost volume from scratch (docs/design.md, "Training the
matcher"): the matcher's Adam step ratio (matching features and transformer, the median
``|Δθ|/lr`` of each logged step) stays at least :data:`MIN_STEP_RATIO` at every logged step, and,
since minibatch noise holds every module's ratio near 0.1 (the depth network's too), whether the
median over the run of the transformer's ratio is at least :data:`MIN_STEP_RATIO` of the depth
network's: a matcher that Adam moves like the network that learns;
``D̂_H`` and ``D̂_C`` beat SSIM arg-min on the same features (paper Table 2); and over the runs the
mean decoded AbsRel is at least :data:`MIN_GAIN` below the mean of their single-frame teachers',
judged only where every teacher learnt (AbsRel below :data:`LEARNT_ABS_REL`). Records with the
layout probe (``benchmarks/tools/probe_layout.py``) add the AbsRel of a per-pixel layout prior
that ignores the frame, and how much of each frame's own depth ``D̂_C``, the decoded depth and
the teacher explain beyond that layout (Pearson's r; 0: the layout at best).
"""

from __future__ import annotations

import argparse
import json
import sys
from statistics import median_high
from collections.abc import Sequence
from pathlib import Path
from typing import Any

BENCHMARKS = ("synthetic_depth", "kitti_mini")
OUTPUT_LABELS = {
    "decoded_s0": "decoded", "decoded_s1": "decoded 1/2", "decoded_s2": "decoded 1/4", "decoded_s3": "decoded 1/8",
    "high_response": "D_H", "context": "D_C", "sad_argmin": "SAD", "ssim_argmin": "SSIM", "teacher": "teacher",
}
METRIC_LABELS = {"abs_rel": "AbsRel", "sq_rel": "SqRel", "rmse": "RMSE", "rmse_log": "RMSElog",
                 "a1": "δ<1.25", "a2": "δ<1.25²", "a3": "δ<1.25³"}
DEFAULT_OUTPUTS = ("decoded_s0", "high_response", "context", "sad_argmin", "ssim_argmin", "teacher")
DEFAULT_METRICS = ("abs_rel", "a1")
MIN_STEP_RATIO = 0.3  # a module Adam moves at under a third of the learning rate is barely training
MIN_GAIN = 0.10  # the multi-frame depth's mean AbsRel at least 10 % below its teachers'
# A teacher at or above this AbsRel has not learnt depth: a constant depth, median-scaled, scores
# about 0.57 on the synthetic test sequence (docs/results.md). Beating such a teacher says nothing.
LEARNT_ABS_REL = 0.5
MATCHER_GROUPS = ("matching", "transformer")  # the matcher's groups in training.diagnostics


def load_records(paths: Sequence[Path]) -> list[dict[str, Any]]:
    """The benchmark records among ``paths`` (files, or folders of ``*.json``), main runs first.

    Raises:
        FileNotFoundError: a path that does not exist.
    """
    files: list[Path] = []
    for path in paths:
        if path.is_dir():
            files += sorted(path.glob("*.json"))
        elif path.is_file():
            files.append(path)
        else:
            raise FileNotFoundError(f"{path}: no such record or folder")
    records = []
    for file in files:
        record = json.loads(file.read_text())
        if isinstance(record, dict) and record.get("benchmark") in BENCHMARKS:
            records.append(record)
    return sorted(records, key=lambda r: (BENCHMARKS.index(r["benchmark"]), r["name"] != "main", r["name"]))


def _steps(record: dict[str, Any]) -> str:
    steps = str(record["steps_done"])
    return f"{steps}*" if record["stopped_early"] else steps


def _row(record: dict[str, Any], outputs: Sequence[str], metrics: Sequence[str]) -> list[str]:
    m = record["model"]
    cells = [record["name"], record["benchmark"], m["self_attention"], str(m["num_bins"]), str(m["matching_channels"]),
             f"{m['width']}x{m['height']}", _steps(record), f"{record['wall_seconds']['train'] / 60:.1f}"]
    values = record["evaluation"]["metrics"]
    for output in outputs:
        for metric in metrics:
            cells.append(f"{values[output][metric]:.3f}" if output in values else "–")
    return cells


def _notes(records: list[dict[str, Any]]) -> list[str]:
    """Cards, commits, protocols and the early-stop mark, one line each."""
    lines = []
    for key, label in (("card", "cards"), ("commit", "commits")):
        lines.append(f"{label}: {', '.join(sorted({str(r[key]) for r in records}))}")
    for benchmark in dict.fromkeys(r["benchmark"] for r in records):
        first = next(r for r in records if r["benchmark"] == benchmark)
        p, n = first["evaluation"]["protocol"], first["evaluation"]["num_images"]
        lines.append(f"{benchmark}: {n} test frames, median scaling {'on' if p['median_scaling'] else 'off'}, "
                     f"{p['min_depth']:g}–{p['max_depth']:g} m, Garg crop {'on' if p['garg_crop'] else 'off'}; "
                     f"{first['setting']}")
    if any(r["stopped_early"] for r in records):
        lines.append("\\* stopped early (by --max-minutes or a signal): fewer steps than asked, not an equal budget")
    return lines


def markdown_table(
    records: list[dict[str, Any]], outputs: Sequence[str] = DEFAULT_OUTPUTS, metrics: Sequence[str] = DEFAULT_METRICS
) -> str:
    """The table (GitHub markdown) and its notes."""
    header = ["run", "benchmark", "self-attention", "D", "C", "input", "steps", "train min"]
    header += [f"{OUTPUT_LABELS.get(o, o)} {METRIC_LABELS[k]}" for o in outputs for k in metrics]
    rows = [header, ["---"] * len(header), *(_row(r, outputs, metrics) for r in records)]
    table = "\n".join("| " + " | ".join(row) + " |" for row in rows)
    return table + "\n\n" + "\n".join(f"- {line}" for line in _notes(records)) + "\n"


def _step_ratios(record: dict[str, Any], module: str) -> list[float]:
    curve = (record.get("training") or {}).get("curve", [])
    return [r[f"step_ratio/{module}"] for r in curve if f"step_ratio/{module}" in r]


def _layout_cells(record: dict[str, Any]) -> list[str]:
    """The layout prior's AbsRel and the frame-specific r of ``D̂_C``, decoded and teacher."""
    layout = record.get("layout") or {}
    if "layout_baselines" not in layout:
        return ["-", "-"]
    r = layout["frame_specific_r"]
    return [f"{layout['layout_baselines']['layout_prior']:.3f}",
            " / ".join(f"{r[k]:.2f}" if k in r else "-" for k in ("context", "decoded_s0", "teacher", "ssim_argmin"))]


def learning_bars(records: list[dict[str, Any]]) -> str:
    """The from-scratch learning bars per run and over the runs (GitHub markdown)."""
    header = ["run", "steps", *(f"{m} step ratio min / median" for m in MATCHER_GROUPS),
              "transformer / depth net (medians)", "D_H", "D_C", "SSIM", "D_H, D_C beat SSIM", "decoded", "teacher",
              "vs teacher"]
    with_layout = any("layout_baselines" in (r.get("layout") or {}) for r in records)
    if with_layout:
        header += ["layout prior", "frame-specific r: D_C / decoded / teacher / SSIM"]
    rows = [header, ["---"] * len(header)]
    ratio_ok, relative_ok, beat_ok = [], [], []
    for record in records:
        values = {k: v["abs_rel"] for k, v in record["evaluation"]["metrics"].items()}
        cells = [record["name"], _steps(record)]
        ratios = {module: _step_ratios(record, module) for module in (*MATCHER_GROUPS, "depth_net")}
        for module in MATCHER_GROUPS:
            r = ratios[module]
            cells.append(f"{min(r):.2f} / {median_high(r):.2f}" if r else "not logged")
        ratio_ok.append(all(ratios[m] and min(ratios[m]) >= MIN_STEP_RATIO for m in MATCHER_GROUPS))
        matcher, depth = ratios["transformer"], ratios["depth_net"]
        relative = None
        if matcher and depth and median_high(depth) > 0:
            relative = median_high(matcher) / median_high(depth)
        relative_ok.append(relative is not None and relative >= MIN_STEP_RATIO)
        cells.append("not logged" if relative is None else f"{relative:.2f}")
        beat = values["high_response"] < values["ssim_argmin"] and values["context"] < values["ssim_argmin"]
        beat_ok.append(beat)
        gain = values["decoded_s0"] / values["teacher"] - 1
        cells += [f"{values[k]:.3f}" for k in ("high_response", "context", "ssim_argmin")]
        cells += ["yes" if beat else "no", f"{values['decoded_s0']:.3f}", f"{values['teacher']:.3f}", f"{100 * gain:+.1f} %"]
        if with_layout:
            cells += _layout_cells(record)
        rows.append(cells)
    decoded = sum(r["evaluation"]["metrics"]["decoded_s0"]["abs_rel"] for r in records) / len(records)
    teacher = sum(r["evaluation"]["metrics"]["teacher"]["abs_rel"] for r in records) / len(records)
    gain = decoded / teacher - 1
    unlearnt = sum(r["evaluation"]["metrics"]["teacher"]["abs_rel"] >= LEARNT_ABS_REL for r in records)
    if unlearnt:
        verdict = f"not judged: {unlearnt} of {len(records)} teachers did not learn (AbsRel >= {LEARNT_ABS_REL})"
    else:
        verdict = "met" if gain <= -MIN_GAIN else "not met"
    table = "\n".join("| " + " | ".join(row) + " |" for row in rows)
    verdicts = [
        f"matcher step ratio >= {MIN_STEP_RATIO} at every logged step: {sum(ratio_ok)} of {len(records)} runs",
        f"transformer's median step ratio >= {MIN_STEP_RATIO} of the depth network's: {sum(relative_ok)} of "
        f"{len(records)} runs",
        f"D_H and D_C beat SSIM arg-min: {sum(beat_ok)} of {len(records)} runs",
        f"mean decoded AbsRel {decoded:.3f} against the teachers' {teacher:.3f} ({100 * gain:+.1f} %; "
        f"bar {-100 * MIN_GAIN:.0f} %): {verdict}",
    ]
    probed = [r for r in records if "layout_baselines" in (r.get("layout") or {})]
    if probed:
        below = sum(r["evaluation"]["metrics"]["decoded_s0"]["abs_rel"] < r["layout"]["layout_baselines"]["layout_prior"]
                    for r in probed)  # fmt: skip
        verdicts.append(f"decoded depth better than the frame-blind layout prior: {below} of {len(probed)} runs "
                        "(until it is, beating the teacher may be more layout, not matching)")
    return table + "\n\n" + "\n".join(f"- {line}" for line in verdicts) + "\n"


def main(argv: list[str] | None = None) -> str:
    """Print the table (and write it with ``--markdown``); returns it."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("paths", nargs="+", type=Path, help="record files or folders of them")
    parser.add_argument("--outputs", nargs="+", default=list(DEFAULT_OUTPUTS), choices=list(OUTPUT_LABELS))
    parser.add_argument("--metrics", nargs="+", default=list(DEFAULT_METRICS), choices=list(METRIC_LABELS))
    parser.add_argument("--markdown", type=Path, default=None, help="also write the table to this file")
    parser.add_argument("--bars", action="store_true", help="add the from-scratch learning bars")
    args = parser.parse_args(argv)
    try:
        records = load_records(args.paths)
    except FileNotFoundError as err:
        parser.error(str(err))
    if not records:
        parser.error(f"no {' or '.join(BENCHMARKS)} records in {', '.join(map(str, args.paths))}")
    text = markdown_table(records, args.outputs, args.metrics)
    if args.bars:
        text += "\n" + learning_bars(records)
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(text)
    sys.stdout.write(text)
    return text


if __name__ == "__main__":
    main()

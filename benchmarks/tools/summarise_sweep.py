"""Read a ``bench_attention.py --launch-sweep`` record: the time of each launch configuration.

Prints one line per timed configuration and dtype (medians per layer, ms), then, for a record
with the ``profile`` section, the device time of the two fused kernels in the eager stack. With ``--pick DTYPE``
prints instead, on stdout, the overrides that beat that dtype's defaults by more than
``--margin``, as ``KEY=VALUE`` words for ``bench_attention.py --launch``, and why on stderr. The
defaults are timed first and last in the ``registers`` and ``occupancy`` groups; the faster of
those rows is the bar, so a configuration must beat the better of the two. One configuration
is picked per kernel: among the rows that override only forward keys (``*_fwd``), on the forward
time; among those that override only backward keys, on the backward with ``dattn`` and without,
summed in the proportion a 6-layer stack has them (one layer with ``dattn``, five without).

    python -m benchmarks.tools.summarise_sweep RECORD.json [--pick bf16] [--margin 0.03]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

MEASURES = ("forward", "forward_no_attn", "backward", "backward_with_dattn", "backward_no_dx")
PROFILED = ("epipolar_attention_fwd_kernel", "epipolar_attention_bwd_kernel")
STACK_LAYERS = 6  # the headline stack: the last layer's backward also has dattn


def _ms(row: dict[str, Any], name: str) -> float | None:
    cell = row.get(name)
    return cell.get("median_ms") if isinstance(cell, dict) else None


def table(record: dict[str, Any]) -> str:
    """One line per (dtype, configuration): the overrides and each timed measure."""
    lines = []
    for dtype, block in record.get("kernels", {}).items():
        if not isinstance(block, dict) or "runs" not in block:
            continue
        for row in block["runs"]:
            cells = [f"{m}={_ms(row, m):.3f}" for m in MEASURES if _ms(row, m) is not None]
            lines.append(f"{dtype} {json.dumps(row['overrides'])} " + " ".join(cells))
    for dtype, prof in (record.get("profile") or {}).items():
        if isinstance(prof, dict) and "top_kernels" in prof:
            top = {k["name"]: k for k in prof["top_kernels"]}
            cells = [f"{n} {top[n]['self_device_ms_total']:.3f} ms x{top[n]['calls']}" for n in PROFILED if n in top]
            lines.append(f"profile {dtype}: total {prof['total_device_ms']} ms; " + "; ".join(cells))
    return "\n".join(lines)


def _backward_cost(row: dict[str, Any]) -> float | None:
    plain, dattn = _ms(row, "backward"), _ms(row, "backward_with_dattn")
    if plain is None or dattn is None:
        return None
    return (STACK_LAYERS - 1) * plain + dattn


BACKWARD_ONLY_KEYS = frozenset({"fuse_dots", "merge_taps", "deterministic"})  # launch keys without a suffix


def _side(overrides: dict[str, Any]) -> str | None:
    """``"fwd"`` or ``"bwd"`` for a row that overrides keys of one kernel only, else ``None``
    (also for keys of both, such as ``precision`` or ``num_stages``)."""
    sides = {
        "fwd" if key.endswith("_fwd") else "bwd" if key.endswith("_bwd") or key in BACKWARD_ONLY_KEYS else "both"
        for key in overrides
    }
    return sides.pop() if len(sides) == 1 and sides != {"both"} else None


def pick(record: dict[str, Any], dtype: str, margin: float) -> tuple[list[str], list[str]]:
    """(``KEY=VALUE`` overrides that win, the reasons) for ``dtype``'s rows of ``record``.

    Raises:
        ValueError: the record has no rows of ``dtype`` or no default row.
    """
    runs = record.get("kernels", {}).get(dtype, {}).get("runs")
    if not runs:
        raise ValueError(f"no kernel rows for {dtype}")
    defaults = [row for row in runs if not row["overrides"]]
    if not defaults:
        raise ValueError(f"no default row for {dtype}")
    picked, why = [], []
    for side, cost in (("fwd", lambda r: _ms(r, "forward")), ("bwd", _backward_cost)):
        bars = [c for c in map(cost, defaults) if c is not None]
        if not bars:
            why.append(f"{side}: the defaults were not timed")
            continue
        bar = min(bars)
        timed = [(cost(r), i) for i, r in enumerate(runs) if r["overrides"] and _side(r["overrides"]) == side]
        timed = [(c, i) for c, i in timed if c is not None]
        if not timed:
            why.append(f"{side}: no configuration was timed")
            continue
        best, i = min(timed)
        words = [f"{k}={v}" for k, v in runs[i]["overrides"].items()]
        wins = best < bar * (1 - margin)
        verdict = "picked" if wins else "not picked"
        why.append(f"{side} {' '.join(words)}: {best:.3f} against the defaults' {bar:.3f} ms ({verdict})")
        if wins:
            picked += words
    return picked, why


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("record", type=Path)
    parser.add_argument("--pick", default=None, metavar="DTYPE", help="print the winning overrides of bf16 or fp32")
    parser.add_argument("--margin", type=float, default=0.03, help="a configuration must be this much faster")
    args = parser.parse_args(argv)
    if not args.record.exists():
        print(f"{args.record}: no record (the sweep did not run)", file=sys.stderr)
        return 1
    record = json.loads(args.record.read_text())
    if args.pick is None:
        print(table(record))
        return 0
    try:
        picked, why = pick(record, args.pick, args.margin)
    except ValueError as error:
        print(f"{args.record}: {error}", file=sys.stderr)
        return 1
    print("\n".join(why), file=sys.stderr)
    print(" ".join(picked))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Read a ``bench_attention.py --launch-sweep registers`` record: the time of each register cap.

Prints one line per timed configuration and dtype (medians per layer, ms). With ``--pick DTYPE``
prints instead, on stdout, the caps that beat that dtype's defaults by more than ``--margin``
(the defaults are timed first and last in that group; their faster row is the bar, so a cap
must beat the better of the two), as ``KEY=VALUE`` words for ``bench_attention.py --launch``,
and why on stderr. A cap is picked per kernel: the forward's ``maxnreg_fwd`` on the forward
time, the backward's ``maxnreg_bwd`` on the backward with ``dattn`` and without, summed in the
proportion a 6-layer stack has them (one layer with ``dattn``, five without).

    python benchmarks/summarise_registers.py RECORD.json [--pick bf16] [--margin 0.03]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

MEASURES = ("forward", "backward", "backward_with_dattn", "backward_no_dx")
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
    return "\n".join(lines)


def _backward_cost(row: dict[str, Any]) -> float | None:
    plain, dattn = _ms(row, "backward"), _ms(row, "backward_with_dattn")
    if plain is None or dattn is None:
        return None
    return (STACK_LAYERS - 1) * plain + dattn


def pick(record: dict[str, Any], dtype: str, margin: float) -> tuple[list[str], list[str]]:
    """(``KEY=VALUE`` caps that win, the reasons) for ``dtype``'s rows of ``record``.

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
    for key, cost in (("maxnreg_fwd", lambda r: _ms(r, "forward")), ("maxnreg_bwd", _backward_cost)):
        bars = [c for c in map(cost, defaults) if c is not None]
        if not bars:
            why.append(f"{key}: the defaults were not timed")
            continue
        bar = min(bars)
        timed = [(cost(r), r["overrides"][key]) for r in runs if set(r["overrides"]) == {key}]
        timed = [(c, cap) for c, cap in timed if c is not None]
        if not timed:
            why.append(f"{key}: no cap was timed")
            continue
        best, cap = min(timed)
        wins = best < bar * (1 - margin)
        why.append(f"{key}={cap}: {best:.3f} against the defaults' {bar:.3f} ms ({'picked' if wins else 'not picked'})")
        if wins:
            picked.append(f"{key}={cap}")
    return picked, why


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("record", type=Path)
    parser.add_argument("--pick", default=None, metavar="DTYPE", help="print the winning caps of bf16 or fp32")
    parser.add_argument("--margin", type=float, default=0.03, help="a cap must be this much faster")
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

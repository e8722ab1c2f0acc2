"""The memory ablation of ``bench_train_step --ablation`` as a figure: train and test GiB by factor.

One column per factor of the paper's ablation (depth bins D, matching channels C, layers L), each
varied alone from the default model; the top row is a training step's peak, the bottom row a
no-grad forward's, one line per variant (the unchunked reference and the fused path). A row that
ran out of memory is a gap in its line, marked "OOM".

    python -m benchmarks.tools.plot_memory_ablation RECORD.json [--out RECORD.png]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

FACTORS = (("bins", "D (depth bins)"), ("channels", "C (matching channels)"), ("layers", "L (layers)"))
MEASURES = (("train_gib", "train GiB"), ("test_gib", "test GiB"))


def factor_series(runs: dict[str, list[dict]]) -> dict[str, dict[str, dict[str, list]]]:
    """Per factor and variant, the rows that vary that factor alone, sorted by its value.

    Args:
        runs: ``record["ablation"]["runs"]``: variant → rows with ``bins``, ``channels``, ``layers``
            and ``train_gib`` / ``test_gib`` (or ``error``).

    Returns:
        ``{factor: {variant: {"x": [...], "train_gib": [...], "test_gib": [...], "failed": [...]}}}``;
        a value is None where the row failed (``failed``) or was not measured (on the CPU). The default model (the most common value of each factor) sits
        on every factor's line.
    """
    series: dict[str, dict[str, dict[str, list]]] = {}
    for factor, _ in FACTORS:
        series[factor] = {}
        for variant, rows in runs.items():
            others = [f for f, _ in FACTORS if f != factor]
            default = {f: max((r[f] for r in rows), key=[r[f] for r in rows].count) for f in others}
            chosen = sorted((r for r in rows if all(r[f] == default[f] for f in others)), key=lambda r: r[factor])
            series[factor][variant] = {
                "x": [r[factor] for r in chosen],
                **{key: [r.get(key) for r in chosen] for key, _ in MEASURES},
                "failed": ["error" in r for r in chosen],
            }
    return series


def plot(record: dict, path: Path) -> Path:
    """Draw ``record``'s ablation into ``path`` (PNG).

    Raises:
        SystemExit: the record has no ablation, or matplotlib is missing.
    """
    runs = record.get("ablation", {}).get("runs")
    if not runs:
        raise SystemExit("the record holds no memory ablation (bench_train_step --ablation)")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as error:
        raise SystemExit("plotting needs matplotlib (pip install matplotlib)") from error
    series = factor_series(runs)
    fig, axes = plt.subplots(2, 3, figsize=(13, 7), squeeze=False)
    for col, (factor, label) in enumerate(FACTORS):
        for row, (key, ylabel) in enumerate(MEASURES):
            ax = axes[row, col]
            for variant, line in series[factor].items():
                ys = [float("nan") if y is None else y for y in line[key]]
                ax.plot(line["x"], ys, "o-", label=variant)
                for x, failed in zip(line["x"], line["failed"]):
                    if failed:
                        ax.annotate("OOM", (x, 0), xycoords=("data", "axes fraction"), color="red", fontsize=8,
                                    ha="center", va="bottom")
            ax.set(xlabel=label, ylabel=ylabel, xticks=series[factor][next(iter(series[factor]))]["x"])
            ax.grid(True, alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    env = record.get("environment", {})
    shape = record.get("shape", {})
    fig.suptitle(f"peak memory by factor, {shape.get('width')}x{shape.get('height')}, batch {shape.get('batch')} "
                 f"- {env.get('card')}, {env.get('commit')}")
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("record", type=Path, help="a bench_train_step JSON with an 'ablation' section")
    parser.add_argument("--out", type=Path, default=None, help="PNG path (default: beside the record)")
    args = parser.parse_args(argv)
    if not args.record.is_file():
        parser.error(f"{args.record} not found")
    out = plot(json.loads(args.record.read_text()), args.out or args.record.with_suffix(".png"))
    print("wrote", out)
    return out


if __name__ == "__main__":
    main()

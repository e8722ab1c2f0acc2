"""Issue 7 ablations at an equal budget: ``synthetic_depth.py`` runs launched concurrently on one GPU.

Every run is the same script with the same ``--steps`` (and ``--max-minutes`` safety stop), data
and seeds, differing only by its ``--set`` items (:data:`RUNS`):

==========================  ====================================================================
``main``                    ``configs/synthetic_benchmark.yaml`` (D = 64, adaptive bins, valid mask)
``self_attention_target``   ``model.self_attention=target`` (the released code's refinement)
``self_attention_none``     ``model.self_attention=none``
``bins_48``                 ``model.num_bins=48``
``bins_128``                ``model.num_bins=128``
``fixed_bins``              ``model.adaptive_bins=false`` (the paper's fixed 0.1–100 m range)
``volume_confidence``       ``model.volume_mask=confidence`` (DESIGN §2.3: columns below λ_min zeroed)
``volume_valid``            ``model.volume_mask=valid`` (the released code: columns with an invalid candidate)
``volume_probability``      ``model.volume_scale=probability`` (the attention fed as it is, ``1/D`` per bin when uniform)
``volume_bins``             ``model.volume_scale=bins`` (× ``D``, on the scale of the features beside it)
``no_volume``               ``model.volume_mask=all`` and ``loss.use_teacher_mask=false``: the same network
                            with the image alone and the teacher's objective (the control of
                            ``benchmarks/results/student_vs_teacher_tiny_cpu.json``)
==========================  ====================================================================

The driver first renders the sequences once into ``--cache`` (``synthetic_depth.py
--prepare-only``), then starts every run at once (logs in ``OUT/logs/NAME.log``), waits for all,
and writes the combined table ``OUT/summary.md`` (``summarise_depth.py``), which it prints last.
A run stopped by ``--max-minutes`` is marked in the table: it did not get the equal step budget.
With ``--max-minutes`` well below what the steps need, every run is stopped by it and the runs
compare at equal wall-clock time on the shared GPU instead (``benchmarks/results/synthetic_h100/``).

    python benchmarks/synthetic_ablation.py --steps 500 --max-minutes 6 --out OUT [--only main bins_128]
        [--set key=value ...] [--run-root DIR] [--cache DIR] [--workers 2] [--device cuda] [--commit SHA]
        [--dry-run]
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
if str(BENCH) not in sys.path:  # run as a script: the summariser sits beside this file
    sys.path.insert(0, str(BENCH))

import summarise_depth  # noqa: E402

SCRIPT = BENCH / "synthetic_depth.py"
RUNS: dict[str, tuple[str, ...]] = {
    "main": (),
    "self_attention_target": ("model.self_attention=target",),
    "self_attention_none": ("model.self_attention=none",),
    "bins_48": ("model.num_bins=48",),
    "bins_128": ("model.num_bins=128",),
    "fixed_bins": ("model.adaptive_bins=false",),
    "volume_confidence": ("model.volume_mask=confidence",),
    "volume_valid": ("model.volume_mask=valid",),
    "volume_probability": ("model.volume_scale=probability",),
    "volume_bins": ("model.volume_scale=bins",),
    "no_volume": ("model.volume_mask=all", "loss.use_teacher_mask=false"),
}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=500, help="training steps of every run (default 500)")
    parser.add_argument("--max-minutes", type=float, default=None, help="safety stop of every run's training")
    parser.add_argument("--out", type=Path, default=BENCH / "results" / "synthetic_ablation", help="output folder")
    parser.add_argument("--only", nargs="+", choices=list(RUNS), default=list(RUNS),
                        help="runs to launch (default: all)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override for every run, before the run's own (repeatable)")
    parser.add_argument("--run-root", type=Path, default=None,
                        help="training folders (checkpoints, ~0.5 GB each) go to RUN_ROOT/NAME (default: OUT/NAME/run)")
    parser.add_argument("--cache", default=None, help="rendered-sequence cache (default: synthetic_depth.py's)")
    parser.add_argument("--config", default=None, help="config file of every run (default: synthetic_depth.py's)")
    parser.add_argument("--workers", type=int, default=2, help="data loader workers per run (default 2)")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads per run (default 2)")
    parser.add_argument("--device", default=None, help="torch device of every run")
    parser.add_argument("--commit", default=None, help="commit to record when the checkout has no .git")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    return parser.parse_args(argv)


def common_arguments(args: argparse.Namespace) -> list[str]:
    """``synthetic_depth.py`` options shared by the preparation and every run."""
    options = []
    for flag, value in (("--config", args.config), ("--cache", args.cache)):
        if value is not None:
            options += [flag, str(value)]
    for item in args.overrides:
        options += ["--set", item]
    return options


def prepare_command(args: argparse.Namespace) -> list[str]:
    """Render the sequences into the cache once, before the runs start."""
    return [sys.executable, str(SCRIPT), "--prepare-only", *common_arguments(args)]


def run_command(args: argparse.Namespace, name: str) -> list[str]:
    """The ``synthetic_depth.py`` command line of one run."""
    command = [sys.executable, str(SCRIPT), "--name", name, "--out", str(args.out), "--steps", str(args.steps),
               "--workers", str(args.workers), "--threads", str(args.threads), *common_arguments(args)]
    for flag, value in (("--max-minutes", args.max_minutes), ("--device", args.device), ("--commit", args.commit)):
        if value is not None:
            command += [flag, str(value)]
    if args.run_root is not None:
        command += ["--run-dir", str(args.run_root / name)]
    for item in RUNS[name]:
        command += ["--set", item]
    return command


def launch(args: argparse.Namespace) -> dict[str, int]:
    """Start every run at once, each logging to ``OUT/logs/NAME.log``; wait; exit codes by name."""
    logs = args.out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    running = {}
    for name in args.only:
        with open(logs / f"{name}.log", "w") as log:
            running[name] = subprocess.Popen(run_command(args, name), stdout=log, stderr=subprocess.STDOUT)
        print(f"started {name} (pid {running[name].pid}), log {logs / f'{name}.log'}", flush=True)
    start = time.perf_counter()
    codes = {}
    for name, process in running.items():
        codes[name] = process.wait()
        print(f"{name} exited with {codes[name]} after {time.perf_counter() - start:.0f} s", flush=True)
    return codes


def main(argv: list[str] | None = None) -> int:
    """Prepare, launch, wait, summarise; returns 0 when every run succeeded."""
    args = parse_args(argv)
    commands = [prepare_command(args), *(run_command(args, name) for name in args.only)]
    if args.dry_run:
        print("\n".join(subprocess.list2cmdline(c) for c in commands))
        return 0
    subprocess.run(commands[0], check=True)
    codes = launch(args)
    failed = [name for name, code in codes.items() if code != 0]
    if len(failed) < len(codes):
        print()
        summarise_depth.main([str(args.out), "--markdown", str(args.out / "summary.md")])
    if failed:
        print(f"\nfailed runs (see their logs in {args.out / 'logs'}): {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

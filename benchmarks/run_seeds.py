"""Several depth runs side by side on one device: variants × seeds, then their table and bars.

A learning result needs seeds, and one GPU holds several runs of the synthetic benchmark at once
(three at 640×192 reach 885 steps in about 5.3 minutes of one H200; four slow each other down
to 1.9 it/s). This script renders the synthetic frames once into a shared cache, launches
``benchmarks.synthetic_depth`` (or, for ``--control``, the frame-blind layout control
``benchmarks.tools.layout_code``) for every variant and seed, at most ``--parallel`` at a time,
and then writes the table of :mod:`benchmarks.summarise_depth` with the learning bars.

    python -m benchmarks.run_seeds --out OUT --seeds 0 1 2 \\
        --variant defaults= \\
        --variant "vthb=--set loss.volume_teacher=1 --set loss.volume_hints=1 --set model.volume_scale=bins" \\
        [--control "lc=--set loss.volume_teacher=1 ..." --grid 48x160] [--parallel 3] [--tar OUT/r.tgz] \\
        -- --steps 885 --max-minutes 6.5 --set model.attention_backend=triton [...]

Everything after ``--`` goes to every run (``--config`` there also selects the frames rendered).
Run ``NAME_sS`` trains with ``--set train.seed=S`` and its variant's arguments. Writes
``OUT/NAME_sS.json`` (the run's record), ``OUT/NAME_sS_metrics.jsonl`` (its training log),
``OUT/NAME_sS.log`` (its output) and ``OUT/summary.md``; the runs' folders (checkpoints, depth
panels) stay under ``OUT/runs/``. ``--tar`` packs the records, logs and summary into one file
after every finished run, so a run cut short keeps what finished.
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Run:
    """One run: ``name`` (``VARIANT_sSEED``), the module it runs, its own arguments."""

    name: str
    module: str
    args: tuple[str, ...]


def parse_spec(text: str) -> tuple[str, list[str]]:
    """``"vthb=--set a=1 --set b=2"`` → ``("vthb", ["--set", "a=1", "--set", "b=2"])``."""
    name, sep, rest = text.partition("=")
    if not sep or not name or not name.replace("_", "").replace("-", "").isalnum():
        raise ValueError(f"{text!r}: expected NAME=ARGS (NAME of letters, digits, '_' or '-'; ARGS may be empty)")
    return name, shlex.split(rest)


def plan_runs(
    variants: list[str], controls: list[str], seeds: list[int], common: list[str], grid: str | None
) -> list[Run]:  # fmt: skip
    """Every variant and control at every seed, in that order, seed-major within each."""
    if controls and grid is None:
        raise ValueError("--control needs --grid HxW (the matching grid: the frames / 4)")
    if not variants and not controls:
        raise ValueError("nothing to run: give at least one --variant or --control")
    runs, names = [], set()
    specs = [(spec, "benchmarks.synthetic_depth", []) for spec in variants]
    specs += [(spec, "benchmarks.tools.layout_code", ["--grid", str(grid)]) for spec in controls]
    for spec, module, extra in specs:
        name, args = parse_spec(spec)
        for seed in seeds:
            run_name = f"{name}_s{seed}"
            if run_name in names:
                raise ValueError(f"run {run_name!r} named twice")
            names.add(run_name)
            runs.append(Run(run_name, module, (*extra, *common, "--set", f"train.seed={seed}", *args)))
    return runs


def config_args(common: list[str]) -> list[str]:
    """The ``--config FILE`` among the common arguments (it selects the frames to render)."""
    for i, arg in enumerate(common):
        if arg == "--config" and i + 1 < len(common):
            return ["--config", common[i + 1]]
        if arg.startswith("--config="):
            return [arg]
    return []


def command(run: Run, out: Path, cache: Path) -> list[str]:
    """The run's command line: its module, its arguments, the shared cache and its names."""
    return [sys.executable, "-m", run.module, *run.args, "--cache", str(cache), "--out", str(out / "runs"),
            "--name", run.name]  # fmt: skip


def collect(run: Run, out: Path) -> bool:
    """Copy the run's record and training log beside the others; False if it wrote no record."""
    record = out / "runs" / f"{run.name}.json"
    if not record.exists():
        return False
    shutil.copy(record, out / f"{run.name}.json")
    metrics = out / "runs" / run.name / "run" / "metrics.jsonl"
    if metrics.exists():
        shutil.copy(metrics, out / f"{run.name}_metrics.jsonl")
    return True


def pack(out: Path, tar: Path) -> None:
    """The records, logs and summary of ``out`` (not the run folders) into ``tar``, atomically."""
    partial = tar.with_name(tar.name + ".part")
    with tarfile.open(partial, "w:gz") as archive:
        for path in sorted(out.iterdir()):
            if path.is_file() and path.suffix in (".json", ".jsonl", ".log", ".md") and path != tar:
                archive.add(path, arcname=path.name)
    partial.replace(tar)


def run_all(runs: list[Run], out: Path, cache: Path, parallel: int, tar: Path | None, stagger_s: float = 2.0) -> dict:
    """Launch the runs, at most ``parallel`` at a time; returns ``{name: exit code}``."""
    pending, active, codes = list(runs), {}, {}
    start = time.monotonic()
    try:
        while pending or active:
            while pending and len(active) < parallel:
                run = pending.pop(0)
                log = open(out / f"{run.name}.log", "w")  # noqa: SIM115 (closed when the run ends)
                active[run.name] = (run, subprocess.Popen(command(run, out, cache), stdout=log,
                                                          stderr=subprocess.STDOUT, cwd=REPO), log)  # fmt: skip
                time.sleep(stagger_s)
            for name, (run, process, log) in list(active.items()):
                if process.poll() is None:
                    continue
                log.close()
                del active[name]
                codes[name] = process.returncode
                recorded = collect(run, out)
                print(f"[{time.monotonic() - start:.0f} s] {name}: exit {process.returncode}"
                      f"{'' if recorded else ', no record'}", flush=True)  # fmt: skip
                if tar is not None:
                    pack(out, tar)
            time.sleep(0.5)
    finally:
        for _, process, log in active.values():  # interrupted: stop what still runs
            process.terminate()
            process.wait()
            log.close()
    return codes


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    common = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0], epilog="ARGS after -- go to every run")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="train.seed of each run (default 0)")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=ARGS",
                        help="a synthetic_depth variant (repeatable; NAME= for the config as it is)")
    parser.add_argument("--control", action="append", default=[], metavar="NAME=ARGS",
                        help="a layout_code control run (repeatable; needs --grid)")
    parser.add_argument("--grid", default=None, help="the controls' matching grid HxW (frames / 4)")
    parser.add_argument("--parallel", type=int, default=3, help="runs at a time (default 3)")
    parser.add_argument("--cache", type=Path, default=None, help="frame cache (default OUT/cache)")
    parser.add_argument("--render-processes", type=int, default=8)
    parser.add_argument("--tar", type=Path, default=None, help="also pack the records into this .tgz")
    args = parser.parse_args(own)
    if args.parallel < 1:
        parser.error(f"--parallel must be at least 1, got {args.parallel}")
    try:
        runs = plan_runs(args.variant, args.control, args.seeds, common, args.grid)
    except ValueError as error:
        parser.error(str(error))
    args.out.mkdir(parents=True, exist_ok=True)
    cache = args.cache or args.out / "cache"
    prepare = [sys.executable, "-m", "benchmarks.synthetic_depth", *config_args(common), "--prepare-only",
               "--cache", str(cache), "--render-processes", str(args.render_processes)]  # fmt: skip
    print(f"rendering frames into {cache} ...", flush=True)
    subprocess.run(prepare, check=True, cwd=REPO)
    print(f"{len(runs)} runs, {args.parallel} at a time: {' '.join(r.name for r in runs)}", flush=True)
    codes = run_all(runs, args.out, cache, args.parallel, args.tar)
    records = [args.out / f"{r.name}.json" for r in runs if (args.out / f"{r.name}.json").exists()]
    if records:
        from benchmarks import summarise_depth

        summarise_depth.main([*map(str, records), "--bars", "--markdown", str(args.out / "summary.md")])
    if args.tar is not None:
        pack(args.out, args.tar)
    failed = sorted(name for name, code in codes.items() if code != 0)
    if failed:
        print(f"failed: {' '.join(failed)} (see OUT/NAME.log)", flush=True)
    return {"runs": [r.name for r in runs], "exit_codes": codes, "records": [p.name for p in records]}


if __name__ == "__main__":
    main()

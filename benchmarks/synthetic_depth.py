"""Depth on synthetic scenes: train on synthetic sequences, evaluate every output on unseen ones.

Training sequences are rendered from ``data.synthetic.train_seeds`` and test sequences from
``data.synthetic.val_seeds``, which must be disjoint: the test streets, vehicles, textures and
trajectories were never seen in training. DepthFormer trains self-supervised (paper §3.4: the
photometric objective only; the exact depth is never used) for ``--steps`` steps, then every
output — decoded depth at 4 scales, high-response, context-adjusted, SAD and SSIM arg-min, the
single-frame teacher — is evaluated against the exact rendered depth with the ``synthetic``
preset of ``depthformer evaluate``: per-image median scaling, valid ``1e-3 < gt < 80`` m (the
backdrop, ~250 m away, falls outside), no Garg crop (it removes KITTI's rows without LiDAR;
synthetic depth is dense; ``--set eval.garg_crop=true`` adds it).

Defaults (``configs/synthetic_benchmark.yaml``) are sized for a few minutes of one GPU shared by
about five concurrent runs:

* the paper's 640×192 input (matching grid 48×160): at half that size the true median parallax
  on the grid is 1.1 px, against 2.1 px here (``benchmarks/results/synthetic_parallax.json``), and at the
  tiny config's 64×192 it is 0.65 px, where no cost volume resolved depth on the CPU;
* D = 64 SID bins over 0.1–100 m (each bin 11.6 % deeper than the last, against 5.6 % with the
  paper's 128) and C = 64 matching channels in 4 heads of 16 (the paper's head width), all 6
  layers. The candidate self-attention grows with P·D² and the cross-attention with P·D·C,
  so these sizes cut them about 8× and 4× from the paper's, whose transformer alone took
  408 ms forward and backward on an H200 (``benchmarks/results/reference_nvidia_h200.json``);
* batch 2, 500 steps (about 1.4 epochs of the 736 training samples of 16 sequences of 48
  frames), a constant learning rate of 2e-4 and the reference attention backend; test: 4
  sequences, 188 frames. The step budget is a guess for that shared time, not a measurement;
  since the auto-mask warm-up (``loss.automask_warmup_steps``) the tiny CPU model learns depth
  within 250 steps (``benchmarks/results/tiny_cpu_curve_warmup.json``).

Frames are rendered on the CPU (tens of ms each) once per ``--cache`` folder, shared safely by
concurrent runs (``depthformer.data.synthetic_cache``); training then reads them from memory.

    python -m benchmarks.synthetic_depth --steps 500 --max-minutes 6 --out OUT [--name NAME]
        [--set model.num_bins=128 ...] [--cache DIR] [--workers 2] [--device cuda] [--commit SHA]

Writes ``OUT/NAME.json`` and ``OUT/NAME/depth/depth_*.png``; prints the table last.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.depth_run import (
    REPO,
    add_run_arguments,
    build_record,
    check_run_arguments,
    eval_overrides,
    evaluate_run,
    run_config,
    run_folder,
    run_script,
    setup_device,
    train_for_budget,
    write_and_print,
)
from depthformer.config import Config
from depthformer.data.factory import synthetic_sequences, synthetic_spec
from depthformer.data.sequence import SequenceDataset
from depthformer.data.synthetic_cache import fill_cache
from depthformer.errors import InputError

DEFAULT_CONFIG = REPO / "configs" / "synthetic_benchmark.yaml"
DEFAULT_OUT = REPO / "benchmarks" / "results" / "synthetic_depth"
DEFAULT_CACHE = Path(tempfile.gettempdir()) / "depthformer_synthetic_cache"
SETTING = ("synthetic procedural streets: self-supervised training on the train seeds, evaluation against the "
           "exact rendered depth of disjoint test seeds")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_run_arguments(parser, DEFAULT_CONFIG, DEFAULT_OUT)
    parser.add_argument("--cache", default=str(DEFAULT_CACHE),
                        help="folder of rendered sequences shared by concurrent runs ('' renders in memory "
                             "in each process; default: %(default)s)")
    parser.add_argument("--prepare-only", action="store_true", help="render the sequences into --cache and exit")
    parser.add_argument("--render-processes", type=int, default=min(8, os.cpu_count() or 1),
                        help="processes rendering missing sequences into --cache (default: %(default)s)")
    args = parser.parse_args(argv)
    check_run_arguments(parser, args)
    return args


def check_seeds(cfg: Config) -> None:
    """Train and test seeds must be non-empty and disjoint (the test scenes are unseen).

    Raises:
        InputError: naming the config keys.
    """
    train, test = set(cfg.data.synthetic.train_seeds), set(cfg.data.synthetic.val_seeds)
    if not train or not test:
        raise InputError("data.synthetic.train_seeds and val_seeds (the test seeds) must not be empty")
    if train & test:
        raise InputError(f"data.synthetic.train_seeds and val_seeds share seeds {sorted(train & test)}: "
                         "the test sequences must be unseen")


def prepare_data(cfg: Config, render_processes: int) -> tuple[dict[str, Any], float]:
    """Render the train and test sequences into the cache (``render_processes`` at a time) or,
    without a cache, in memory.

    Returns:
        The data description for the record (seeds, sizes, sample counts, cache) and the
        seconds it took.
    """
    start = time.perf_counter()
    data, synth = cfg.data, cfg.data.synthetic
    if synth.cache_dir:
        fill_cache([*synth.train_seeds, *synth.val_seeds], synthetic_spec(data), synth.cache_dir, render_processes)
    train = SequenceDataset(synthetic_sequences(data, "train"), data.height, data.width, data.context_offsets)
    test = SequenceDataset(synthetic_sequences(data, "val"), data.height, data.width, (-1,))
    description = {
        "dataset": "synthetic", "train_seeds": list(synth.train_seeds), "test_seeds": list(synth.val_seeds),
        "frames_per_sequence": synth.frames_per_sequence, "num_boxes": synth.num_boxes,
        "rendered_size": [data.height, data.width], "train_samples": len(train), "test_frames": len(test),
        "cache_dir": synth.cache_dir or None,
    }
    return description, time.perf_counter() - start


def main(argv: list[str] | None = None) -> dict[str, Any] | None:
    """Prepare, train, evaluate, write the record and print the table; returns the record
    (None with ``--prepare-only``)."""
    start = time.perf_counter()
    args = parse_args(argv)
    cache = str(Path(args.cache).expanduser().resolve()) if args.cache else ""
    cfg, overrides = run_config(args, [f"data.synthetic.cache_dir={cache}"])
    check_seeds(cfg)
    data, prepare_seconds = prepare_data(cfg, args.render_processes)
    if args.prepare_only:
        print(f"prepared {data['train_samples']} training samples and {data['test_frames']} test frames in "
              f"{prepare_seconds:.0f} s (cache: {cache or 'none'})")
        return None
    device = setup_device(args)
    training = train_for_budget(cfg, args.run_dir or run_folder(args) / "run", device, args.resume)
    folder = run_folder(args)
    evaluation = evaluate_run(training.result.checkpoint, "synthetic", device, folder / "depth", args.images,
                              folder / "evaluation.json", eval_overrides(overrides))
    command = ["python", "-m", "benchmarks.synthetic_depth", *(sys.argv[1:] if argv is None else argv)]
    record = build_record("synthetic_depth", SETTING, args, command, cfg, overrides, data, training, evaluation,
                          device, prepare_seconds, time.perf_counter() - start)
    write_and_print(record, args.out, f"DepthFormer on synthetic scenes: {SETTING}.")
    return record


if __name__ == "__main__":
    run_script(main)

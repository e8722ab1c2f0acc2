"""Does the data pipeline keep up with the training step? Samples per second of a training split.

Builds the configured training dataset (``depthformer.data.factory.build_dataset``, with its
augmentation) and reports:

* per sample, on the calling thread: the time to load it (decode and resize the frames, read
  the calibration) and the time of its augmentation (flip, colour jitter);
* for each ``--workers`` count: samples per second through the trainer's own ``DataLoader``
  settings (``collate_frames``, pinned memory on CUDA machines), after the first batch.

A training step of ``S`` ms at batch ``B`` needs ``1000·B/S`` samples per second; the printout
names the step time each worker count can feed.

    python -m benchmarks.tools.data_throughput --config configs/kitti.yaml --set data.root=ROOT \\
        --set data.split=FILE [--workers 0 1 2 4] [--batches 20] [--out data.json]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from benchmarks.bench_reference import environment
from depthformer.config import load_config
from depthformer.data.batch import collate_frames
from depthformer.data.factory import build_dataset
from depthformer.data.transforms import augment_sample
from depthformer.viz.files import write_json


def per_sample_ms(dataset, count: int) -> dict[str, float]:
    """Median milliseconds to load and to augment one sample, over the first ``count`` samples."""
    load, augment = [], []
    rng = np.random.default_rng(0)
    for index in range(min(count, len(dataset))):
        start = time.perf_counter()
        sample = dataset.load_sample(index)
        load.append(time.perf_counter() - start)
        if dataset.augmentation is not None:
            start = time.perf_counter()
            augment_sample(sample, rng, dataset.augmentation)
            augment.append(time.perf_counter() - start)
    result = {"load_ms": round(1e3 * float(np.median(load)), 2)}
    if augment:
        result["augment_ms"] = round(1e3 * float(np.median(augment)), 2)
    return result


def loader_rate(dataset, batch_size: int, workers: int, batches: int) -> dict[str, float]:
    """Samples per second through a ``DataLoader`` like the trainer's, after its first batch."""
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, drop_last=True, collate_fn=collate_frames,
                        num_workers=workers, pin_memory=torch.cuda.is_available())
    iterator = iter(loader)
    started = time.perf_counter()
    next(iterator)
    first = time.perf_counter() - started
    count, start = 0, time.perf_counter()
    for _ in range(batches):
        try:
            next(iterator)
        except StopIteration:
            break
        count += batch_size
    seconds = time.perf_counter() - start
    return {"workers": workers, "first_batch_s": round(first, 3), "samples": count,
            "samples_per_s": round(count / max(seconds, 1e-9), 2)}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", default="configs/kitti.yaml")
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2, 4])
    parser.add_argument("--batches", type=int, default=20, help="timed batches per worker count")
    parser.add_argument("--samples", type=int, default=20, help="samples timed one by one")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--commit", default=None, help="commit SHA to record when the checkout has no .git")
    args = parser.parse_args(argv)
    cfg = load_config(args.config, args.overrides)
    torch.set_num_threads(1)  # what a loader worker has
    dataset = build_dataset(cfg.data, "train", cfg.train.seed)
    record = {
        "benchmark": "data_throughput", "environment": environment(torch.device("cpu"), args.commit),
        "cpu_count": os.cpu_count(), "config": args.config, "overrides": args.overrides,
        "dataset": type(dataset).__name__, "samples_in_split": len(dataset),
        "size": [cfg.data.height, cfg.data.width], "batch_size": cfg.train.batch_size,
        "per_sample": per_sample_ms(dataset, args.samples),
        "loader": [loader_rate(dataset, cfg.train.batch_size, w, args.batches) for w in args.workers],
    }
    per = record["per_sample"]
    print(f"{record['dataset']} at {cfg.data.width}x{cfg.data.height}: load {per['load_ms']} ms"
          + (f", augment {per['augment_ms']} ms" if "augment_ms" in per else "") + " per sample (one thread)")
    for row in record["loader"]:
        feeds = 1e3 * cfg.train.batch_size / max(row["samples_per_s"], 1e-9)
        print(f"  {row['workers']} workers: {row['samples_per_s']:7.1f} samples/s, feeds a step of "
              f">= {feeds:.0f} ms at batch {cfg.train.batch_size} (first batch {row['first_batch_s']} s)")
    if args.out is not None:
        write_json(args.out, record)
    return record


if __name__ == "__main__":
    main()

"""A folder of rendered synthetic sequences, shared between runs and between processes.

Rendering takes about 15 ms (320×96) to 60 ms (640×192) per frame on one CPU core, so every
run that builds its synthetic datasets from scratch pays seconds to minutes before its first
step, once per process. ``data.synthetic.cache_dir`` makes the data factory render each
``(seed, spec)`` once into ``<cache_dir>/<key>/`` (one ``.npy`` file per array of
:class:`~depthformer.data.synthetic.SyntheticSequence`) and memory-map it afterwards, so
concurrent runs share one copy in the page cache.

The key holds the seed, every field of the spec and a digest of the generator's source files:
a changed renderer never serves stale frames. Concurrent processes are safe: each entry is
rendered under an exclusive ``flock`` on ``<key>.lock`` (a process that waited finds the entry
done), written into a temporary folder and renamed into place, so a reader sees a complete
entry or none, even after a writer died mid-way.
"""

from __future__ import annotations

import dataclasses
import fcntl
import functools
import hashlib
import json
import logging
import multiprocessing
import os
import shutil
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from depthformer.data import _synthetic_scene, _synthetic_textures, synthetic
from depthformer.data.synthetic import SyntheticSceneSpec, SyntheticSequence, generate_sequence

__all__ = ["cache_key", "cached_sequence", "fill_cache"]

logger = logging.getLogger(__name__)

# The arrays of a SyntheticSequence; the per-frame ones are memory-mapped when read.
_FRAME_ARRAYS = ("images", "depths", "dynamic")
_SMALL_ARRAYS = ("K", "T_world_cam")


@functools.lru_cache(maxsize=1)
def _generator_digest() -> str:
    """Digest of the generator's source files (part of every key)."""
    digest = hashlib.sha256()
    for module in (synthetic, _synthetic_scene, _synthetic_textures):
        digest.update(Path(module.__file__).read_bytes())
    return digest.hexdigest()[:12]


def cache_key(seed: int, spec: SyntheticSceneSpec) -> str:
    """Folder name of a sequence in the cache, e.g. ``seed3_96x320_48f_<digest>``."""
    payload = json.dumps({"seed": seed, "spec": dataclasses.asdict(spec), "generator": _generator_digest()},
                         sort_keys=True)
    digest = hashlib.sha256(payload.encode()).hexdigest()[:12]
    return f"seed{seed}_{spec.height}x{spec.width}_{spec.num_frames}f_{digest}"


@contextmanager
def _exclusive(lock_path: Path) -> Iterator[None]:
    """Hold an exclusive ``flock`` on ``lock_path`` (created if missing) for the block."""
    with open(lock_path, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _write_entry(entry: Path, sequence: SyntheticSequence) -> None:
    """Write the arrays into a temporary sibling folder, then rename it to ``entry``."""
    tmp = entry.with_name(f".{entry.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        for name in (*_FRAME_ARRAYS, *_SMALL_ARRAYS):
            np.save(tmp / f"{name}.npy", getattr(sequence, name))
        os.rename(tmp, entry)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _read_entry(entry: Path) -> SyntheticSequence:
    """The sequence of a cache entry; frame arrays are copy-on-write memory maps (the file is
    never modified, and tensors made from them are writable)."""
    arrays = {name: np.load(entry / f"{name}.npy", mmap_mode="c") for name in _FRAME_ARRAYS}
    arrays |= {name: np.load(entry / f"{name}.npy") for name in _SMALL_ARRAYS}
    return SyntheticSequence(**arrays)


def cached_sequence(seed: int, spec: SyntheticSceneSpec, cache_dir: str | Path) -> SyntheticSequence:
    """:func:`~depthformer.data.synthetic.generate_sequence`, rendered once per ``cache_dir``.

    Args:
        seed: scene seed.
        spec: scene knobs (size, frames, boxes, …).
        cache_dir: the cache folder (created if missing); safe to share between processes.

    Returns:
        The same arrays as ``generate_sequence(seed, spec)`` (``images`` (N, H, W, 3) uint8,
        ``depths`` (N, H, W) float32 metres, ``dynamic`` (N, H, W) bool memory-mapped; ``K``
        and ``T_world_cam`` in memory).
    """
    cache_dir = Path(cache_dir).expanduser()
    cache_dir.mkdir(parents=True, exist_ok=True)
    entry = cache_dir / cache_key(seed, spec)
    if not entry.is_dir():
        with _exclusive(cache_dir / f"{entry.name}.lock"):
            if not entry.is_dir():  # another process may have written it while this one waited
                start = time.perf_counter()
                _write_entry(entry, generate_sequence(seed, spec))
                logger.info("rendered synthetic seed %d (%d frames of %dx%d) into %s in %.1f s", seed,
                            spec.num_frames, spec.width, spec.height, entry, time.perf_counter() - start)
    return _read_entry(entry)


def _render_into(cache_dir: str, spec: SyntheticSceneSpec, seed: int) -> None:
    """Pool task: make sure ``seed`` is in the cache (nothing is sent back)."""
    cached_sequence(seed, spec, cache_dir)


def fill_cache(seeds: Sequence[int], spec: SyntheticSceneSpec, cache_dir: str | Path, processes: int = 1) -> None:
    """Render every seed missing from the cache, ``processes`` at a time (each seed on one core).

    Safe beside other processes filling the same cache: each seed is still rendered once. The
    pool forks (rendering is numpy only), so call it before CUDA is initialised.
    """
    cache_dir = Path(cache_dir).expanduser()
    missing = [seed for seed in dict.fromkeys(seeds) if not (cache_dir / cache_key(seed, spec)).is_dir()]
    if processes <= 1 or len(missing) <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        for seed in missing:
            cached_sequence(seed, spec, cache_dir)
        return
    context = multiprocessing.get_context("fork")
    with ProcessPoolExecutor(max_workers=min(processes, len(missing)), mp_context=context) as pool:
        list(pool.map(functools.partial(_render_into, str(cache_dir), spec), missing))

"""The rendered-sequence cache (depthformer/data/synthetic_cache.py): same frames, rendered once."""

from __future__ import annotations

import multiprocessing
import time
from pathlib import Path

import numpy as np
import pytest

from depthformer.data import synthetic_cache
from depthformer.data.synthetic import SyntheticSceneSpec, generate_sequence
from depthformer.data.synthetic_cache import cache_key, cached_sequence

TINY = SyntheticSceneSpec(height=12, width=20, num_frames=3, num_boxes=2, static_frames=0)
ARRAYS = ("images", "depths", "dynamic", "K", "T_world_cam")


def _counting_renderer(marker: Path, delay: float = 0.0):
    """A generate_sequence that appends a line to ``marker`` per render (visible across processes)."""

    def render(seed: int, spec: SyntheticSceneSpec):
        with open(marker, "a") as f:
            f.write(f"{seed}\n")
        time.sleep(delay)
        return generate_sequence(seed, spec)

    return render


def test_cached_sequence_equals_the_rendered_one_and_renders_once(tmp_path, monkeypatch):
    marker = tmp_path / "renders.txt"
    monkeypatch.setattr(synthetic_cache, "generate_sequence", _counting_renderer(marker))
    first = cached_sequence(4, TINY, tmp_path / "cache")
    again = cached_sequence(4, TINY, tmp_path / "cache")
    reference = generate_sequence(4, TINY)
    for name in ARRAYS:
        assert np.array_equal(getattr(first, name), getattr(reference, name)), name
        assert np.array_equal(getattr(again, name), getattr(reference, name)), name
    assert marker.read_text().split() == ["4"]
    assert isinstance(again.images, np.memmap)  # read from the cache, not held twice
    again.depths[0, 0, 0] = -1.0  # copy-on-write: the cached file is not modified
    assert np.array_equal(cached_sequence(4, TINY, tmp_path / "cache").depths, reference.depths)
    assert not list((tmp_path / "cache").glob(".*.tmp"))  # no temporary folder left behind


def test_cache_key_names_seed_and_spec():
    key = cache_key(4, TINY)
    assert key.startswith("seed4_12x20_3f_")
    assert cache_key(5, TINY) != key
    assert cache_key(4, SyntheticSceneSpec(height=12, width=20, num_frames=3, num_boxes=3, static_frames=0)) != key


def _load(args: tuple[int, str]) -> np.ndarray:
    seed, cache = args
    return np.asarray(cached_sequence(seed, TINY, cache).images)


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="needs fork")
def test_two_processes_starting_at_once_render_it_once(tmp_path, monkeypatch):
    marker = tmp_path / "renders.txt"
    # The slow render keeps the first process in the lock while the second one arrives.
    monkeypatch.setattr(synthetic_cache, "generate_sequence", _counting_renderer(marker, delay=1.0))
    with multiprocessing.get_context("fork").Pool(2) as pool:
        images = pool.map(_load, [(2, str(tmp_path / "cache"))] * 2)
    assert marker.read_text().split() == ["2"]
    assert np.array_equal(images[0], images[1])
    assert np.array_equal(images[0], generate_sequence(2, TINY).images)


def test_fill_cache_renders_only_the_missing_seeds(tmp_path, monkeypatch):
    marker = tmp_path / "renders.txt"
    monkeypatch.setattr(synthetic_cache, "generate_sequence", _counting_renderer(marker))
    cache = tmp_path / "cache"
    cached_sequence(1, TINY, cache)
    synthetic_cache.fill_cache([1, 2, 3, 3], TINY, cache, processes=2)
    assert sorted(marker.read_text().split()) == ["1", "2", "3"]
    assert sorted(p.name.split("_")[0] for p in cache.iterdir() if p.is_dir()) == ["seed1", "seed2", "seed3"]

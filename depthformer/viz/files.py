"""Atomic output files: nothing the library writes is ever left half-written.

Every output (PNG, ``.npy``, ``.npz``, JSON, PLY, video) is written to a hidden temporary name
beside its destination and renamed into place only once complete; on any error the temporary
file is removed. The temporary name keeps the destination's suffix, because some writers
(``cv2.VideoWriter``) choose the container from it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np


def temporary_name(path: Path) -> Path:
    """The hidden temporary sibling of ``path``, e.g. ``out/.depth.1234.tmp.png``."""
    return path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a temporary path to write; rename it to ``path`` when the block succeeds.

    The parent folder is created. On an exception the temporary file is deleted and the
    exception propagates; an existing ``path`` is then left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temporary_name(path)
    try:
        yield tmp
        if not tmp.exists():
            raise OSError(f"{path}: the writer produced no file")
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_json(path: str | Path, payload: Any) -> Path:
    """Write ``payload`` as indented JSON, atomically."""
    path = Path(path)
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(payload, indent=2) + "\n")
    return path


def write_npy(path: str | Path, array: np.ndarray) -> Path:
    """Write one array as ``.npy``, atomically (``np.save`` to a file object, so no suffix is added)."""
    path = Path(path)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.save(f, array)
    return path

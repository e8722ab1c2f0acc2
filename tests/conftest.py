"""Test-wide setup.

Triton kernels run under the interpreter on machines without a GPU; ``TRITON_INTERPRET`` must be
set before any ``@triton.jit`` function is defined, so it is set here, before test modules import
the library.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

# The tests run many tiny ops, where a second intra-op thread costs more in synchronisation
# than it gains (a float64 gradcheck ran 40x slower with 2 threads on the 2-core CI machine).
torch.set_num_threads(1)

# The shared data folder sits beside the checkout (../shared/data); DEPTHFORMER_SHARED_DATA
# points elsewhere, e.g. for a clone in another directory.
_CANDIDATES = [
    Path(p) for p in (os.environ.get("DEPTHFORMER_SHARED_DATA"),) if p
] + [Path(__file__).resolve().parents[1].parent / "shared" / "data", Path("/work/shared/data")]
SHARED_DATA = next((p for p in _CANDIDATES if p.is_dir()), _CANDIDATES[0])


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The project's shared data folder (real KITTI frames, a DDAD scene, split lists)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder not found (looked in {', '.join(map(str, _CANDIDATES))})")
    return SHARED_DATA



# Free disk where the tests write, lowest after any test (training tests write ~0.5 GB of
# checkpoints each; a full disk once failed CI in its last tests): printed in the summary, which
# `pytest -q` keeps.
_DISK = {"start": 0.0, "lowest": float("inf")}


def _free_gib() -> float:
    return shutil.disk_usage(tempfile.gettempdir()).free / 2**30


def pytest_sessionstart(session) -> None:
    _DISK["start"] = _DISK["lowest"] = _free_gib()


def pytest_runtest_teardown(item, nextitem) -> None:
    _DISK["lowest"] = min(_DISK["lowest"], _free_gib())


def pytest_terminal_summary(terminalreporter) -> None:
    terminalreporter.write_line(
        f"free disk in {tempfile.gettempdir()}: {_DISK['start']:.1f} GiB at the start, "
        f"{_DISK['lowest']:.1f} GiB at the lowest after a test, {_free_gib():.1f} GiB now"
    )

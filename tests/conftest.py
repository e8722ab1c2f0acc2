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

FIXTURES = Path(__file__).resolve().parent / "data" / "fixtures"
# The project's larger data folder (more KITTI frames, a DDAD scene, the split lists): a
# "shared/data" folder beside the checkout, or where DEPTHFORMER_SHARED_DATA points. Only the
# tests of the benchmarks and of DDAD need it; they skip without it.
SHARED_DATA = Path(
    os.environ.get("DEPTHFORMER_SHARED_DATA") or Path(__file__).resolve().parents[1].parent / "shared" / "data"
)


@pytest.fixture(scope="session")
def kitti_fixture() -> Path:
    """A KITTI raw root in the original layout: drive 2011_09_26_drive_0013_sync, left frames
    99–101, right frame 100, the Velodyne scan of frame 100, OXTS packets of frames 96–143, the
    day's calibration and a one-line ``test_files.txt`` (``tests/data/fixtures/kitti/README.md``)."""
    return FIXTURES / "kitti"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The project's larger data folder (benchmarks and DDAD tests only)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder not found at {SHARED_DATA} (set DEPTHFORMER_SHARED_DATA)")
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

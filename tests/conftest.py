"""Test-wide setup.

Triton kernels run under the interpreter on machines without a GPU; ``TRITON_INTERPRET`` must be
set before any ``@triton.jit`` function is defined, so it is set here, before test modules import
the library.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

if not torch.cuda.is_available():
    os.environ.setdefault("TRITON_INTERPRET", "1")

# The tests run many tiny ops, where a second intra-op thread costs more in synchronisation
# than it gains (a float64 gradcheck ran 40x slower with 2 threads on the 2-core CI machine).
torch.set_num_threads(1)

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The project's shared data folder (real KITTI frames, a DDAD scene, split lists)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data folder not found at {SHARED_DATA}")
    return SHARED_DATA

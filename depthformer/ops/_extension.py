"""Loading of the optional CUDA extension ``depthformer._C``: prebuilt, JIT-built, or missing.

The extension is looked up once per process. Whatever happens, the outcome is recorded with its
reason (never swallowed) so the dispatcher can say why ``backend="cuda"`` cannot run and
``depthformer info`` can print it. JIT building (ninja, ``torch.utils.cpp_extension.load``) is
attempted only when ``DEPTHFORMER_JIT=1``, on a machine with a CUDA build of torch and nvcc; it
compiles into ``build/jit/`` inside the checkout (ignored by git), for the architectures of
``TORCH_CUDA_ARCH_LIST`` (default: the visible GPU's), and reuses that build while the sources
are unchanged.
"""

from __future__ import annotations

import importlib
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

import torch

logger = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
CSRC = ROOT / "csrc"
JIT_BUILD_DIR = ROOT / "build" / "jit"
# The same flags as setup.py's. No --use_fast_math: the kernels' softmax, projection and
# LayerNorm statistics keep IEEE expf, division and square root (the reference's arithmetic).
NVCC_FLAGS = ["-O3", "-lineinfo"]
CXX_FLAGS = ["-O3"]


@dataclass(frozen=True)
class ExtensionStatus:
    """Where the CUDA extension came from (``prebuilt``, ``jit``) or why it is ``missing``."""

    state: str
    detail: str
    module: ModuleType | None = None


_STATUS: ExtensionStatus | None = None


def _cuda_sources() -> list[str]:
    if not CSRC.is_dir():
        return []
    return sorted(str(p) for p in CSRC.rglob("*") if p.suffix in (".cu", ".cpp"))


def _jit_build() -> ExtensionStatus:
    sources = _cuda_sources()
    reasons = []
    if not sources:
        reasons.append(f"no CUDA sources in {CSRC}")
    if torch.version.cuda is None:
        reasons.append("torch is a CPU build")
    if shutil.which("nvcc") is None:
        reasons.append("nvcc not found")
    if shutil.which("ninja") is None:
        reasons.append("ninja not found")
    if reasons:
        return ExtensionStatus("missing", "JIT build impossible: " + "; ".join(reasons))
    from torch.utils.cpp_extension import load

    try:
        JIT_BUILD_DIR.mkdir(parents=True, exist_ok=True)
        module = load(
            name="depthformer_C",
            sources=sources,
            extra_cflags=CXX_FLAGS,
            extra_cuda_cflags=NVCC_FLAGS,
            build_directory=str(JIT_BUILD_DIR),
            verbose=os.environ.get("DEPTHFORMER_JIT_VERBOSE", "0") == "1",
        )
    except Exception as err:  # a compiler error is reported, not hidden
        return ExtensionStatus("missing", f"JIT build failed: {err}")
    return ExtensionStatus("jit", f"built from {CSRC} into {JIT_BUILD_DIR}", module)


def extension_status() -> ExtensionStatus:
    """Find (or JIT-build, when allowed) the extension; cached for the process."""
    global _STATUS
    if _STATUS is not None:
        return _STATUS
    try:
        module = importlib.import_module("depthformer._C")
        _STATUS = ExtensionStatus("prebuilt", getattr(module, "__file__", "depthformer._C"), module)
    except ImportError as err:
        if os.environ.get("DEPTHFORMER_JIT", "0") == "1":
            _STATUS = _jit_build()
        else:
            sources = _cuda_sources()
            if torch.version.cuda is None:
                hint = "torch is a CPU build (torch.version.cuda is None), so the CUDA extension can be neither built nor loaded"
            elif sources:
                hint = "build it with `pip install -e .` (nvcc) or set DEPTHFORMER_JIT=1 to compile it with ninja"
            else:
                hint = f"no CUDA sources in {CSRC}"
            _STATUS = ExtensionStatus("missing", f"depthformer._C not installed ({err}); {hint}")
    logger.debug("CUDA extension: %s (%s)", _STATUS.state, _STATUS.detail)
    return _STATUS

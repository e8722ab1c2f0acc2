"""Loading of the optional CUDA extension ``depthformer._C``: prebuilt, JIT-built, or missing.

The extension is looked up once per process. Whatever happens, the outcome is recorded with its
reason (never swallowed) so the dispatcher can say why ``backend="cuda"`` cannot run and
``depthformer info`` can print it. JIT building (ninja, ``torch.utils.cpp_extension.load``) is
attempted only when ``DEPTHFORMER_JIT=1``, on a machine with a CUDA build of torch and nvcc.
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

CSRC = Path(__file__).resolve().parents[2] / "csrc"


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
        module = load(name="depthformer_C", sources=sources, extra_cuda_cflags=["-O3", "-lineinfo"], verbose=False)
    except Exception as err:  # a compiler error is reported, not hidden
        return ExtensionStatus("missing", f"JIT build failed: {err}")
    return ExtensionStatus("jit", f"built from {CSRC}", module)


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
            hint = "set DEPTHFORMER_JIT=1 to build it with ninja" if sources else f"no CUDA sources in {CSRC} yet"
            _STATUS = ExtensionStatus("missing", f"depthformer._C not installed ({err}); {hint}")
    logger.debug("CUDA extension: %s (%s)", _STATUS.state, _STATUS.detail)
    return _STATUS

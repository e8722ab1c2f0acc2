"""``depthformer info``: versions, device, Triton, the CUDA extension and runnable backends."""

from __future__ import annotations

import importlib
import os
import platform

import torch

from depthformer import __version__
from depthformer.ops._dispatch import describe_backends
from depthformer.ops._extension import extension_status


def _version(module: str) -> str:
    try:
        return getattr(importlib.import_module(module), "__version__", "installed")
    except Exception as err:  # report, don't hide: this is a diagnostic
        return f"not available ({type(err).__name__}: {err})"


def _triton_line() -> str:
    version = _version("triton")
    if version.startswith("not available"):
        return version
    if os.environ.get("TRITON_INTERPRET", "0") == "1":
        return f"{version} (interpreter: TRITON_INTERPRET=1)"
    return f"{version} ({'GPU driver' if torch.cuda.is_available() else 'no GPU; set TRITON_INTERPRET=1 for the interpreter'})"


def _device_line() -> str:
    if torch.cuda.is_available():
        names = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
        return f"cuda ({', '.join(names)}; CUDA {torch.version.cuda})"
    return f"cpu ({os.cpu_count()} cores; torch CUDA build: {torch.version.cuda or 'no'})"


def environment_report() -> str:
    """A human-readable multi-line report of the environment."""
    ext = extension_status()
    lines = [
        f"depthformer   {__version__}",
        f"python        {platform.python_version()} ({platform.machine()})",
        f"torch         {torch.__version__}",
        f"numpy         {_version('numpy')}",
        f"opencv        {_version('cv2')}",
        f"triton        {_triton_line()}",
        f"device        {_device_line()}",
        f"extension     depthformer._C: {ext.state} ({ext.detail})",
        "backends      epipolar_cross_attention:",
    ]
    for name, reasons in describe_backends().items():
        lines.append(f"                {name:7s} {'available' if not reasons else 'unavailable: ' + '; '.join(reasons)}")
    env = {k: v for k, v in sorted(os.environ.items()) if k.startswith("DEPTHFORMER_")}
    lines.append("environment   " + (", ".join(f"{k}={v}" for k, v in env.items()) if env else "no DEPTHFORMER_* variables set"))
    return "\n".join(lines)

"""Build script: pure Python everywhere, plus the optional CUDA extension ``depthformer._C``.

The extension is built from ``csrc/`` only where a CUDA build of torch and ``nvcc`` exist, or when
``DEPTHFORMER_BUILD_CUDA=1`` forces it (``=0`` forbids it): ``CUDAExtension`` + ``BuildExtension``
(ninja when installed), for the architectures of ``TORCH_CUDA_ARCH_LIST``. ``kernels/`` is installed as
``depthformer.kernels``, never as a top-level ``kernels`` package.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from setuptools import find_packages, setup

ROOT = Path(__file__).resolve().parent


def _cuda_sources() -> list[str]:
    return sorted(str(p.relative_to(ROOT)) for p in (ROOT / "csrc").rglob("*") if p.suffix in (".cu", ".cpp"))


def _nvcc() -> str | None:
    """nvcc on PATH, else where torch's build helpers look for it (``CUDA_HOME``/bin)."""
    found = shutil.which("nvcc")
    if found:
        return found
    from torch.utils.cpp_extension import CUDA_HOME

    candidate = Path(CUDA_HOME) / "bin" / "nvcc" if CUDA_HOME else None
    return str(candidate) if candidate is not None and candidate.exists() else None


def _want_cuda() -> bool:
    flag = os.environ.get("DEPTHFORMER_BUILD_CUDA", "").strip()
    if flag == "0":
        return False
    sources = _cuda_sources()
    try:
        import torch
    except ImportError:
        if flag == "1":
            raise SystemExit("DEPTHFORMER_BUILD_CUDA=1 but torch is not importable in the build environment")
        print(
            f"depthformer: building without the CUDA extension (torch is not importable by {sys.executable}; "
            "install with that interpreter's torch: python -m pip install --no-build-isolation -e .)",
            file=sys.stderr,
        )
        return False
    nvcc = _nvcc() if torch.version.cuda is not None else None
    have_cuda = nvcc is not None
    reason = f"torch CUDA={torch.version.cuda}, nvcc={nvcc}, csrc sources={len(sources)}"
    if flag == "1":
        if not (have_cuda and sources):
            raise SystemExit(f"DEPTHFORMER_BUILD_CUDA=1 but cannot build: {reason}")
        return True
    if not (have_cuda and sources):
        print(f"depthformer: building without the CUDA extension ({reason})", file=sys.stderr)
        return False
    return True


def _extensions() -> tuple[list, dict]:
    if not _want_cuda():
        return [], {}
    from torch.utils.cpp_extension import BuildExtension, CUDAExtension

    ext = CUDAExtension(
        name="depthformer._C",
        sources=_cuda_sources(),
        # The flags of the JIT build (depthformer/ops/_extension.py); no --use_fast_math (the
        # kernels keep IEEE expf, division and square root). TORCH_CUDA_ARCH_LIST picks the
        # architectures, e.g. "9.0" for H100/H200 (default: the visible GPU's).
        extra_compile_args={"cxx": ["-O3"], "nvcc": ["-O3", "-lineinfo"]},
    )
    return [ext], {"build_ext": BuildExtension}


packages = find_packages(include=["depthformer", "depthformer.*"])
package_dir = {"depthformer.kernels": "kernels", "depthformer.configs": "configs"}
packages.append("depthformer.configs")
if (ROOT / "kernels" / "__init__.py").exists():
    packages.append("depthformer.kernels")

ext_modules, cmdclass = _extensions()
setup(
    packages=packages,
    package_dir=package_dir,
    package_data={"depthformer.data": ["splits/*.txt", "splits/*/*.txt"], "depthformer.configs": ["*.yaml"]},
    ext_modules=ext_modules,
    cmdclass=cmdclass,
)

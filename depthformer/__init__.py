"""DepthFormer: multi-frame self-supervised monocular depth with epipolar transformers.

A pure-PyTorch reference of every network (the specification) and fused Triton/CUDA kernels for
the epipolar cross-attention cost volume, selected by a backend flag. See ``docs/design.md``
for the maths and the README for the CLI.
"""

from pathlib import Path as _Path

__version__ = "0.1.0"

# Run from a source checkout without installing (``PYTHONPATH=.``), the folders that the build maps
# into the package — ``kernels/`` → ``depthformer.kernels``, ``configs/`` → ``depthformer.configs``
# — are found through the checkout's root. An installed package has them in place; no-op there.
_ROOT = _Path(__file__).resolve().parent.parent
if (_ROOT / "kernels" / "__init__.py").is_file() and not (_Path(__file__).parent / "kernels").exists():
    __path__.append(str(_ROOT))  # noqa: F821 - the package's own __path__

"""DepthFormer: multi-frame self-supervised monocular depth with epipolar transformers.

A pure-PyTorch reference of every network (the specification) and fused Triton/CUDA kernels for
the epipolar cross-attention cost volume, selected by a backend flag. See ``DESIGN.md`` in the
repository's shared folder for the maths, and the README for the CLI.
"""

__version__ = "0.1.0"

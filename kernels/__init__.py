"""Triton kernels of the fused epipolar cross-attention, installed as ``depthformer.kernels``.

See docs/design.md: backends.

Leaf package: only :mod:`depthformer.ops.triton_backend` imports it. Importing it imports
Triton and defines the ``@triton.jit`` kernels, so ``TRITON_INTERPRET=1`` (CPU interpreter)
must be set before the first import.

* :mod:`~depthformer.kernels.candidates`: projection of the bins, bilinear gather/scatter,
  LayerNorm statistics (tile helpers).
* :mod:`~depthformer.kernels.attention_fwd`, :mod:`~depthformer.kernels.attention_bwd`: the
  forward and backward kernels, one program per target pixel.
* :mod:`~depthformer.kernels.launch`: host launchers (allocation, tile sizes).
"""

from depthformer.kernels.launch import (
    LaunchConfig,
    SourceOperands,
    VolumeOperands,
    attention_backward,
    attention_forward,
    launch_config,
)

__all__ = [
    "LaunchConfig",
    "SourceOperands",
    "VolumeOperands",
    "attention_backward",
    "attention_forward",
    "launch_config",
]

"""Public differentiable ops with selectable backends (DESIGN §5).

:func:`epipolar_cross_attention` is the cost-volume core; its PyTorch reference is
:func:`~depthformer.ops.epipolar_attention.epipolar_cross_attention_reference`, and
:mod:`depthformer.ops._dispatch` chooses between the backends.
"""

from depthformer.ops._dispatch import BackendUnavailableError, describe_backends
from depthformer.ops.epipolar_attention import (
    AttentionParams,
    CandidateVolume,
    EpipolarSource,
    epipolar_coordinates,
    epipolar_cross_attention,
    epipolar_cross_attention_reference,
    epipolar_sample,
)

__all__ = [
    "AttentionParams",
    "BackendUnavailableError",
    "CandidateVolume",
    "EpipolarSource",
    "describe_backends",
    "epipolar_coordinates",
    "epipolar_cross_attention",
    "epipolar_cross_attention_reference",
    "epipolar_sample",
]

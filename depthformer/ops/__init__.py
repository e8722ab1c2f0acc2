"""Public differentiable ops with selectable backends (docs/design.md: backends).

:func:`epipolar_cross_attention` is the cost-volume core; its PyTorch reference is
:func:`~depthformer.ops.reference.epipolar_cross_attention_reference`, the types that the op,
the dispatcher and every backend share live in :mod:`depthformer.ops.common`, and
:mod:`depthformer.ops._dispatch` chooses between the backends.
"""

from depthformer.ops._dispatch import describe_backends
from depthformer.ops.common import BackendUnavailableError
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

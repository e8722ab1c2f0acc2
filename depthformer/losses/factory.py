"""The objective's :class:`~depthformer.losses.objective.LossWeights` from the ``loss`` config.

Each loss switch is written twice: as a field of :class:`~depthformer.config.LossConfig` (what a
YAML file or ``--set loss.NAME=...`` sets) and as the field of the same name of
:class:`LossWeights` (what :func:`~depthformer.losses.objective.compute_objective` reads, where
it is documented). This module copies one to the other by name, so there is no mapping to keep
in step; ``tests/losses/test_factory.py`` checks that the two sets of fields agree.
"""

from __future__ import annotations

from dataclasses import fields

from depthformer.config import LossConfig
from depthformer.losses.objective import LossWeights

# LossConfig fields the trainer reads itself rather than the objective: the depth-supervised
# matcher's volume weight and the auto-mask warm-up.
TRAINER_OPTIONS = ("matching_volume", "automask_warmup_steps")
# LossWeights fields set from elsewhere in the config: λ_min is model.confidence_threshold (the
# model uses it too).
NOT_LOSS_OPTIONS = ("confidence_threshold",)


def build_loss_weights(loss: LossConfig, confidence_threshold: float) -> LossWeights:
    """The objective's weights and switches.

    Args:
        loss: the ``loss`` section of the config.
        confidence_threshold: ``λ_min`` (``model.confidence_threshold``), in [0, 1].

    Returns:
        :class:`LossWeights` with every shared field copied from ``loss``.

    Raises:
        ValueError: a value the objective rejects (names the field).
    """
    shared = {f.name: getattr(loss, f.name) for f in fields(LossWeights) if f.name not in NOT_LOSS_OPTIONS}
    return LossWeights(confidence_threshold=confidence_threshold, **shared)

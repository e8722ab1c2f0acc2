"""The matching module as a unit that moves between runs (paper §4.5).

The matching module is the feature network ``F``, the epipolar transformer and the context
adjustment: what the depth-supervised pre-training (``train.objective=matching_supervised``)
trains and what ``train.matcher_init`` copies into a new run. ``train.freeze_matcher`` keeps it
fixed there (the paper's frozen-matcher mode; without it, the copy is fine-tuned: "hot swap").
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from torch import nn

from depthformer.errors import InputError
from depthformer.models.depthformer import DepthFormer
from depthformer.training.checkpoint import load_checkpoint

logger = logging.getLogger(__name__)

MATCHER_MODULES = ("matching", "transformer", "context_adjustment")


def matcher_parameters(model: DepthFormer) -> list[nn.Parameter]:
    """The parameters of the matching module (:data:`MATCHER_MODULES`)."""
    return [p for name in MATCHER_MODULES for p in getattr(model, name).parameters()]


def load_matcher(model: DepthFormer, path: str | Path) -> int:
    """Copy the matching module's weights from a checkpoint into ``model``.

    Args:
        model: the model to initialise; the rest of it is left as it is.
        path: a training checkpoint (any objective) whose model has the same matching module.

    Returns:
        The number of tensors copied.

    Raises:
        InputError: the file is missing, is not a checkpoint, or its matching module differs
            (missing keys or other shapes: another ``matching_channels``, heads, layers, …).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"train.matcher_init: {path} not found")
    state = load_checkpoint(path, map_location="cpu").model
    prefixes = tuple(f"{name}." for name in MATCHER_MODULES)
    wanted = {k: v for k, v in model.state_dict().items() if k.startswith(prefixes)}
    missing = sorted(k for k in wanted if k not in state)
    wrong = sorted(k for k in wanted if k in state and state[k].shape != wanted[k].shape)
    if missing or wrong:
        raise InputError(
            f"train.matcher_init: {path} holds another matching module "
            f"({len(missing)} tensors missing, e.g. {missing[:2]}; {len(wrong)} of other shapes, e.g. {wrong[:2]})"
        )
    with torch.no_grad():
        own = model.state_dict()
        for key in wanted:
            own[key].copy_(state[key])
    logger.info("matching module initialised from %s (%d tensors)", path, len(wanted))
    return len(wanted)

"""Trained models for inference: a checkpoint's model rebuilt from its own config.

Shared by ``depthformer evaluate`` and ``depthformer predict``. The model is built from the
config saved in the checkpoint (the resolved config travels with every
checkpoint), optionally with differences on top (a YAML file, ``--set KEY=VALUE``), and its
weights must fit exactly: a checkpoint of another config or version is an
:class:`~depthformer.errors.InputError` naming the file, never a silently partial load.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import torch

from depthformer.config import Config, ConfigError, apply_overrides
from depthformer.errors import InputError
from depthformer.models.depthformer import DepthFormer
from depthformer.models.factory import build_model
from depthformer.training.checkpoint import load_checkpoint

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class LoadedModel:
    """A model rebuilt from a checkpoint, in eval mode on its device, with its resolved config."""

    model: DepthFormer
    config: Config
    checkpoint: Path
    step: int


def load_model(
    path: str | Path, device: torch.device, config_path: str | Path | None = None, overrides: Sequence[str] = ()
) -> LoadedModel:
    """Rebuild the model of a checkpoint and load its weights.

    Raises:
        InputError: missing or unreadable file, a checkpoint of another format version, a
            config this version cannot read, or weights that do not fit the model of the
            config (e.g. another config's checkpoint, or ``--set model.*``) — naming the file.
    """
    path = Path(path)
    try:
        ckpt = load_checkpoint(path, map_location="cpu")
    except ConfigError as err:
        raise InputError(f"{path}: its config is not one this version of depthformer reads ({err})") from None
    except KeyError as err:
        raise InputError(f"{path}: not a DepthFormer checkpoint (no {err} entry)") from None
    cfg = apply_overrides(ckpt.config, config_path, overrides)
    model = build_model(replace(cfg.model, pretrained=None))
    result = model.load_state_dict(ckpt.model, strict=False) if _shapes_fit(model, ckpt.model) else None
    if result is None or result.missing_keys or result.unexpected_keys:
        expected = model.state_dict()
        missing = sorted(set(expected) - set(ckpt.model))
        unexpected = sorted(set(ckpt.model) - set(expected))
        wrong = sorted(k for k in set(expected) & set(ckpt.model) if expected[k].shape != ckpt.model[k].shape)
        raise InputError(
            f"{path}: weights do not fit the model of its config (another config or version?): "
            f"{len(missing)} missing, {len(unexpected)} unexpected, {len(wrong)} of another shape "
            f"(e.g. {(missing + unexpected + wrong)[:3]})"
        )
    model.to(device).eval()
    logger.info("loaded %s (step %d, commit %s)", path, ckpt.step, ckpt.commit[:12])
    return LoadedModel(model, cfg, path, ckpt.step)


def _shapes_fit(model: torch.nn.Module, state: dict[str, torch.Tensor]) -> bool:
    expected = model.state_dict()
    return all(expected[k].shape == v.shape for k, v in state.items() if k in expected)

"""Checkpoints: model, optimiser, scheduler, step, resolved config and commit, written atomically."""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from depthformer.config import Config, config_from_dict, config_to_dict
from depthformer.errors import InputError

FORMAT_VERSION = 1


def git_commit() -> str:
    """The repository's HEAD commit, or "unknown" outside a git checkout."""
    try:
        root = Path(__file__).resolve().parents[2]
        out = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


@dataclass
class Checkpoint:
    """What a checkpoint holds (``optimizer``/``scheduler`` are state dicts or None)."""

    model: dict[str, torch.Tensor]
    config: Config
    step: int
    epoch: int
    epoch_batch: int
    optimizer: dict[str, Any] | None = None
    scheduler: dict[str, Any] | None = None
    commit: str = "unknown"


def save_checkpoint(path: str | Path, ckpt: Checkpoint) -> Path:
    """Write via a temporary file and rename, so an interruption never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT_VERSION,
        "model": ckpt.model,
        "config": config_to_dict(ckpt.config),
        "step": ckpt.step,
        "epoch": ckpt.epoch,
        "epoch_batch": ckpt.epoch_batch,
        "optimizer": ckpt.optimizer,
        "scheduler": ckpt.scheduler,
        "commit": ckpt.commit,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint`.

    Raises:
        InputError: missing file, unreadable file, or not a DepthFormer checkpoint.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: checkpoint not found")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # torch.load raises pickle, zip and OS errors
        raise InputError(f"{path}: not a readable checkpoint ({type(err).__name__}: {err})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_VERSION or "model" not in payload:
        raise InputError(f"{path}: not a DepthFormer checkpoint (format {FORMAT_VERSION})")
    return Checkpoint(
        model=payload["model"],
        config=config_from_dict(payload["config"]),
        step=payload["step"],
        epoch=payload["epoch"],
        epoch_batch=payload["epoch_batch"],
        optimizer=payload.get("optimizer"),
        scheduler=payload.get("scheduler"),
        commit=payload.get("commit", "unknown"),
    )

"""The torch device a command runs on, from its ``--device`` argument, and its precision.

Training, evaluation, prediction and the demo all resolve ``--device`` (and enter their
``precision``) here, so that none of them imports another to do it.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import torch

from depthformer.errors import InputError


def resolve_device(device: str | None) -> torch.device:
    """The device named by ``device``; ``None`` picks CUDA when a GPU is available, else CPU.

    Args:
        device: a torch device string (``"cpu"``, ``"cuda"``, ``"cuda:1"``) or ``None``.

    Returns:
        The device.

    Raises:
        InputError: ``device`` names CUDA but no CUDA GPU is available.
    """
    if device is None:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"--device {device}: no CUDA GPU is available")
    return dev


PRECISIONS = ("fp32", "bf16")


def check_precision(precision: str) -> None:
    """Raises InputError unless ``precision`` is one of :data:`PRECISIONS`."""
    if precision not in PRECISIONS:
        raise InputError(f"precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")


def autocast(device: torch.device, precision: str) -> AbstractContextManager:
    """bf16 autocast on ``device`` for ``precision="bf16"`` (weights stay float32; matrix products,
    convolutions and the fused attention run in bf16; geometry stays float32), a no-op for
    ``"fp32"``.

    Raises:
        InputError: another precision.
    """
    check_precision(precision)
    return torch.autocast(device.type, dtype=torch.bfloat16) if precision == "bf16" else nullcontext()

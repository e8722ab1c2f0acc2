"""The torch device a command runs on, from its ``--device`` argument.

Training, evaluation, prediction and the demo all resolve ``--device`` here, so that none of
them imports another to do it.
"""

from __future__ import annotations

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

"""Run logs: ``metrics.jsonl`` (always) and TensorBoard scalars (when tensorboard is installed)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


class RunLogger:
    """Appends one JSON record per call to ``RUN_DIR/metrics.jsonl`` and mirrors numbers to TensorBoard.

    Args:
        run_dir: the run folder.
        tensorboard: write TensorBoard event files too, if ``torch.utils.tensorboard`` imports.
    """

    def __init__(self, run_dir: str | Path, tensorboard: bool = True) -> None:
        self.path = Path(run_dir) / "metrics.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("a")
        self._writer = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as err:  # optional dependency: say so once, at debug level
                logger.debug("TensorBoard logging off: %s", err)
            else:
                self._writer = SummaryWriter(str(Path(run_dir) / "tensorboard"))

    def write(self, step: int, record: dict[str, Any], prefix: str = "train") -> None:
        """Log ``record`` (numbers and strings) at ``step``."""
        self._file.write(json.dumps({"step": step, "kind": prefix, **record}) + "\n")
        self._file.flush()
        if self._writer is not None:
            for key, value in record.items():
                if isinstance(value, (int, float)):
                    self._writer.add_scalar(f"{prefix}/{key}", value, step)

    def close(self) -> None:
        self._file.close()
        if self._writer is not None:
            self._writer.close()

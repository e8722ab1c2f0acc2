"""What the checkpoint probes share: their command-line arguments and the synthetic test set.

A probe (``probe_volume_use.py``, ``true_pose_eval.py``) loads a checkpoint, rebuilds its
synthetic test split and evaluates it under the benchmark protocol (median scaling, 0.001–80 m,
no Garg crop) with some part of the model changed.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import torch
from torch.utils.data import DataLoader

from depthformer.config import EvalConfig
from depthformer.evaluation.evaluate import collate_evaluation, evaluation_dataset
from depthformer.evaluation.loading import LoadedModel, load_model
from depthformer.evaluation.protocol import eval_preset


def add_probe_arguments(parser: argparse.ArgumentParser, batch_help: str = "frames per batch") -> None:
    """The checkpoint, ``--set`` overrides, ``--batch-size``, ``--out`` and ``--device``."""
    parser.add_argument("checkpoint")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--batch-size", type=int, default=4, help=batch_help)
    parser.add_argument("--out", default=None, help="write the report as JSON here")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")


@dataclass
class ProbeInputs:
    """A loaded checkpoint (its model in eval mode), the test batches and the protocol."""

    loaded: LoadedModel
    loader: DataLoader
    frames: int
    protocol: EvalConfig
    device: torch.device

    @property
    def model(self):
        return self.loaded.model


def probe_inputs(args: argparse.Namespace) -> ProbeInputs:
    """Load ``args.checkpoint`` (with ``args.overrides``) and its synthetic test split."""
    device = torch.device(args.device)
    loaded = load_model(args.checkpoint, device, None, args.overrides)
    loaded.model.eval()
    dataset = evaluation_dataset(loaded.config, "synthetic", None)
    loader = DataLoader(dataset, batch_size=args.batch_size, collate_fn=collate_evaluation)
    return ProbeInputs(loaded, loader, len(dataset), eval_preset("synthetic"), device)

"""The ``--config`` / ``--set`` arguments of the tools that build a run from a config
(``gradient_flow``, ``pose_gradient``, ``motion_descent``), as ``depthformer train`` reads them."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from depthformer.config import Config, load_config


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config YAML`` and ``--set KEY=VALUE ...`` (repeatable, several items each)."""
    parser.add_argument("--config", default=None, help="YAML config (differences from the defaults)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], nargs="+", metavar="KEY=VALUE")


def config_from_arguments(args: argparse.Namespace, extra: Sequence[str] = ()) -> tuple[Config, list[str]]:
    """The config of ``args.config`` with the ``--set`` items, then ``extra`` (the tool's own
    settings, applied last), and the override list applied, for the record."""
    overrides = [item for group in args.overrides for item in group] + list(extra)
    return load_config(args.config, overrides), overrides

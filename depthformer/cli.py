"""Command-line interface: ``depthformer <subcommand>`` (also ``python -m depthformer``).

Parsing only: each subcommand hands typed arguments to the library. Errors from bad input
(:class:`~depthformer.errors.InputError`, missing files) are printed as one line naming the file
or key, with a non-zero exit; ``DEPTHFORMER_DEBUG=1`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Callable, Sequence

from depthformer.errors import DepthFormerError

logger = logging.getLogger("depthformer")

EXIT_INPUT_ERROR = 2
EXIT_NOT_IMPLEMENTED = 3


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="YAML file of differences from the defaults")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="override one config value, e.g. --set model.num_bins=64 (repeatable)",
    )
    parser.add_argument("--run-dir", metavar="DIR", help="folder for checkpoints, logs and outputs")
    parser.add_argument("--device", default=None, help="torch device, e.g. cpu, cuda, cuda:1 (default: cuda if available)")


def _cmd_info(args: argparse.Namespace) -> int:
    from depthformer.info import environment_report

    print(environment_report())
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from depthformer.demo import run_demo

    run_demo(out_dir=args.out, steps=args.steps, device=args.device, overrides=args.overrides, config_path=args.config)
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    from depthformer.config import load_config
    from depthformer.training.trainer import train

    cfg = load_config(args.config, args.overrides)
    train(cfg, run_dir=args.run_dir or "runs/train", device=args.device, resume=args.resume)
    return 0


def _not_implemented(name: str, issue: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        print(f"depthformer {name}: not implemented yet ({issue})", file=sys.stderr)
        return EXIT_NOT_IMPLEMENTED

    return run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="depthformer",
        description="Multi-frame self-supervised monocular depth with epipolar transformers (DepthFormer).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("train", help="train depth and ego-motion from videos (photometric loss)")
    _add_common(p)
    p.add_argument("--resume", metavar="CKPT", help="continue from a checkpoint ('last' = the run dir's latest)")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("evaluate", help="evaluate every output of a checkpoint (KITTI/DDAD protocol)")
    _add_common(p)
    p.add_argument("--checkpoint", required=True)
    p.set_defaults(func=_not_implemented("evaluate", "evaluation issue"))

    p = sub.add_parser("predict", help="predict depth for a folder of frames or a video")
    _add_common(p)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--input", required=True)
    p.add_argument("--out", required=True)
    p.set_defaults(func=_not_implemented("predict", "evaluation issue"))

    p = sub.add_parser("export-gt", help="export KITTI ground-truth depth (Velodyne / annotated) to .npz")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="eigen")
    p.add_argument("--out", required=True)
    p.set_defaults(func=_not_implemented("export-gt", "evaluation issue"))

    p = sub.add_parser("benchmark", help="microbenchmarks and end-to-end runs")
    p.add_argument("name", nargs="?", default="attention")
    p.set_defaults(func=_not_implemented("benchmark", "kernel and results issues"))

    p = sub.add_parser("demo", help="train the tiny model on synthetic scenes, evaluate, write depth PNGs")
    p.add_argument("--out", default="demo_out", help="output folder (default: demo_out)")
    p.add_argument("--steps", type=int, default=None, help="training steps (default: the tiny config's)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--config", default=None, help="config file (default: the embedded tiny config)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("info", help="versions, device, Triton, CUDA extension, available backends")
    p.set_defaults(func=_cmd_info)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        datefmt="%H:%M:%S",
    )
    debug = os.environ.get("DEPTHFORMER_DEBUG", "0") == "1"
    try:
        return args.func(args)
    except (DepthFormerError, FileNotFoundError, IsADirectoryError, PermissionError) as err:
        if debug:
            raise
        print(f"depthformer {args.command}: error: {err}", file=sys.stderr)
        return EXIT_INPUT_ERROR
    except KeyboardInterrupt:
        print(f"depthformer {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

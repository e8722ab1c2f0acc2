"""Command-line interface: ``depthformer <subcommand>`` (also ``python -m depthformer``).

Parsing only: each subcommand hands typed arguments to the library. Errors from bad input
(:class:`~depthformer.errors.InputError`, missing files) are printed as one line naming the file
or key, with a non-zero exit; ``DEPTHFORMER_DEBUG=1`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from collections.abc import Sequence

from depthformer.errors import DepthFormerError

# Each subcommand imports the library modules it runs inside its handler (no cycle to dodge:
# nothing in the library imports the CLI), so that ``--help`` and argument errors answer
# without importing torch and the training stack.

logger = logging.getLogger("depthformer")

EXIT_INPUT_ERROR = 2
PRECISIONS = ("fp32", "bf16")  # depthformer.device.PRECISIONS, without importing torch
PRECISION_HELP = "inference precision: fp32, or bf16 autocast (default: fp32)"


def _add_common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", metavar="FILE", help="YAML file of differences from the defaults")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
        help="override one config value, e.g. --set model.num_bins=64 (repeatable)",
    )
    parser.add_argument("--run-dir", metavar="DIR", help="folder for checkpoints, logs and outputs")
    parser.add_argument("--device", default=None, help="torch device, e.g. cpu, cuda, cuda:1 (default: cuda if available)")
    parser.add_argument(
        "--memory-budget", type=float, default=None, metavar="GB",
        help="GiB per chunk of the cost volume's candidate stack (model.memory_budget_gb)",
    )


def _cmd_info(args: argparse.Namespace) -> int:
    from depthformer.info import environment_report

    print(environment_report())
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    from depthformer.demo import run_demo

    run_demo(out_dir=args.out, steps=args.steps, device=args.device, overrides=args.overrides, config_path=args.config)
    return 0


def _overrides(args: argparse.Namespace) -> list[str]:
    """``--set`` items, plus ``data.skip_bad_samples=true`` for ``--skip-bad-samples``,
    ``model.memory_budget_gb=GB`` for ``--memory-budget GB`` and ``model.pretrained=PATH`` for
    ``--pretrained PATH``."""
    items = [*args.overrides, *(["data.skip_bad_samples=true"] if getattr(args, "skip_bad_samples", False) else [])]
    if getattr(args, "memory_budget", None) is not None:
        items.append(f"model.memory_budget_gb={args.memory_budget}")
    if getattr(args, "pretrained", None):
        items.append(f"model.pretrained={json.dumps(args.pretrained)}")  # quoted: any path stays a string
    return items


def _cmd_train(args: argparse.Namespace) -> int:
    from depthformer.config import load_config
    from depthformer.training.trainer import train

    cfg = load_config(args.config, _overrides(args))
    train(cfg, run_dir=args.run_dir or "runs/train", device=args.device, resume=args.resume)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from depthformer.evaluation.evaluate import run_evaluation

    result, report = run_evaluation(
        args.checkpoint, args.split, data_root=args.data, out=args.out, gt_path=args.gt,
        split_file=args.split_file, post_process=args.post_process, device=args.device, batch_size=args.batch_size,
        config_path=args.config, overrides=_overrides(args), backend=args.backend, precision=args.precision,
    )
    p = report["protocol"]
    print(f"DepthFormer evaluation: {report['checkpoint']} (step {report['step']}) on {result.num_images} "
          f"{args.split} images at {report['input_size'][1]}x{report['input_size'][0]}; cap {p['max_depth']:g} m, "
          f"Garg crop {'on' if p['garg_crop'] else 'off'}, median scaling {'on' if p['median_scaling'] else 'off'}, "
          f"flip post-processing {'on' if p['post_process'] else 'off'}\n")
    if result.teacher_fallback:
        print(f"{len(result.teacher_fallback)} of the {result.num_images} images have no t-1 frame: every output "
              f"is the single-frame teacher's depth there (first: {result.teacher_fallback[0]})")
    if result.bad_samples:
        print(f"{len(result.bad_samples)} bad samples left out (--skip-bad-samples; first: {result.bad_samples[0]})")
    print(result.table())
    if args.out:
        print(f"\nmetrics: {args.out}")
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    from depthformer.evaluation.predict import PredictOptions, run_prediction

    options = PredictOptions(ply=args.ply, accumulate=args.accumulate, batch_size=args.batch_size,
                             ply_stride=args.ply_stride, max_depth=args.max_depth, precision=args.precision)
    summary = run_prediction(args.checkpoint, args.input, args.intrinsics, args.out, options, device=args.device,
                             config_path=args.config, overrides=_overrides(args))
    print(summary.describe())
    return 0


def _cmd_export_gt(args: argparse.Namespace) -> int:
    from depthformer.evaluation.export_gt import export_ground_truth, save_ground_truth

    gt = export_ground_truth(args.data, args.split, args.split_file)
    path = save_ground_truth(gt, args.out)
    sizes = sorted({f"{d.shape[1]}x{d.shape[0]}" for d in gt.depths})
    valid = sum(int((d > 0).sum()) for d in gt.depths) / max(len(gt), 1)
    print(f"wrote {len(gt)} {gt.source} ground-truth maps of the {gt.split} split ({', '.join(sizes)}; "
          f"{valid:.0f} valid pixels per map on average) to {path}")
    return 0


def _cmd_benchmark(args: argparse.Namespace) -> int:
    from depthformer import benchmark_scripts

    if args.name is None or args.list:
        for name, summary in benchmark_scripts.available().items():
            print(f"{name:26s} {summary}")
        return 0
    return benchmark_scripts.run(args.name, args.args)


def _add_evaluation_commands(sub: argparse._SubParsersAction, skip_help: str) -> None:
    """The ``evaluate``, ``predict`` and ``export-gt`` subcommands (docs/design.md: evaluation)."""
    p = sub.add_parser("evaluate", help="evaluate every output of a checkpoint (KITTI/DDAD protocol)")
    _add_common(p)
    p.add_argument("--checkpoint", required=True, metavar="CKPT")
    p.add_argument("--data", metavar="ROOT", help="dataset root (not needed for --split synthetic)")
    p.add_argument("--split", required=True, choices=("eigen", "eigen_benchmark", "ddad", "folder", "synthetic"))
    p.add_argument("--gt", metavar="NPZ", help="ground truth from export-gt (required for eigen; "
                   "eigen_benchmark reads the annotated PNGs without it)")
    p.add_argument("--split-file", metavar="FILE", help="KITTI: a list of 'folder frame side' lines instead of the split's")
    p.add_argument("--post-process", action="store_true", help="flip post-processing of every output")
    p.add_argument("--out", default="metrics.json", metavar="JSON", help="metrics file (default: metrics.json)")
    p.add_argument("--batch-size", type=int, default=None, help="default: the training batch size")
    p.add_argument("--backend", default=None, help="epipolar attention backend (torch, triton, cuda, auto)")
    p.add_argument("--skip-bad-samples", action="store_true", help=skip_help)
    p.add_argument("--precision", choices=PRECISIONS, default="fp32", help=PRECISION_HELP)
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("predict", help="predict depth for a folder of frames or a video")
    _add_common(p)
    p.add_argument("--checkpoint", required=True, metavar="CKPT")
    p.add_argument("--input", required=True, metavar="FRAMES_DIR|VIDEO")
    p.add_argument("--intrinsics", required=True, metavar="FILE|fx,fy,cx,cy",
                   help="camera intrinsics in pixels of the input frames")
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--ply", action="store_true", help="also write a coloured point cloud per frame")
    p.add_argument("--accumulate", action="store_true",
                   help="one point cloud of the whole sequence, chained with the predicted poses")
    p.add_argument("--ply-stride", type=int, default=1, help="keep every N-th pixel in the point clouds")
    p.add_argument("--max-depth", type=float, default=None, help="drop points at or beyond this depth (m)")
    p.add_argument("--batch-size", type=int, default=4, help="frames per forward pass (default: 4)")
    p.add_argument("--precision", choices=PRECISIONS, default="fp32", help=PRECISION_HELP)
    p.set_defaults(func=_cmd_predict)

    p = sub.add_parser("export-gt", help="export KITTI ground-truth depth (Velodyne / annotated) to .npz")
    p.add_argument("--data", required=True, metavar="KITTI_ROOT")
    p.add_argument("--split", default="eigen", choices=("eigen", "eigen_benchmark"),
                   help="eigen: project raw Velodyne scans; eigen_benchmark: annotated maps")
    p.add_argument("--split-file", metavar="FILE", help="a list of 'folder frame side' lines instead of the split's")
    p.add_argument("--out", required=True, metavar="NPZ")
    p.set_defaults(func=_cmd_export_gt)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="depthformer",
        description="Multi-frame self-supervised monocular depth with epipolar transformers (DepthFormer).",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    skip_help = "skip samples whose files fail to load (sets data.skip_bad_samples=true)"
    p = sub.add_parser("train", help="train depth and ego-motion from videos (photometric loss)")
    _add_common(p)
    p.add_argument("--resume", metavar="CKPT", help="continue from a checkpoint ('last' = the run dir's latest)")
    p.add_argument("--skip-bad-samples", action="store_true", help=skip_help)
    p.add_argument("--pretrained", metavar="PTH", help="torchvision-format ResNet state_dict for the depth, "
                   "teacher and pose ResNets (sets model.pretrained; nothing is downloaded)")  # fmt: skip
    p.set_defaults(func=_cmd_train)

    _add_evaluation_commands(sub, skip_help)

    p = sub.add_parser(
        "benchmark", help="run a script of the checkout's benchmarks/ (no name: list them)",
        description="Run benchmarks/NAME.py (python -m benchmarks.NAME; tools.NAME for the diagnostics) with the "
        "arguments that follow (each script's --help lists them).",
    )  # fmt: skip
    p.add_argument("--list", action="store_true", help="list the scripts with their first docstring line")
    p.add_argument("name", nargs="?", default=None, help="script name, e.g. synthetic_depth or bench-attention")
    p.add_argument("args", nargs=argparse.REMAINDER, help="arguments passed to the script")
    p.set_defaults(func=_cmd_benchmark)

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

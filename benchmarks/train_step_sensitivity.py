"""How far a few training steps amplify a rounding-sized difference (issue 6's loss gap).

``bench_train_step.py`` gave, on an H100, a third-step loss of 0.94 with the torch backend and
1.11-1.14 with triton, from the same initial weights and batch. This runs the same steps twice on
one backend: exactly, and with every cross-attention layer's output tokens multiplied by
``1 + ε·N(0, 1)`` (ε = 1e-6 by default, the size of another backend's rounding). If the two runs
part as far as the backends did, the gap is the first steps' sensitivity on random frames, not a
difference between the backends.

    python benchmarks/train_step_sensitivity.py [--config configs/kitti.yaml] [--steps 4] \\
        [--eps 1e-6] [--device cpu] [--out sensitivity.json]

On this machine's CPU the KITTI model takes about 5 minutes a step (one thread).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
for path in (str(REPO), str(BENCH)):
    if path not in sys.path:  # run as a script from a checkout
        sys.path.insert(0, path)

import torch
from bench_reference import random_frames
from bench_train_step import config_shape

import depthformer.ops.epipolar_attention as attention
from depthformer.config import load_config
from depthformer.training.trainer import Trainer


def losses(config: Path, overrides: list[str], steps: int, eps: float, device: torch.device) -> list[float]:
    """The loss of each of ``steps`` training steps from the config's initial weights; ``eps > 0``
    perturbs the torch backend's cross-attention outputs (the reference op) by that relative size."""
    cfg = load_config(config, ["model.attention_backend=torch", *overrides])
    exact = attention.epipolar_cross_attention_reference
    generator = torch.Generator().manual_seed(0)

    def perturbed(*args, **kwargs):
        t_out, attn, logits = exact(*args, **kwargs)
        noise = torch.randn(t_out.shape, generator=generator).to(t_out)
        return t_out * (1 + eps * noise), attn, logits

    attention.epipolar_cross_attention_reference = perturbed if eps > 0 else exact
    try:
        with tempfile.TemporaryDirectory() as run_dir:
            trainer = Trainer(cfg, run_dir, device, dataset=[None] * cfg.train.batch_size)
            batch = random_frames(config_shape(cfg), device, 0)
            return [trainer.train_step(batch)["total"] for _ in range(steps)]
    finally:
        attention.epipolar_cross_attention_reference = exact


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=REPO / "configs" / "kitti.yaml")
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--eps", type=float, default=1e-6)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    record = {"benchmark": "train_step_sensitivity", "config": str(args.config), "overrides": args.overrides,
              "eps": args.eps, "device": str(device), "torch": torch.__version__,
              "losses": {name: losses(args.config, args.overrides, args.steps, eps, device)
                         for name, eps in (("exact", 0.0), ("perturbed", args.eps))}}  # fmt: skip
    for name, values in record["losses"].items():
        print(f"{name:<10}" + "".join(f"{v:12.6f}" for v in values))
    if args.out:
        args.out.write_text(json.dumps(record, indent=1) + "\n")
    return record


if __name__ == "__main__":
    main()

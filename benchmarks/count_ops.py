"""How many operator calls one forward of the fused stack makes (issue 6, the launch-bound forward).

Runs the 6-layer ``EpipolarTransformer(self_attention="target")`` with ``backend="triton"`` once,
with autograd on (as ``bench_attention.py``'s ``forward``), under a ``TorchDispatchMode`` that
counts every ATen operator call and every custom op (``depthformer::…``), per storage dtype.
What runs inside a custom op (its host tensors and the Triton launch) is hidden from the mode
and counted as one call. The count does not depend on the image size, so a small grid is used
and it runs on the CPU (Triton under ``TRITON_INTERPRET=1``) in seconds; view-like calls
(``view``, ``permute``, ``t``, …) launch no kernel and are counted apart.

    python benchmarks/count_ops.py --out benchmarks/results/count_ops_cpu.json
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
from pathlib import Path

os.environ.setdefault("TRITON_INTERPRET", "1")  # before Triton defines its kernels (CPU)

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
if str(REPO) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(REPO))

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from depthformer.geometry.bins import depth_bins
from depthformer.models.attention import EpipolarTransformer
from depthformer.ops import EpipolarSource
from depthformer.training.checkpoint import git_commit

VIEW_OPS = {"view", "_unsafe_view", "permute", "t", "transpose", "unsqueeze", "squeeze", "expand",
            "slice", "select", "detach", "alias", "reshape", "as_strided", "unflatten", "split"}  # fmt: skip


class _Counter(TorchDispatchMode):
    def __init__(self) -> None:
        super().__init__()
        self.calls: collections.Counter[str] = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.calls[str(func.overloadpacket)] += 1
        return func(*args, **(kwargs or {}))


def count(dtype: torch.dtype, layers: int = 6, channels: int = 128, heads: int = 8) -> dict:
    """Operator calls of one forward (autograd on) of the fused stack in ``dtype`` storage."""
    B, h, w, D = 1, 6, 20, 8
    torch.manual_seed(0)
    model = EpipolarTransformer(channels=channels, heads=heads, layers=layers, self_attention="target").to(
        dtype
    )
    target = torch.randn(B, channels, h, w, dtype=dtype, requires_grad=True)
    context = torch.randn(B, channels, h, w, dtype=dtype, requires_grad=True)
    K = torch.tensor([[[20.0, 0.0, 10.0], [0.0, 20.0, 3.0], [0.0, 0.0, 1.0]]])
    T = torch.eye(4)[None].clone()
    T[0, 2, 3] = -1.0
    source = EpipolarSource(context, K, T, depth_bins(D, 1.0, 50.0)[None])
    counter = _Counter()
    with counter:
        model(target, source, backend="triton")
    calls = counter.calls
    views = sum(n for op, n in calls.items() if op.split(".")[-1] in VIEW_OPS)
    custom = sum(n for op, n in calls.items() if op.startswith("depthformer."))
    return {
        "total": sum(calls.values()),
        "view_like": views,
        "custom_ops": custom,
        "kernel_launching_aten": sum(calls.values()) - views - custom,
        "by_op": dict(calls.most_common()),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layers", type=int, default=6)
    parser.add_argument("--out", type=Path, default=None, help="JSON path")
    args = parser.parse_args(argv)
    record = {
        "benchmark": "benchmarks/count_ops.py (operator calls of one fused forward, issue 6)",
        "commit": git_commit(),
        "torch": torch.__version__,
        "device": "cpu",
        "stack": {
            "layers": args.layers,
            "channels": 128,
            "heads": 8,
            "self_attention": "target",
            "backend": "triton",
            "autograd": True,
        },
        "counts": {
            name: count(dtype, args.layers)
            for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16))
        },
    }
    for name, c in record["counts"].items():
        print(f"{name}: {c['total']} calls ({c['kernel_launching_aten']} ATen calls that are not views, "
              f"{c['view_like']} views, {c['custom_ops']} custom ops)")  # fmt: skip
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=1) + "\n")
    return record


if __name__ == "__main__":
    main()

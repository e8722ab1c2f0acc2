"""Host time of the fused stack in eager mode, without a GPU (issue 6: the eager stack is host-bound).

On an H100 the eager fused stack took 24.7–26.5 ms forward+backward in bf16 against 14.6–17.0 ms
replayed as a CUDA graph (``attention_maxnreg_nvidia_h100.json``): eager, the host's Python and
dispatcher work per operator, not the GPU, sets the pace. This measures that work on the CPU:
the 6-layer ``EpipolarTransformer(self_attention="target")`` with ``backend="triton"``, forward and
backward, at a grid so small (2×4 pixels, C=32, 8 heads, D=16) that the dense parts cost almost
nothing, with the three Triton launches (tap table, forward, backward kernel) replaced by no-ops,
so their outputs are left unwritten. What is left is everything the host does per step but the
Triton launches themselves: autograd, the ATen calls of the dense parts, the custom ops'
wrappers. Only the time is meaningful, not the values. It also times the torch reference
at the same shape, for scale.

    python benchmarks/host_overhead.py [--layers 6] [--reps 30] [--code DIR --commit SHA] [--out host.json]

``--code DIR`` times the package of another checkout (e.g. ``git archive OLD | tar -x -C DIR``),
so two commits can be compared on one machine.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("TRITON_INTERPRET", "1")  # before Triton defines its kernels (CPU)

BENCH = Path(__file__).resolve().parent
SHAPE = {"batch": 1, "channels": 32, "heads": 8, "h": 2, "w": 4, "bins": 16}
STUBBED = ("epipolar_taps_kernel", "epipolar_attention_fwd_kernel", "epipolar_attention_bwd_kernel")


class _NoLaunch:
    """Stands in for a ``@triton.jit`` kernel: ``kernel[grid](...)`` does nothing."""

    def __getitem__(self, grid):
        return lambda *args, **kwargs: None


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _median_ms(step, reps: int, warmup: int = 5) -> dict:
    for _ in range(warmup):
        step()
    times = []
    for _ in range(reps):
        start = time.perf_counter()
        step()
        times.append(time.perf_counter() - start)
    times.sort()
    return {"median_ms": round(1e3 * times[len(times) // 2], 3), "min_ms": round(1e3 * times[0], 3)}


def measure(layers: int, reps: int) -> dict:
    """Median host ms of one forward+backward per (backend, storage dtype)."""
    import torch

    from depthformer import kernels

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    originals = {name: getattr(kernels.launch, name) for name in STUBBED}
    for name in STUBBED:
        setattr(kernels.launch, name, _NoLaunch())
    try:
        return _measure(layers, reps)
    finally:  # the kernels come back: a caller in the same process may launch them
        for name, kernel in originals.items():
            setattr(kernels.launch, name, kernel)
        torch.set_num_threads(threads)


def _measure(layers: int, reps: int) -> dict:
    import torch

    from depthformer.models.attention import EpipolarTransformer
    from depthformer.ops import EpipolarSource

    B, C, H, h, w, D = (SHAPE[k] for k in ("batch", "channels", "heads", "h", "w", "bins"))
    results = {}
    for dtype_name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        torch.manual_seed(0)
        model = EpipolarTransformer(C, H, layers=layers, self_attention="target").to(dtype)
        target = torch.randn(B, C, h, w, dtype=dtype, requires_grad=True)
        context = torch.randn(B, C, h, w, dtype=dtype, requires_grad=True)
        K = torch.tensor([[[4.0, 0.0, 2.0], [0.0, 4.0, 1.0], [0.0, 0.0, 1.0]]]).expand(B, 3, 3)
        T = torch.eye(4).repeat(B, 1, 1)
        T[:, 0, 3] = 0.3
        source = EpipolarSource(context, K, T, torch.linspace(1.0, 10.0, D).expand(B, D))
        for backend in ("triton", "torch"):

            def step(backend=backend):
                out = model(target, source, backend=backend)
                (out.tokens.float().sum() + out.attention.float().sum()).backward()

            results[f"{backend}_{dtype_name}"] = _median_ms(step, reps)
    return results


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--layers", type=int, default=6)
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--code", type=Path, default=BENCH.parent, help="checkout whose package is timed")
    parser.add_argument("--commit", default=None, help="commit to record (default: the checkout's, if a git one)")
    parser.add_argument("--out", type=Path, default=None, help="JSON record")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(args.code.resolve()))  # before the first depthformer import
    import torch

    import depthformer

    if Path(depthformer.__file__).resolve().parents[1] != args.code.resolve():
        raise SystemExit(f"host_overhead: depthformer was already imported from {depthformer.__file__}")
    from depthformer.training.checkpoint import git_commit
    from depthformer.viz.files import write_json

    record = {
        "benchmark": "benchmarks/host_overhead.py (eager host time of the fused stack, Triton launches stubbed)",
        "code": str(args.code),
        "commit": args.commit or git_commit(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu": _cpu_name(),
        "threads": 1,
        "shape": {**SHAPE, "layers": args.layers},
        "reps": args.reps,
        "forward_backward": measure(args.layers, args.reps),
    }
    for name, row in record["forward_backward"].items():
        print(f"{name:14s} {row['median_ms']:8.2f} ms (min {row['min_ms']:.2f})")
    if args.out is not None:
        write_json(args.out, record)
    return record


if __name__ == "__main__":
    main()

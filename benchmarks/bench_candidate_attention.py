"""The candidate self-attention alone: where the paper's configuration spends its training time.

On one H100 shared by 7 runs (issue 7, ``benchmarks/results/synthetic_h100/``) a training step
with ``self_attention="candidates"`` took ~3× as long as with ``"target"`` or ``"none"`` (208 vs
620 steps in 6.4 minutes at D = C = 64), and on an H200 the reference transformer's forward and
backward took 408 ms with it against 133 ms without (``reference_nvidia_h200.json``). This
script times one :class:`~depthformer.models.attention.CandidateSelfAttention` layer, forward
and backward, at the paper's matching grid (640×192 → 48×160 pixels), D = C = 128, 8 heads,
batch 1, for each

* ``chunk_size`` (pixels per checkpointed chunk; ``None``: one call, no recomputation),
* precision: ``fp32`` (TF32 off), ``tf32`` (TF32 matrix products) and ``bf16`` (autocast),
* scaled-dot-product-attention kernel: torch's own choice (``default``) or one forced with
  ``torch.nn.attention.sdpa_kernel`` (``efficient``, ``flash``, ``math``); a kernel that cannot
  run these inputs is recorded with torch's reason, not replaced by another,

with 0.3 % of the candidates invalid (near bins of border pixels, as with real geometry), so the key
mask is not trivial. Times are medians (``bench_reference.median_ms``), peak memory is
``max_memory_allocated`` above the inputs. Writes JSON (card, versions, commit) and prints a
table last.

    python benchmarks/bench_candidate_attention.py [--out FILE] [--commit SHA]
    python benchmarks/bench_candidate_attention.py --tiny --device cpu     # smoke run
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent
if str(BENCH) not in sys.path:  # run as a script: the shared measurement code sits beside this file
    sys.path.insert(0, str(BENCH))

import torch  # noqa: E402
from bench_reference import MIB, card_slug, environment, measure  # noqa: E402

from depthformer.models.attention import CandidateSelfAttention  # noqa: E402

PRECISIONS = ("fp32", "tf32", "bf16")
KERNELS = ("default", "efficient", "flash", "math")
CHUNKS = (1024, 4096, None)


def inputs(B: int, P: int, D: int, C: int, device: torch.device, seed: int = 0):
    """(B, P, D, C) candidates (requires grad), (B, P, D) validity with ~1 % invalid (whole
    near-depth runs of the first and last pixels of every row of 160), and a fixed cotangent."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(B, P, D, C, generator=g).to(device).requires_grad_()
    valid = torch.ones(B, P, D, dtype=torch.bool)
    border = torch.arange(P) % 160 < 2
    valid[:, border, : max(1, D // 4)] = False
    cotangent = torch.randn(B, P, D, C, generator=g).to(device)
    return x, valid.to(device), cotangent


def _kernel_context(kernel: str):
    if kernel == "default":
        return contextlib.nullcontext()
    from torch.nn.attention import SDPBackend, sdpa_kernel

    backend = {"efficient": SDPBackend.EFFICIENT_ATTENTION, "flash": SDPBackend.FLASH_ATTENTION,
               "math": SDPBackend.MATH}[kernel]  # fmt: skip
    return sdpa_kernel([backend])


def _precision_context(precision: str, device: torch.device):
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


@contextlib.contextmanager
def _tf32(enabled: bool):
    """TF32 matrix products on or off for the block, restoring the process's settings after."""
    saved = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = enabled
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = saved


def bench_one(layer, x, valid, cotangent, precision, kernel, device, reps, warmup) -> dict:
    with _tf32(precision == "tf32"):
        return _bench_one(layer, x, valid, cotangent, precision, kernel, device, reps, warmup)


def _bench_one(layer, x, valid, cotangent, precision, kernel, device, reps, warmup) -> dict:
    """Forward+backward and forward-only of ``layer``; an unsupported kernel gives its reason."""

    def forward():
        with _kernel_context(kernel), _precision_context(precision, device):
            return layer(x, valid)

    def forward_backward():
        out = forward()
        with _kernel_context(kernel):  # the checkpointed chunks recompute their forward here
            out.float().backward(cotangent)

    try:
        forward_backward()  # raises here if the forced kernel cannot run these inputs
    except torch.OutOfMemoryError:
        return {"error": "out of memory"}
    except RuntimeError as error:
        return {"error": str(error).splitlines()[0][:300]}
    params = [x, *layer.parameters()]
    return {"forward_backward": measure(forward_backward, device, reps, warmup, params),
            "forward": measure(forward, device, reps, warmup)}  # fmt: skip


def run(args: argparse.Namespace) -> dict:
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    B, P, D, C, H = (1, 48 * 160, 128, 128, 8) if not args.tiny else (1, 2 * 160, 8, 16, 2)
    x, valid, cotangent = inputs(B, P, D, C, device)
    results = []
    kernels = KERNELS if device.type == "cuda" else ("default", "math")
    for chunk in CHUNKS:
        torch.manual_seed(0)
        layer = CandidateSelfAttention(C, H, chunk_size=chunk).to(device)
        for precision in PRECISIONS if device.type == "cuda" else ("fp32",):
            for kernel in kernels:
                entry = {"chunk_size": chunk, "precision": precision, "kernel": kernel}
                entry.update(
                    bench_one(layer, x, valid, cotangent, precision, kernel, device, args.reps, args.warmup)
                )
                results.append(entry)
                print(_row(entry), flush=True)
    return {
        "benchmark": "bench_candidate_attention",
        **environment(device, args.commit),
        "shape": {
            "B": B,
            "P": P,
            "D": D,
            "C": C,
            "heads": H,
            "invalid_fraction": round(1 - float(valid.float().mean()), 4),
        },
        "results": results,
    }


def _row(entry: dict) -> str:
    head = f"chunk={entry['chunk_size']!s:5s} {entry['precision']:5s} {entry['kernel']:9s}"
    if "error" in entry:
        return f"{head} cannot run: {entry['error'][:90]}"
    cells = []
    for key in ("forward", "forward_backward"):
        m = entry[key]
        cells.append(f"{key} {m['median_ms']:.2f} ms" if "median_ms" in m else f"{key} {m.get('error')}")
    peak = entry["forward_backward"].get("peak_bytes")
    return f"{head} " + ", ".join(cells) + ("" if peak is None else f", peak {peak / MIB:.0f} MiB")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--device", default=None, help="torch device (default: cuda if available)")
    parser.add_argument("--tiny", action="store_true", help="a seconds-long smoke run (any device)")
    parser.add_argument("--reps", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None,
                        help="JSON path (default: benchmarks/results/candidate_attention_<card>.json)")  # fmt: skip
    parser.add_argument("--commit", default=None, help="commit to record when the checkout has no .git")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    record = run(args)
    out = (
        args.out
        or BENCH
        / "results"
        / f"candidate_attention_{card_slug(record['card'])}{'_tiny' if args.tiny else ''}.json"
    )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=1))
    print(f"\n{record['card']}, shape {record['shape']}; record: {out}")
    for entry in record["results"]:
        print(_row(entry))
    return record


if __name__ == "__main__":
    main()

"""Launch-configuration probe of the fused attention kernels and the 6-layer stack (issue 6).

A quick measurement written for a short GPU lease; ``bench_attention.py`` is the full benchmark.
At the headline shape (640×192 → 48×160 grid, D = 128, C = 128, 8 heads, batch 1) it times:

* each custom op alone for (bins per tile, warps) ∈ {16, 32, 64} × {4, 8} and fp32 / bf16
  storage: ``fwd``, ``bwd`` (context gradient with the atomic scatter), ``bwd_nodx`` (no context
  gradient: the difference is the dX computation plus the scatter) and ``bwd_dattn`` (the
  last layer's backward with the attention's own gradient); ``merge = 1``
  rows use the merged scatter (``launch.OVERRIDES["merge_taps"]``);
* ptxas registers / spills of every compiled variant;
* the 6-layer ``self_attention="target"`` stack forward and forward+backward with the reference
  (fp32, TF32 off) and the fused path (fp32, bf16), with peak memory above the inputs and the
  fused path's relative error against the fp32 reference.

Times are ``triton.testing.do_bench`` medians (ms). Writes ``$OUT/probe.json`` (or
``/tmp/probe.json``) with the card, versions and commit (``--commit SHA`` without ``.git``).
``benchmarks/results/kernel_probe_nvidia_h200.json`` is this script's output on an H200 at
commit 91ec733 (kernels of that commit: 32-bin tiles and 8 warps by default,
``torch.linalg.inv`` per layer), from a version that recorded only the card and torch: the
commit and the image's Triton/CUDA versions were added around it by hand.

    PYTHONPATH=$PWD python benchmarks/kernel_probe.py [--commit SHA]
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parent
for path in (str(BENCH.parent), str(BENCH)):
    if path not in sys.path:
        sys.path.insert(0, path)

import torch
from bench_reference import FULL, environment, transformer_inputs
from depthformer.kernels import launch
from depthformer.kernels.attention_bwd import epipolar_attention_bwd_kernel
from depthformer.kernels.attention_fwd import epipolar_attention_fwd_kernel
from triton.testing import do_bench

from depthformer.models.attention import EpipolarTransformer
from depthformer.ops import EpipolarSource
from depthformer.ops import triton_backend as tb

B, C, H, D = 1, 128, 8, 128
CONFIGS = [(bd, nw, 0) for bd in (16, 32, 64) for nw in (4, 8)] + [(16, 4, 1), (32, 8, 1), (32, 4, 1)]


def registers(kernel) -> list[tuple[int, int]]:
    """(registers, spills) of every compiled variant of a Triton kernel."""
    return [
        (getattr(ck, "n_regs", None), getattr(ck, "n_spills", None))
        for entry in getattr(kernel, "device_caches", {}).values()
        for ck in entry[0].values()
    ]


def ops(dev: torch.device) -> list[dict]:
    rows = []
    for dname, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        _, source, _ = transformer_inputs(FULL, dev, 1)
        ctx = source.context.detach().to(dtype)
        P = ctx.shape[2] * ctx.shape[3]
        g = torch.Generator(device=dev).manual_seed(2)
        q = torch.randn(B, P, C, device=dev, generator=g)
        w_blocks = tb.key_blocks(torch.randn(C, C, device=dev, generator=g) * C**-0.5, H)
        c = torch.randn(B, P, H, device=dev, generator=g)
        geometry = tb.geometry_rows(source.K, source.T_ctx_tgt)
        args = (tb.channels_last_context(ctx), geometry, source.depth_bins, q, w_blocks, c, 1e-5)
        s, attn, _, lse, alpha = tb.source_attention_fwd(*args)
        ds, dattn = torch.randn_like(s), torch.randn_like(attn)

        def bwd(dattn_in, need_dx):
            return tb.source_attention_bwd(*args[:6], s, lse, alpha, ds, dattn_in, None, 1e-5, need_dx)

        for bd, nw, merge in CONFIGS:
            launch.OVERRIDES.clear()
            launch.OVERRIDES.update(
                block_d_fwd=bd, block_d_bwd=bd, num_warps_fwd=nw, num_warps_bwd=nw, merge_taps=merge
            )
            row = {"dtype": dname, "block_d": bd, "warps": nw, "merge": merge}
            try:
                if not merge:
                    row["fwd_ms"] = do_bench(lambda: tb.source_attention_fwd(*args), warmup=5, rep=50)
                row["bwd_ms"] = do_bench(lambda: bwd(None, True), warmup=5, rep=50)
                if not merge:
                    row["bwd_nodx_ms"] = do_bench(lambda: bwd(None, False), warmup=5, rep=50)
                    row["bwd_dattn_ms"] = do_bench(lambda: bwd(dattn, True), warmup=5, rep=50)
            except Exception as error:  # noqa: BLE001 -- recorded, the sweep goes on
                row["error"] = f"{type(error).__name__}: {str(error)[:300]}"
            rows.append(row)
            print(row, flush=True)
    launch.OVERRIDES.clear()
    return rows


def stack(dev: torch.device) -> dict:
    """6-layer target stack: reference fp32 vs fused fp32 / bf16."""
    results, reference = {}, None
    for backend, dname, dtype in (("torch", "fp32", torch.float32), ("triton", "fp32", torch.float32),
                                  ("triton", "bf16", torch.bfloat16)):  # fmt: skip
        key = f"{backend}_{dname}"
        try:
            torch.manual_seed(0)
            model = EpipolarTransformer(C, layers=6, heads=H, self_attention="target", backend=backend)
            model = model.to(dev).to(dtype)
            tgt, src, cot = transformer_inputs(FULL, dev, 1)
            tgt = tgt.detach().to(dtype).requires_grad_()
            ctxf = src.context.detach().to(dtype).requires_grad_()
            src = EpipolarSource(ctxf, src.K, src.T_ctx_tgt, src.depth_bins)
            leaves = [tgt, ctxf, *model.parameters()]

            def fwd():
                return model(tgt, src)

            def fwd_bwd():
                torch.autograd.backward(fwd().attention, cot.to(dtype))

            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            base = torch.cuda.memory_allocated()
            fwd_bwd()
            torch.cuda.synchronize()
            peak = torch.cuda.max_memory_allocated() - base
            t_fb = do_bench(fwd_bwd, warmup=3, rep=100, grad_to_none=leaves)
            for leaf in leaves:
                leaf.grad = None
            fwd_bwd()
            grads = [tgt.grad.float(), ctxf.grad.float()]
            att = fwd().attention.float().detach()
            t_f = do_bench(fwd, warmup=3, rep=100)
            results[key] = {"fwd_bwd_ms": t_fb, "fwd_ms": t_f, "peak_mib": peak / 2**20}
            if backend == "torch":
                reference = (att, grads)
            else:
                ra, rg = reference
                results[key]["rel_err_vs_torch_fp32"] = {
                    "attn": float((att - ra).abs().max() / ra.abs().max()),
                    "d_t": float((grads[0] - rg[0]).abs().max() / rg[0].abs().max()),
                    "d_ctx": float((grads[1] - rg[1]).abs().max() / rg[1].abs().max()),
                }
        except Exception as error:  # noqa: BLE001 -- recorded, the others still run
            results[key] = {"error": f"{type(error).__name__}: {str(error)[:500]}"}
        print(backend, dname, results[key], flush=True)
    return results


def main() -> None:
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    dev = torch.device("cuda")
    commit = sys.argv[sys.argv.index("--commit") + 1] if "--commit" in sys.argv else None
    out = {**environment(dev, commit), "ops": ops(dev)}
    out["regs_fwd"] = registers(epipolar_attention_fwd_kernel)
    out["regs_bwd"] = registers(epipolar_attention_bwd_kernel)
    out["stack"] = stack(dev)
    Path(os.environ.get("OUT", "/tmp"), "probe.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()

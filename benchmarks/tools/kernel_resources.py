"""Registers, spills, shared memory and instruction mix of the fused kernels, without a GPU.

Compiles the forward and backward kernels of :mod:`depthformer.kernels` ahead of time for a
chosen NVIDIA architecture (``sm_90a``: H100 / H200) with the installed Triton and its bundled
``cuobjdump``, exactly as :mod:`depthformer.kernels.launch` would launch them at a given shape
(tile sizes from :func:`~depthformer.kernels.launch.launch_config`, overridable like
``--launch-sweep`` in ``bench_attention.py``), and reads from each cubin:

* ``regs``: registers per thread (255 is the hardware cap); ``stack``: bytes of local memory
  per thread (register spills), with the SASS local loads / stores (``LDL`` / ``STL``);
* ``shared``: dynamic shared memory per program (Triton's layout conversions and dot operands);
* the SASS counts of tensor-core products (``HMMA`` / ``HGMMA``), global loads (``LDG``, with
  their widths), global reductions / atomics (``RED`` / ``ATOM``, with their widths: ``F32x4`` is
  the 16-byte vector reduction);
* ``loop_instructions``: the SASS instructions inside each loop (the span of every backward
  branch, in address order): the bin loops, whose body is one tile's work, so the count per
  tile that the instruction-issue limit sees;
* ``programs_per_sm``: how many programs an SM holds at once, the minimum of the register
  file (64 K 32-bit registers, allocated per warp in units of 256), shared memory (228 KiB, 1 KiB
  reserved per program), 32 programs and 64 warps; ``occupancy`` = resident warps / 64.

These are static facts of the compiled code, not timings: the timings are ``bench_attention.py``'s.
The numbers depend on the Triton version (record it; the GPU image has 3.6).

    python -m benchmarks.tools.kernel_resources [--arch 90] [--D 128 --C 128 --heads 8] [--sweep]
        [--out benchmarks/results/kernel_resources_sm90.json] [--commit SHA]

Runs on the CPU (do not set ``TRITON_INTERPRET``: the interpreter has no compiler); a sweep of
twenty variants takes about a minute.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import platform
import re
import subprocess
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import triton
from depthformer.kernels import launch
from depthformer.kernels.attention_bwd import SCATTER_FIXED, SCATTER_FLOAT, epipolar_attention_bwd_kernel
from depthformer.kernels.attention_fwd import epipolar_attention_fwd_kernel
from triton.backends.compiler import GPUTarget
from triton.compiler import ASTSource
from triton.compiler.errors import CompilationError
from triton.errors import TritonError

REPO = Path(__file__).resolve().parents[2]

# Per-SM limits of compute capability 9.0 (CUDA programming guide, "Technical Specifications").
REGISTERS_PER_SM = 65536
REGISTER_UNIT = 256  # registers are allocated per warp in units of 256
SHARED_PER_SM = 228 * 1024
SHARED_RESERVED = 1024  # per program
MAX_PROGRAMS_PER_SM = 32
MAX_WARPS_PER_SM = 64

# Kernel arguments that are pointers: element type by storage dtype ("s" = storage, else fixed).
# geo_ptr, bins_ptr and the floats min_depth … v_hi are the arguments of the kernels before the
# tap table (commit 71f10b2 and earlier), so this script can compile those from an old checkout
# put first on PYTHONPATH (with this checkout's absolute path after it).
_POINTERS = {
    "ctx_ptr": "s", "corner_ptr": "i32", "weights_ptr": "fp32", "geo_ptr": "fp32", "bins_ptr": "fp32",
    "x_ptr": "s", "valid_ptr": "u8",
    "qt_ptr": "fp32", "c_ptr": "fp32", "s_ptr": "fp32", "lse_ptr": "fp32", "attn_ptr": "s", "logits_ptr": "s",
    "ds_ptr": "fp32", "dattn_ptr": "s", "dlogits_ptr": "s", "dctx_ptr": "fp32", "dx_ptr": "s",
    "alpha_ptr": "fp32", "adot_ptr": "fp32",  # the per-head attention and Σα·dattn
    "dqt_ptr": "fp32", "dc_ptr": "fp32", "dmax_ptr": "fp32", "scale_ptr": "fp32",
}  # fmt: skip
_FLOATS = {"eps", "min_depth", "lo", "u_hi", "v_hi"}
_SASS = re.compile(r"\b(HGMMA|HMMA|LDGSTS|LDG|REDG|RED|ATOMG|ATOM|LDL|STL|LDS|STS)(\.[A-Z0-9_x.]+)?")
# One SASS instruction line of cuobjdump: /*address*/ [predicate] OPCODE ...
_SASS_LINE = re.compile(r"^\s*/\*([0-9a-f]{4,})\*/\s+(?:@!?U?P[T0-9]+\s+)?([A-Z][A-Z0-9_.]*)(.*)$")
_TARGET = re.compile(r"0x([0-9a-f]+)")


def loop_instructions(sass: str) -> list[int]:
    """Instruction count of every loop of a SASS listing: for each backward branch ``BRA`` to
    an earlier address, the instructions from its target to itself, in address order."""
    listing = [(int(m.group(1), 16), m.group(2), m.group(3)) for m in map(_SASS_LINE.match, sass.splitlines()) if m]
    addresses = [a for a, _, _ in listing]
    spans = []
    for address, opcode, rest in listing:
        target = _TARGET.search(rest) if opcode.startswith("BRA") else None
        if target and int(target.group(1), 16) < address:
            spans.append((int(target.group(1), 16), address))
    return [sum(lo <= a <= hi for a in addresses) for lo, hi in sorted(spans)]


@dataclass(frozen=True)
class Variant:
    """One compiled kernel: which kernel, storage dtype, and the launch overrides on top of defaults."""

    # "fwd" (with the attention output: a stack's last layer), "fwd_no_attn" (without: the other
    # layers), "bwd" (source, context gradient) or "bwd_dattn" (also the attention's gradient)
    kernel: str
    dtype: str  # "float32" or "bfloat16"
    overrides: tuple[tuple[str, int], ...] = ()


def _config(variant: Variant, D: int, C: int, heads: int) -> launch.LaunchConfig:
    import torch

    saved = dict(launch.OVERRIDES)
    launch.OVERRIDES.clear()
    launch.OVERRIDES.update(dict(variant.overrides))
    try:
        kernel = "fwd" if variant.kernel == "fwd_no_attn" else variant.kernel
        return launch.launch_config(kernel, D, C, heads, getattr(torch, variant.dtype))
    finally:
        launch.OVERRIDES.clear()
        launch.OVERRIDES.update(saved)


def _source(variant: Variant, cfg: launch.LaunchConfig, shape: dict[str, int]) -> ASTSource:
    """The kernel as the launcher would specialise it for a source layer at ``shape``."""
    forward = variant.kernel in ("fwd", "fwd_no_attn")
    fn = epipolar_attention_fwd_kernel if forward else epipolar_attention_bwd_kernel
    storage = {"float32": "fp32", "bfloat16": "bf16"}[variant.dtype]
    constexprs: dict[str, Any] = {
        "SOURCE": True, "HEADS": shape["heads"], "BLOCK_D": cfg.block_d, "BLOCK_C": cfg.block_c,
        "BLOCK_H": cfg.block_h, "PRECISION": cfg.precision, "PIXELS": cfg.pixels,
    }  # fmt: skip
    if "PREFETCH" in fn.arg_names:  # the kernels since the tap table
        constexprs["PREFETCH"] = cfg.prefetch_taps
    if forward:
        constexprs["NUM_DBLK"] = cfg.num_dblk
        if "NEED_ATTN" in fn.arg_names:  # since the forward can leave out its attention output
            constexprs["NEED_ATTN"] = variant.kernel == "fwd"
    else:
        constexprs.update(
            HAS_DATTN=variant.kernel == "bwd_dattn", HAS_DLOGITS=False, NEED_DX=True,
            MERGE_TAPS=cfg.merge_taps, FUSE_DOTS=cfg.fuse_dots,
            SCATTER=SCATTER_FIXED if dict(variant.overrides).get("deterministic") else SCATTER_FLOAT,
        )  # fmt: skip
    values = {"BP": shape["P"], "P": shape["P"], "D": shape["D"], "C": shape["C"], "H_img": shape["h"], "W_img": shape["w"]}
    signature: dict[str, str] = {}
    attrs: dict[tuple[int, ...], list[list[Any]]] = {}
    for index, name in enumerate(fn.arg_names):
        if name in constexprs:
            signature[name] = "constexpr"
        elif name in _POINTERS:
            kind = _POINTERS[name]
            if name == "dctx_ptr" and constexprs.get("SCATTER") == SCATTER_FIXED:
                kind = "i64"  # the deterministic mode's fixed-point buffer
            signature[name] = "*" + (storage if kind == "s" else kind)
            attrs[(index,)] = [["tt.divisibility", 16]]  # torch allocations are 16-byte aligned
        elif name in _FLOATS:
            signature[name] = "fp32"
        else:  # integers: the JIT specialises those divisible by 16 (the volume strides are 0 here)
            signature[name] = "i32"
            if values.get(name, 0) % 16 == 0 and values.get(name, 0) > 0:
                attrs[(index,)] = [["tt.divisibility", 16]]
    return ASTSource(fn, signature, constexprs, attrs)


def cuobjdump_path() -> Path:
    """Where the installed Triton keeps its bundled ``cuobjdump`` (it may be missing)."""
    return Path(triton.__file__).parent / "backends" / "nvidia" / "bin" / "cuobjdump"


def _cuobjdump() -> str:
    tool = cuobjdump_path()
    if not tool.exists():
        raise FileNotFoundError(f"{tool}: this Triton has no bundled cuobjdump (NVIDIA backend missing?)")
    return str(tool)


def cubin_facts(cubin: bytes, workdir: Path) -> dict[str, Any]:
    """Registers, spill stack and SASS instruction counts of one cubin (via ``cuobjdump``)."""
    path = workdir / "kernel.cubin"
    path.write_bytes(cubin)
    tool = _cuobjdump()
    usage = subprocess.run(
        [tool, "--dump-resource-usage", str(path)], capture_output=True, text=True, check=True
    )
    regs = re.search(r"REG:(\d+)", usage.stdout)
    stack = re.search(r"STACK:(\d+)", usage.stdout)
    sass = subprocess.run([tool, "-sass", str(path)], capture_output=True, text=True, check=True).stdout
    counts = collections.Counter(m.group(1) + (m.group(2) or "") for m in _SASS.finditer(sass))
    return {
        "regs": int(regs.group(1)) if regs else None,
        "stack": int(stack.group(1)) if stack else None,
        "loop_instructions": loop_instructions(sass),
        "sass": dict(sorted(counts.items())),
    }


def programs_per_sm(regs: int, shared: int, num_warps: int) -> dict[str, int]:
    """Resident programs per SM by each limit (compute capability 9.0) and the binding one."""
    per_warp = math.ceil(regs * 32 / REGISTER_UNIT) * REGISTER_UNIT
    limits = {
        "registers": REGISTERS_PER_SM // (per_warp * num_warps),
        "shared": SHARED_PER_SM // (shared + SHARED_RESERVED),
        "programs": MAX_PROGRAMS_PER_SM,
        "warps": MAX_WARPS_PER_SM // num_warps,
    }
    limits["resident"] = min(limits.values())
    return limits


def inspect_variant(
    variant: Variant, cfg: launch.LaunchConfig, shape: dict[str, int], arch: int, workdir: Path
) -> dict[str, Any]:
    """Compile one variant with its launch config ``cfg`` and return its static resource facts."""
    compiled = triton.compile(
        _source(variant, cfg, shape), target=GPUTarget("cuda", arch, 32),
        options=launch.launch_options(cfg),
    )  # fmt: skip
    facts = cubin_facts(compiled.asm["cubin"], workdir)
    shared = int(compiled.metadata.shared)
    occupancy = programs_per_sm(facts["regs"], shared, cfg.num_warps)
    return {
        "kernel": variant.kernel, "dtype": variant.dtype, "overrides": dict(variant.overrides),
        "config": asdict(cfg), "shared": shared, **facts, "programs_per_sm": occupancy,
        "occupancy": occupancy["resident"] * cfg.num_warps / MAX_WARPS_PER_SM,
    }  # fmt: skip


def variants(sweep: bool) -> list[Variant]:
    """The defaults of each kernel and dtype; with ``sweep`` also the launch options of ``--launch-sweep``
    (``main`` skips a variant whose launch config equals an earlier one's, e.g. a default tile)."""
    out = [Variant(k, dt) for dt in ("bfloat16", "float32") for k in ("fwd", "fwd_no_attn", "bwd", "bwd_dattn")]
    if not sweep:
        return out
    for dt in ("bfloat16", "float32"):
        out += [Variant("fwd", dt, (("block_d_fwd", bd),)) for bd in (16, 32, 64, 128)]
        out += [Variant("fwd", dt, (("num_warps_fwd", 8),))]
        out += [Variant("fwd", dt, (("pixels_fwd", 2),)), Variant("bwd", dt, (("pixels_bwd", 2),))]
        out += [Variant("bwd", dt, (("deterministic", 1),))]
        out += [Variant("bwd", dt, (("block_d_bwd", bd),)) for bd in (16, 32, 64)]
        out += [Variant("bwd", dt, (("num_warps_bwd", 8),))]
        out += [Variant("bwd", dt, (("block_d_bwd", 64), ("num_warps_bwd", 8)))]
        out += [Variant("bwd", dt, (("fuse_dots", 1),)), Variant("bwd", dt, (("merge_taps", 1),))]
        out += [Variant("fwd", dt, (("prefetch_taps_fwd", 1),)), Variant("bwd", dt, (("prefetch_taps_bwd", 1),))]
        out += [Variant("fwd", dt, (("block_d_fwd", 32), ("prefetch_taps_fwd", 1)))]
        for cap in (168, 128):  # 3 and 4 programs of 4 warps per SM
            out += [Variant("fwd", dt, (("maxnreg_fwd", cap),)), Variant("bwd", dt, (("maxnreg_bwd", cap),))]
            out += [Variant("bwd_dattn", dt, (("maxnreg_bwd", cap),))]
    return out


def format_table(rows: list[dict[str, Any]]) -> str:
    """One line per variant: regs, spill stack, shared, resident programs and the SASS counts that matter."""
    header = (
        f"{'kernel':9} {'dtype':8} {'overrides':34} {'tile':>4} {'warps':>5} {'regs':>4} {'stack':>5} "
        f"{'shared':>6} {'prog/SM':>7} {'occ':>5} {'loops':>11}  sass"
    )
    lines = [header]
    for r in rows:
        if "error" in r:
            lines.append(
                f"{r['kernel']:9} {r['dtype']:8} {json.dumps(r['overrides']):34} error: {r['error']}"
            )
            continue
        keep = {
            k: v
            for k, v in r["sass"].items()
            if k.split(".")[0] in ("HMMA", "HGMMA", "REDG", "ATOMG", "LDL", "STL")
        }
        cfg = r["config"]
        lines.append(
            f"{r['kernel']:9} {r['dtype']:8} {json.dumps(r['overrides']):34} {cfg['block_d']:>4} {cfg['num_warps']:>5} "
            f"{r['regs']:>4} {r['stack']:>5} {r['shared']:>6} {r['programs_per_sm']['resident']:>7} "
            f"{r['occupancy']:>5.3f} {'+'.join(map(str, r['loop_instructions'])):>11}  " + " ".join(f"{k}={v}" for k, v in keep.items())
        )  # fmt: skip
    return "\n".join(lines)


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True, cwd=REPO).stdout.strip()  # fmt: skip
    except (OSError, subprocess.CalledProcessError):
        return None


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--arch", type=int, default=90, help="compute capability × 10 (90: H100 / H200)")
    parser.add_argument("--D", type=int, default=128, help="depth bins")
    parser.add_argument("--C", type=int, default=128, help="channels")
    parser.add_argument("--heads", type=int, default=8)
    parser.add_argument(
        "--grid", type=int, nargs=2, default=(48, 160), metavar=("h", "w"), help="target grid"
    )
    parser.add_argument("--sweep", action="store_true", help="also the launch options of --launch-sweep")
    parser.add_argument("--only", nargs="*", default=None, help="kernels to keep: fwd bwd bwd_dattn")
    parser.add_argument("--dtypes", nargs="*", default=None, help="storage dtypes to keep: bfloat16 float32")
    parser.add_argument("--out", type=Path, default=None, help="JSON record")
    parser.add_argument("--commit", default=None, help="commit SHA to record when the checkout has no .git")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if os.environ.get("TRITON_INTERPRET") == "1":
        raise SystemExit("kernel_resources.py: unset TRITON_INTERPRET (the interpreter compiles nothing)")
    h, w = args.grid
    shape = {"D": args.D, "C": args.C, "heads": args.heads, "h": h, "w": w, "P": h * w}
    workdir = Path(os.environ.get("TMPDIR", "/tmp")) / f"kernel_resources_{os.getpid()}"
    workdir.mkdir(parents=True, exist_ok=True)
    rows = []
    seen: set[tuple[str, str, launch.LaunchConfig, int]] = set()
    for variant in variants(args.sweep):
        if (args.only and variant.kernel not in args.only) or (
            args.dtypes and variant.dtype not in args.dtypes
        ):
            continue
        cfg = _config(variant, shape["D"], shape["C"], shape["heads"])
        key = (variant.kernel, variant.dtype, cfg, int(dict(variant.overrides).get("deterministic", 0)))
        if key in seen:  # the deterministic mode is no launch config, so it is part of the key
            continue
        seen.add(key)
        try:
            rows.append(inspect_variant(variant, cfg, shape, args.arch, workdir))
        except (CompilationError, TritonError, subprocess.CalledProcessError) as error:  # a result too
            rows.append({"kernel": variant.kernel, "dtype": variant.dtype, "overrides": dict(variant.overrides),
                         "error": f"{type(error).__name__}: {str(error).splitlines()[0][:200]}"})  # fmt: skip
        print(format_table(rows[-1:]).splitlines()[-1], flush=True)
    record = {
        "benchmark": "kernel_resources", "arch": f"sm_{args.arch}", "shape": shape,
        "versions": {"triton": triton.__version__, "python": platform.python_version()},
        "commit": args.commit or _git_commit(), "limits": {
            "registers_per_sm": REGISTERS_PER_SM, "shared_per_sm": SHARED_PER_SM,
            "max_programs_per_sm": MAX_PROGRAMS_PER_SM, "max_warps_per_sm": MAX_WARPS_PER_SM,
        }, "variants": rows,
    }  # fmt: skip
    print(format_table(rows))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(record, indent=2) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""GPU acceptance check of the Triton backend: parity with the reference and opcheck.

On a CUDA machine, runs

* **parity**: ``backend="triton"`` against the reference (``backend="torch"``, fp32, TF32 off)
  for every case of :data:`depthformer.testing.CASES`: the full default shape (B=1, C=128, 8 heads,
  D=128, 48×160), batch > 1 with a different pose per sample, out-of-view and behind-camera
  candidates, a sample whose candidates are all invalid (its valid fraction in the reference is
  checked to be exactly 0 before its tokens are checked to pass through exactly), non-power-of-
  two C and D, non-contiguous inputs, a ``CandidateVolume``; forward and every gradient (t,
  context or volume, all twelve parameters), fp32 and bf16. The bf16 reference is the fp32
  reference on the same bf16-rounded inputs, so the error is the backend's own. Relative error
  = ``max |triton − reference| / max |reference|`` per tensor; tolerances ``depthformer.testing.TOL``;
* **opcheck**: ``torch.library.opcheck`` on the four custom ops at the smallest case, one
  ``test_utils`` entry at a time (timed): ``test_schema``, ``test_autograd_registration``,
  ``test_faketensor``; ``test_aot_dispatch_dynamic`` (slow: AOTAutograd tracing with dynamic
  shapes) only with ``--opcheck-aot``;
* **memory**: peak ``max_memory_allocated`` of one layer's forward+backward at the default
  shape against the size of one (B, P, D, C) fp32 volume.

Prints a progress line with timings per case and rewrites ``gpu_check_attention.json``
atomically after every case, so a run cut short keeps what it finished (``"complete": false``
until the end). Exit status 1 when a check fails::

    OUT=out python -m benchmarks.tools.gpu_check_attention [--skip-opcheck] [--opcheck-aot] [--cases default volume]
        [--dot-precision ieee]

``--dot-precision`` forces the kernels' ``tl.dot`` input precision for every storage dtype
(``kernels.launch.OVERRIDES["precision"]``; by default ``ieee`` for fp32 and ``tf32`` for bf16):
``ieee`` with bf16 storage tells whether a bf16 miss comes from the TF32 products or from the
bf16 storage itself.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
import traceback
from pathlib import Path

import torch

from depthformer.testing import (
    CASES,
    CASES_BY_NAME,
    OPCHECK_CASE,
    OPCHECK_SLOW_UTILS,
    OPCHECK_UTILS,
    TOL,
    make_inputs,
    opcheck_inputs,
    over_limits,
    run_layer,
)
from depthformer.testing import parity as parity_case

DEVICE = "cuda"
MAIN_ERRORS = ("t_out", "attn", "logits", "d_t", "d_features")


class Record:
    """The JSON record, rewritten atomically (temporary file + rename) after every step."""

    def __init__(self, path: Path, data: dict) -> None:
        self.path, self.data, self.start = path, data, time.perf_counter()
        path.parent.mkdir(parents=True, exist_ok=True)

    def elapsed(self) -> float:
        return time.perf_counter() - self.start

    def save(self) -> None:
        self.data["elapsed_seconds"] = round(self.elapsed(), 1)
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text(json.dumps(self.data, indent=2) + "\n")
        os.replace(tmp, self.path)


def _status(ok: bool) -> str:
    return "ok" if ok else "FAIL"


def parity_section(record: Record, cases, fused_tf32: bool = False) -> bool:
    ok = True
    for case in cases:
        for dtype_name in ("fp32", "bf16"):
            print(f"[..] parity {case.name:<24} {dtype_name} (t={record.elapsed():.0f}s)", flush=True)
            start = time.perf_counter()
            try:
                result = parity_case(case, dtype_name, DEVICE, reference_in_dtype=True, fused_tf32=fused_tf32)
            except Exception as error:  # noqa: BLE001 -- a failing case is reported, the rest still run
                traceback.print_exc()
                result = {"case": case.as_dict(), "dtype": dtype_name, "ok": False, "error": repr(error)}
            result["seconds"] = round(time.perf_counter() - start, 2)
            # A known bf16 miss (KNOWN_BF16_MISSES) below the bf16 reference's own error: recorded,
            # reported as a miss, not a failure.
            result["known_miss"] = not result["ok"] and "max_rel_err" in result and not over_limits(result)
            ok &= result["ok"] or result["known_miss"]
            record.data["parity"].append(result)
            record.save()
            errs = result.get("max_rel_err", {})
            main = " ".join(f"{k}={v:.1e}" for k, v in errs.items() if k in MAIN_ERRORS)
            worst = f"worst {result['worst']}={errs[result['worst']]:.2e}" if errs else result.get("error")
            extra = ""
            if "all_invalid_sample" in result.get("stats", {}):
                checks = result["stats"]["all_invalid_sample"]
                extra = (
                    f"  all-invalid sample {checks['index']}: reference valid fraction "
                    f"{checks['reference_valid_fraction']}, exact {checks.get('t_out_equals_t')}"
                )
            print(
                f"[{'miss' if result['known_miss'] else _status(result['ok'])}] parity {case.name:<24} {dtype_name}: {worst}  {main}{extra}"
                f"  ({result['seconds']:.1f}s, fused incl. compile {result.get('fused_seconds_incl_compile', '-')}s)",
                flush=True,
            )
    return ok


def opcheck_section(record: Record, utils: tuple[str, ...]) -> bool:
    skipped = [u for u in OPCHECK_SLOW_UTILS if u not in utils]
    record.data["opcheck"] = {"case": OPCHECK_CASE.as_dict(), "test_utils": list(utils), "skipped_test_utils": skipped, "ops": {}}  # fmt: skip
    if skipped:
        print(f"opcheck: skipping {', '.join(skipped)} (slow; pass --opcheck-aot to run it)", flush=True)
    start = time.perf_counter()
    try:
        checks = opcheck_inputs(DEVICE)
    except Exception as error:  # noqa: BLE001
        traceback.print_exc()
        record.data["opcheck"]["error"] = repr(error)
        record.save()
        print(f"[FAIL] opcheck inputs: {error!r}", flush=True)
        return False
    torch.cuda.synchronize()
    record.data["opcheck"]["inputs_seconds"] = round(time.perf_counter() - start, 2)
    ok = True
    for name, (op, args) in checks.items():
        results = record.data["opcheck"]["ops"].setdefault(name, {})
        for util in utils:
            print(f"[..] opcheck {name} {util} (t={record.elapsed():.0f}s)", flush=True)
            start = time.perf_counter()
            try:
                torch.library.opcheck(op, args, test_utils=(util,))
                status = "passed"
            except Exception as error:  # noqa: BLE001 -- reported as a failed check
                status = f"FAILED: {type(error).__name__}: {error}".splitlines()[0]
                traceback.print_exc()
            seconds = round(time.perf_counter() - start, 2)
            results[util] = {"status": status, "seconds": seconds}
            ok &= status == "passed"
            record.save()
            print(
                f"[{_status(status == 'passed')}] opcheck {name} {util}: {status} ({seconds:.1f}s)",
                flush=True,
            )
    return ok


def memory_section(record: Record) -> bool:
    case = CASES_BY_NAME["default"]
    t, source, params, weights = make_inputs(case, DEVICE)
    out = {"case": case.as_dict()}
    for backend in ("triton", "torch"):
        torch.cuda.synchronize()
        base = torch.cuda.memory_allocated()
        torch.cuda.reset_peak_memory_stats()
        run_layer(backend, t, source, params, weights, torch.float32)
        torch.cuda.synchronize()
        out[f"{backend}_peak_bytes"] = torch.cuda.max_memory_allocated() - base
    out["one_fp32_volume_bytes"] = case.B * case.h * case.w * case.D * case.C * 4
    out["ok"] = out["triton_peak_bytes"] < out["one_fp32_volume_bytes"]
    record.data["memory"] = out
    record.save()
    mib = lambda key: out[key] / 2**20
    print(f"[{_status(out['ok'])}] memory one layer fwd+bwd: triton {mib('triton_peak_bytes'):.1f} MiB, "
          f"torch {mib('torch_peak_bytes'):.1f} MiB, one fp32 volume {mib('one_fp32_volume_bytes'):.1f} MiB",
          flush=True)  # fmt: skip
    return bool(out["ok"])


def parse_args(argv):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--skip-opcheck", action="store_true", help="skip torch.library.opcheck")
    parser.add_argument(
        "--opcheck-aot", action="store_true", help="also run opcheck's slow test_aot_dispatch_dynamic"
    )
    parser.add_argument("--skip-memory", action="store_true", help="skip the one-layer memory check")
    parser.add_argument(
        "--cases", nargs="+", default=[c.name for c in CASES], choices=[c.name for c in CASES],
        help="parity cases to run (default: all)",
    )  # fmt: skip
    parser.add_argument(
        "--out", type=Path, default=None,
        help="JSON path (default: $OUT/gpu_check_attention.json, OUT defaulting to ./out)",
    )  # fmt: skip
    parser.add_argument("--dot-precision", choices=("ieee", "tf32", "tf32x3"), default=None,
                        help="force the kernels' tl.dot input precision (default: by storage dtype)")
    parser.add_argument("--override", action="append", default=[], metavar="KEY=INT",
                        help="a kernels.launch.OVERRIDES entry for every case, e.g. fuse_dots=1 (repeatable)")
    parser.add_argument("--tf32-dense", action="store_true",
                        help="run the fused layer with TF32 cuBLAS products for its dense parts")
    parser.add_argument("--commit", default=None, help="commit SHA to record (the GPU box has no .git)")
    return parser.parse_args(argv)


def apply_launch_options(args):
    """``--dot-precision`` and ``--override`` into the launch module the ops use; returns it.

    It must be ``depthformer.kernels.launch``: with the checkout on ``PYTHONPATH``,
    ``import kernels.launch`` loads a second copy of the file whose ``OVERRIDES`` the ops never
    read, and ``--dot-precision`` would have no effect.
    """
    from depthformer.kernels import launch

    if args.dot_precision is not None:
        launch.OVERRIDES["precision"] = args.dot_precision
    for entry in args.override:
        try:
            key, value = launch.parse_override(entry)
        except ValueError as error:
            raise SystemExit(f"--override {error}") from None
        if key == "precision":
            raise SystemExit(f"--override {entry!r}: set the precision with --dot-precision")
        launch.OVERRIDES[key] = value
    return launch


def main(argv=None) -> int:
    args = parse_args(argv)
    if not torch.cuda.is_available():
        raise SystemExit("gpu_check_attention.py needs a CUDA GPU")
    torch.backends.cuda.matmul.allow_tf32 = False
    torch.backends.cudnn.allow_tf32 = False
    import triton

    launch = apply_launch_options(args)
    path = args.out or Path(os.environ.get("OUT", "out")) / "gpu_check_attention.json"
    record = Record(path, {
        "benchmark": "gpu_check_attention",
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "card": torch.cuda.get_device_name(), "torch": torch.__version__, "triton": triton.__version__,
        "cuda": torch.version.cuda, "commit": args.commit,
        "tf32": "fused layer's dense parts only (--tf32-dense)" if args.tf32_dense else False,
        "tolerances": TOL,
        "dot_precision": args.dot_precision or "by storage dtype (ieee fp32, tf32 bf16)",
        "launch_overrides": dict(launch.OVERRIDES),
        "complete": False, "parity": [],
    })  # fmt: skip
    record.save()
    print(f"gpu_check_attention on {record.data['card']}: writing {path} after every case", flush=True)
    ok = parity_section(record, [CASES_BY_NAME[name] for name in args.cases], args.tf32_dense)
    if args.skip_opcheck:
        record.data["opcheck"] = "skipped (--skip-opcheck)"
        print("opcheck: skipped (--skip-opcheck)", flush=True)
    else:
        utils = OPCHECK_UTILS + (OPCHECK_SLOW_UTILS if args.opcheck_aot else ())
        ok &= opcheck_section(record, utils)
    if not args.skip_memory:
        try:
            ok &= memory_section(record)
        except Exception as error:  # noqa: BLE001 -- recorded; the record is still completed
            traceback.print_exc()
            record.data["memory"] = {"ok": False, "error": repr(error)}
            ok = False
    record.data["ok"] = bool(ok)
    record.data["complete"] = True
    record.save()
    misses = sum(bool(r.get("known_miss")) for r in record.data["parity"])
    note = f" ({misses} known bf16 misses, below the bf16 reference's own error)" if misses else ""
    print(f"{'ALL OK' if ok else 'SOME CHECKS FAILED'}{note} in {record.elapsed():.0f}s; wrote {path}", flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

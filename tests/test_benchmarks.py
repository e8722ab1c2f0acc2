"""Smoke test of the benchmark scripts: tiny sizes on CPU, the JSON record's fields."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_script(name: str):
    spec = importlib.util.spec_from_file_location(f"benchmarks_{name}", BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def test_bench_reference_tiny_on_cpu_writes_the_record(tmp_path: Path, capsys) -> None:
    bench = load_script("bench_reference")
    out = tmp_path / "reference.json"
    returned = bench.main(["--tiny", "--device", "cpu", "--reps", "1", "--warmup", "0", "--train-step",
                           "--out", str(out), "--commit", "abc123"])
    record = json.loads(out.read_text())
    assert record == json.loads(json.dumps(returned))

    assert record["card"] == "cpu" and record["device"] == "cpu"
    assert record["versions"]["torch"] == torch.__version__
    assert {"python", "triton", "cuda", "cudnn", "depthformer"} <= set(record["versions"])
    assert record["commit"] == "abc123"
    assert record["dtype"] == "float32" and record["tf32"] is False and record["backend"] == "torch"
    assert record["shapes"] == {**bench.TINY.as_dict()}
    assert record["shapes"]["h"] * 4 == record["shapes"]["height"]
    # Forward motion with the context behind the target: every candidate lands in view.
    assert record["inputs"]["valid_fraction"] == 1.0

    counts = record["parameters"]
    networks = {"matching", "transformer", "context_adjustment", "depth_net", "teacher", "pose_net"}
    assert set(counts) == networks | {"total"}
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total") > 0

    assert set(record["modes"]) == {"candidates", "target", "none"}
    sizes = {mode: entry["transformer_parameters"] for mode, entry in record["modes"].items()}
    assert min(sizes["candidates"], sizes["target"]) > sizes["none"] > 0  # refinement layers add parameters
    for entry in [*(e[m] for e in record["modes"].values() for m in bench.MEASURES), record["train_step"]]:
        assert entry["median_ms"] > 0 and entry["timing"].startswith("time.perf_counter")
        assert entry["peak_bytes"] is None  # memory is measured on CUDA only

    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[0] == f"wrote {out}"
    assert printed[-1].startswith("parameters: ") and any(line.startswith("candidates") for line in printed)


def test_bench_reference_records_out_of_memory(monkeypatch) -> None:
    bench = load_script("bench_reference")

    def exhausted() -> None:
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 9.00 GiB\nmore detail")

    entry = bench.measure(exhausted, torch.device("cpu"), reps=1, warmup=0)
    assert entry == {"error": "out of memory", "message": "CUDA out of memory. Tried to allocate 9.00 GiB"}
    assert "OOM" in bench.format_table({
        "card": "x", "dtype": "float32", "parameters": {"total": 1}, "train_step": None,
        "shapes": bench.FULL.as_dict(), "modes": {"none": {m: entry for m in bench.MEASURES}},
    })


def test_card_slug_names_the_results_file() -> None:
    bench = load_script("bench_reference")
    assert bench.card_slug("NVIDIA H100 80GB HBM3") == "nvidia_h100_80gb_hbm3"
    assert bench.card_slug("cpu") == "cpu"

"""Smoke test of the benchmark scripts (``benchmarks`` and ``benchmarks.tools``): tiny sizes on CPU,
the JSON record's fields."""

from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_script(name: str):
    """``benchmarks.NAME`` (``tools.NAME`` for a diagnostic), imported from the checkout."""
    return importlib.import_module(f"benchmarks.{name}")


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


def _fake_layer_sweep(bench) -> list[dict]:
    """Scaling entries whose fused peak is exactly 3·B·P·(H·C+H·D)·bytes; the reference's ∝ B·P·D·C."""
    entries = []
    for axes, shape in bench.scaling_points(replace(bench.HEADLINE, layers=1)):
        s = shape.as_dict()
        entry = {"axes": axes, "shape": s}
        for key, element in (("torch_fp32", 4), ("triton_fp32", 4), ("triton_bf16", 2)):
            if key == "torch_fp32":
                peak = 5 * s["batch"] * s["P"] * s["bins"] * s["channels"] * 4
            else:
                peak = 3 * s["batch"] * s["P"] * s["heads"] * (s["channels"] + s["bins"]) * element
            entry[key] = {m: {"median_ms": 1.0 + s["P"] / 1e4, "peak_bytes": peak, "peak_mib": peak / 2**20}
                          for m in bench.SCALING_MEASURES}  # fmt: skip
        entries.append(entry)
    entries[-1]["torch_fp32"]["forward_backward"] = {
        "error": "out of memory",
        "message": "CUDA out of memory",
    }
    return entries


def test_bench_attention_scaling_points() -> None:
    bench = load_script("bench_attention")
    points = bench.scaling_points(bench.HEADLINE)
    shapes = [shape for _, shape in points]
    assert len(set(shapes)) == len(shapes) == 4 + 5 + 3 - 2  # the headline shape lies on all three axes
    base = [axes for axes, shape in points if shape == bench.HEADLINE]
    assert base == [["P", "D", "batch"]]
    grids = sorted((s.h, s.w) for axes, s in points if "P" in axes)
    assert grids == [(24, 80), (48, 160), (72, 240), (96, 320)]  # 320×96 … 1280×384, a quarter each
    assert sorted(s.bins for axes, s in points if "D" in axes) == [16, 32, 64, 128, 256]
    assert sorted(s.batch for axes, s in points if "batch" in axes) == [1, 2, 4]


def test_bench_attention_compiled_runs_are_named_apart() -> None:
    bench = load_script("bench_attention")
    plain = bench.headline_runs()
    assert [bench._run_name(*r) for r in plain] == [
        "torch_fp32", "torch_bf16", "triton_fp32", "triton_bf16", "cuda_fp32", "cuda_bf16",
    ]  # fmt: skip
    both = [bench._run_name(*r) for r in bench.headline_runs(("default", "reduce-overhead"))]
    assert len(set(both)) == len(both) == 6 + 8  # two compiled modes of both fused backends, two dtypes
    assert "triton_bf16_compiled_reduce_overhead" in both and "cuda_bf16_compiled_reduce_overhead" in both
    with_tf32 = [bench._run_name(*r) for r in bench.headline_runs(("reduce-overhead",), tf32=True)]
    assert len(set(with_tf32)) == len(with_tf32) == 10 + 8  # every fused run once more, the references not
    assert "triton_bf16_compiled_reduce_overhead_tf32" in with_tf32 and "torch_fp32_tf32" not in with_tf32
    assert bench.parse_args(["--compile", "reduce-overhead"]).compile == ["reduce-overhead"]
    with pytest.raises(SystemExit):
        bench.parse_args(["--compile", "max-autotune"])
    # --runs: the named runs and the fp32 reference every ratio needs; a name that is no run is refused
    picked = bench.headline_runs(("reduce-overhead",), True, ["triton_bf16_compiled_reduce_overhead_tf32"])
    assert [bench._run_name(*r) for r in picked] == ["torch_fp32", "triton_bf16_compiled_reduce_overhead_tf32"]
    with pytest.raises(SystemExit):
        bench.parse_args(["--runs", "triton_bf16_compiled_reduce_overhead_tf32"])  # needs --compile and --tf32


def test_bench_attention_launch_options() -> None:
    bench = load_script("bench_attention")
    assert bench.parse_args([]).launch_sweep is None
    assert bench.parse_args(["--launch-sweep"]).launch_sweep == list(bench.SWEEP_GROUPS)
    assert bench.parse_args(["--launch-sweep", "pixels"]).launch_sweep == ["pixels"]
    args = bench.parse_args(["--launch", "pixels_fwd=2", "precision=tf32"])
    assert args.launch == {"pixels_fwd": 2, "precision": "tf32"}
    for bad in (["--launch", "pixels=2"], ["--launch", "pixels_fwd"], ["--launch", "pixels_fwd=two"],
                ["--launch-sweep", "everything"]):
        with pytest.raises(SystemExit):
            bench.parse_args(bad)


def test_bench_attention_memory_fit_tells_the_models_apart() -> None:
    bench = load_script("bench_attention")
    fit = bench.memory_fit(_fake_layer_sweep(bench))
    fused = fit["runs"]["triton_bf16_forward_backward"]
    assert fused["per_pixel_state"]["factor"] == 3.0 and fused["per_pixel_state"]["ratio_spread"] == 1.0
    assert fused["candidate_volume"]["ratio_spread"] > 2 and fused["better_model"] == "per_pixel_state"
    exponents = fused["exponent_along_D"]
    assert exponents["measured"] == exponents["per_pixel_state"] < 0.6 < exponents["candidate_volume"] == 1.0
    reference = fit["runs"]["torch_fp32_forward_backward"]
    assert reference["better_model"] == "candidate_volume"
    assert reference["points"] == fit["runs"]["torch_fp32_forward"]["points"] - 1  # the OOM point is left out
    json.dumps(fit, allow_nan=False)


def test_bench_attention_plot_survives_oom_and_empty_axes(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    bench = load_script("bench_attention")
    entries = _fake_layer_sweep(bench)
    for entry in entries:  # the reference out of memory everywhere: its lines are left out
        entry["torch_fp32"] = {m: {"error": "out of memory"} for m in bench.SCALING_MEASURES}
    only_p = [e for e in entries if e["axes"] == ["P"]]  # the D and batch columns get no point
    for name, subset in (("all", entries), ("only_p", only_p)):
        path = bench.plot(subset, "test", tmp_path / f"{name}.png")
        assert path == str(tmp_path / f"{name}.png") and Path(path).stat().st_size > 0
    assert bench.plot([], "test", tmp_path / "none.png") is None
    record = {"environment": {"card": "cpu"}, "scaling": {"layer": only_p}}
    assert bench._plots(record, tmp_path / "attention_cpu.json") == {
        "layer": str(tmp_path / "attention_cpu.png")
    }
    assert "OOM" in bench.format_table(record)
    saved = tmp_path / "sweep.json"  # --replot: the plots of a record made without matplotlib
    saved.write_text(json.dumps({**record, "plots": {}}))
    replotted = bench.main(["--replot", str(saved)])
    assert replotted["plots"] == {"layer": str(tmp_path / "sweep.png")} and "runs" in replotted["memory_fit"]
    assert json.loads(saved.read_text())["plots"]["layer"].endswith("sweep.png")
    saved.write_text(json.dumps({"environment": {"card": "cpu"}}))
    with pytest.raises(SystemExit, match="no scaling sweep"):
        bench.main(["--replot", str(saved)])


def test_gpu_check_record_is_rewritten_atomically(tmp_path: Path) -> None:
    check = load_script("tools.gpu_check_attention")
    path = tmp_path / "sub" / "gpu_check_attention.json"
    record = check.Record(path, {"complete": False, "parity": []})
    record.save()
    record.data["parity"].append({"ok": True})
    record.save()
    assert json.loads(path.read_text())["parity"] == [{"ok": True}]
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary file left behind
    args = check.parse_args(["--skip-opcheck", "--cases", "default"])
    assert args.skip_opcheck and not args.opcheck_aot and args.cases == ["default"]
    assert "test_aot_dispatch_dynamic" not in check.OPCHECK_UTILS


# --------------------------------------------------------------------------- depth benchmarks

TINY_CONFIG = BENCHMARKS.parent / "configs" / "tiny.yaml"
OUTPUTS = {"decoded_s0", "decoded_s1", "decoded_s2", "decoded_s3", "high_response", "context", "sad_argmin",
           "ssim_argmin", "teacher"}
# Tiny and quick on CPU: batch 1, 2 steps, one thread, no loader workers, one panel.
TINY_RUN = ["--config", str(TINY_CONFIG), "--steps", "2", "--device", "cpu", "--workers", "0", "--threads", "1",
            "--images", "1", "--commit", "abc123", "--set", "train.batch_size=1"]


def check_depth_record(record: dict, returned: dict, out: Path, benchmark: str, printed: list[str]) -> None:
    """What both depth benchmarks must write: the environment, the budget and the table of every output."""
    from depthformer.evaluation.metrics import METRIC_NAMES

    assert record == json.loads(json.dumps(returned))
    assert record["benchmark"] == benchmark and record["name"] == "tiny"
    assert record["card"] == "cpu" and record["commit"] == "abc123"
    assert record["versions"]["torch"] == torch.__version__ and "triton" in record["versions"]
    assert record["steps_requested"] == record["steps_done"] == 2 and record["stopped_early"] is False
    assert "train.max_steps=2" in record["overrides"] and "train.batch_size=1" in record["overrides"]
    assert record["config"]["train"]["tf32"] is True  # --matmul-precision high reaches the trainer's switch
    assert record["model"]["num_bins"] == 16 and record["model"]["height"] == 64  # the tiny config's sizes
    assert record["paper_model"]["num_bins"] == 128 and record["parameters"]["total"] > 0
    assert set(record["wall_seconds"]) == {"prepare", "train", "evaluate", "total"}
    assert record["training"]["logged_records"] >= 1
    metrics = record["evaluation"]["metrics"]
    assert set(metrics) == OUTPUTS
    assert all(set(m) == set(METRIC_NAMES) and 0 < m["abs_rel"] < 100 for m in metrics.values())
    assert [(out / p).is_file() for p in record["images"]] == [True]
    # The table comes last, one row per output.
    assert printed[-1].startswith("teacher") and any(line.startswith("ssim_argmin") for line in printed[-9:])


def test_synthetic_depth_tiny_on_cpu_writes_the_record(tmp_path: Path, capsys) -> None:
    script = load_script("synthetic_depth")
    out, cache = tmp_path / "out", tmp_path / "cache"
    frames = ["--set", "data.synthetic.train_seeds=[0]", "--set", "data.synthetic.val_seeds=[7]",
              "--set", "data.synthetic.frames_per_sequence=3"]  # 1 training sample, 2 test frames
    returned = script.main([*TINY_RUN, *frames, "--out", str(out), "--name", "tiny", "--cache", str(cache)])
    record = json.loads((out / "tiny.json").read_text())
    check_depth_record(record, returned, out, "synthetic_depth", capsys.readouterr().out.strip().splitlines())
    assert record["data"]["train_seeds"] == [0] and record["data"]["test_seeds"] == [7]
    assert record["data"]["train_samples"] == 1 and record["evaluation"]["num_images"] == 2
    assert record["evaluation"]["protocol"]["garg_crop"] is False  # the synthetic preset
    assert len([p for p in cache.iterdir() if p.is_dir()]) == 2  # one entry per seed, shared by later runs
    assert set(record["geometry"]["parallax_explained"]) == {"teacher", "decoded"}
    saved = json.loads((out / "tiny" / "evaluation.json").read_text())  # kept before the record is built
    assert saved["geometry"] == record["geometry"] and saved["metrics"] == record["evaluation"]["metrics"]

    summarise = load_script("summarise_depth")
    table = summarise.main([str(out), "--outputs", "decoded_s0", "teacher", "--markdown", str(tmp_path / "t.md")])
    row = next(line for line in table.splitlines() if line.startswith("| tiny |"))
    assert row.count("|") == 13 and "| candidates | 16 | 16 | 192x64 | 2 |" in row
    assert (tmp_path / "t.md").read_text() == table
    assert "step_ratio/transformer" in record["training"]["curve"][-1]  # the diagnostics reach the record
    bars = summarise.main([str(out), "--bars"])
    assert "| tiny | 2 |" in bars and "D_H and D_C beat SSIM arg-min:" in bars


def test_synthetic_depth_resume_continues_the_checkpoint(tmp_path: Path) -> None:
    script = load_script("synthetic_depth")
    frames = ["--set", "data.synthetic.train_seeds=[0]", "--set", "data.synthetic.val_seeds=[7]",
              "--set", "data.synthetic.frames_per_sequence=3", "--images", "0"]
    common = [*TINY_RUN, *frames, "--out", str(tmp_path / "out"), "--name", "tiny", "--cache", str(tmp_path / "c")]
    script.main(common)
    resumed = script.main([*common, "--steps", "3", "--resume"])
    assert resumed["steps_done"] == 3 and resumed["evaluation"]["step"] == 3
    from depthformer.errors import InputError

    with pytest.raises(InputError, match="checkpoint not found"):
        script.main([*common, "--name", "fresh", "--resume"])


def test_model_summary_records_the_tf32_switch_the_trainer_applies() -> None:
    """One switch: ``--matmul-precision`` becomes ``train.tf32`` and the record reads it from the
    config (torch's global getter refused once the trainer set ``allow_tf32``, which lost a GPU
    run's record after its evaluation)."""
    depth_run = load_script("depth_run")
    parser = argparse.ArgumentParser()
    depth_run.add_run_arguments(parser, TINY_CONFIG, Path("out"))
    for flag, tf32, recorded in (("high", True, "high"), ("highest", False, "highest")):
        args = parser.parse_args(["--matmul-precision", flag])
        cfg, overrides = depth_run.run_config(args, [])
        assert cfg.train.tf32 is tf32 and f"train.tf32={str(tf32).lower()}" in overrides
        assert depth_run.model_summary(cfg)["float32_matmul_precision"] == recorded


def test_synthetic_depth_refuses_shared_train_and_test_seeds(tmp_path: Path) -> None:
    from depthformer.errors import InputError

    script = load_script("synthetic_depth")
    with pytest.raises(InputError, match="share seeds"):
        script.main([*TINY_RUN, "--set", "data.synthetic.val_seeds=[0]", "--out", str(tmp_path), "--cache", ""])


def test_kitti_mini_tiny_on_cpu_writes_the_record(tmp_path: Path, capsys, shared_data: Path) -> None:
    script = load_script("kitti_mini")
    test_list = tmp_path / "test_files.txt"
    test_list.write_text("2011_09_26/2011_09_26_drive_0013_sync 0000000100 l\n")  # one test frame
    out = tmp_path / "out"
    returned = script.main([*TINY_RUN, "--data", str(shared_data / "kitti_raw_mini"), "--test-list", str(test_list),
                            "--out", str(out), "--name", "tiny"])
    printed = capsys.readouterr().out.strip().splitlines()
    record = json.loads((out / "tiny.json").read_text())
    check_depth_record(record, returned, out, "kitti_mini", printed)
    assert "same-drive" in record["setting"] and any("same-drive" in line for line in printed)
    assert record["evaluation"]["num_images"] == 1 and record["evaluation"]["protocol"]["garg_crop"] is True
    train_lines = (out / "tiny" / "train_files.txt").read_text().splitlines()
    # Frames 97-142 of both cameras have both neighbours; frame 100 is the test frame.
    assert len(train_lines) == record["data"]["train_samples"] == 2 * 46 - 2
    assert not any(" 0000000100 " in line for line in train_lines)
    assert (out / "tiny" / "gt_depths.npz").is_file()
    pose = record["geometry"]  # the predicted motion against the OXTS one, both contexts of frame 100
    assert pose["pose_source"].startswith("OXTS") and pose["moving_pairs"] == 2
    assert -1 <= pose["translation_cosine_mean"] <= 1 and pose["translation_ratio_median"] >= 0
    assert 0 <= pose["rotation_error_deg_median"] <= 180
    assert any(line.startswith("predicted motion against OXTS") for line in printed)


def test_summary_marks_runs_stopped_early() -> None:
    summarise = load_script("summarise_depth")
    metrics = {name: {"abs_rel": 0.25, "a1": 0.5} for name in ("decoded_s0", "teacher")}
    record = {
        "benchmark": "synthetic_depth", "name": "bins_128", "setting": "s", "card": "x", "commit": "c",
        "model": {"self_attention": "none", "num_bins": 128, "matching_channels": 64, "width": 320, "height": 96},
        "steps_done": 3, "stopped_early": True, "wall_seconds": {"train": 60.0},
        "evaluation": {"metrics": metrics, "num_images": 5,
                       "protocol": {"median_scaling": True, "min_depth": 0.001, "max_depth": 80.0, "garg_crop": False}},
    }
    table = summarise.markdown_table([record], outputs=("decoded_s0", "ssim_argmin"), metrics=("abs_rel",))
    assert "| bins_128 | synthetic_depth | none | 128 | 64 | 320x96 | 3* | 1.0 | 0.250 | – |" in table
    assert "stopped early" in table


def _bars_record(name: str, ratios: list[float], decoded: float, teacher: float, dh: float, dc: float,
                 depth_ratio: float = 0.5) -> dict:
    values = {"decoded_s0": decoded, "teacher": teacher, "high_response": dh, "context": dc, "ssim_argmin": 1.0}
    curve = [{"step": 25 * (i + 1), "step_ratio/matching": r, "step_ratio/transformer": r,
              "step_ratio/depth_net": depth_ratio} for i, r in enumerate(ratios)]
    return {"name": name, "steps_done": 100, "stopped_early": False, "training": {"curve": curve},
            "evaluation": {"metrics": {k: {"abs_rel": v} for k, v in values.items()}}}


def test_learning_bars_judge_each_run_and_the_mean_over_runs() -> None:
    summarise = load_script("summarise_depth")
    learnt = _bars_record("s0", [0.9, 0.4, 0.31], decoded=0.20, teacher=0.25, dh=0.8, dc=0.6)
    stalled = _bars_record("s1", [0.9, 0.1], decoded=0.30, teacher=0.30, dh=1.2, dc=0.6, depth_ratio=4.0)
    text = summarise.learning_bars([learnt, stalled])
    assert "| s0 | 100 | 0.31 / 0.40 | 0.31 / 0.40 | 0.80 | 0.800 | 0.600 | 1.000 | yes | 0.200 | 0.250 | -20.0 % |" in text
    assert "| s1 | 100 | 0.10 / 0.90 | 0.10 / 0.90 | 0.23 |" in text and "| no |" in text
    assert "at every logged step: 1 of 2 runs" in text
    assert "of the depth network's: 1 of 2 runs" in text
    assert "beat SSIM arg-min: 1 of 2 runs" in text
    # mean decoded 0.25 against the teachers' 0.275: -9.1 %, short of the -10 % bar
    assert "(-9.1 %; bar -10 %): not met" in text
    assert "(-20.0 %; bar -10 %): met" in summarise.learning_bars([learnt])
    assert "not logged" in summarise.learning_bars([_bars_record("old", [], 0.2, 0.3, 0.5, 0.5)])


def test_learning_bars_show_the_layout_prior_where_probed() -> None:
    summarise = load_script("summarise_depth")
    plain = _bars_record("s0", [0.5], decoded=0.20, teacher=0.25, dh=0.8, dc=0.6)
    assert "layout prior" not in summarise.learning_bars([plain])
    r = {"context": 0.1, "decoded_s0": 0.3, "teacher": 0.2, "ssim_argmin": 0.05}
    probed = {**plain, "layout": {"layout_baselines": {"layout_prior": 0.25, "other_frame_truth": 0.24},
                                  "frame_specific_r": r}}  # fmt: skip
    worse = {**probed, "name": "s1", "evaluation": {"metrics": {**plain["evaluation"]["metrics"],
                                                                "decoded_s0": {"abs_rel": 0.3}}}}  # fmt: skip
    text = summarise.learning_bars([probed, worse, plain])
    assert "| 0.250 | 0.10 / 0.30 / 0.20 / 0.05 |" in text and "| - | - |" in text
    assert "better than the frame-blind layout prior: 1 of 2 runs" in text


def test_learning_bars_do_not_judge_the_gain_over_teachers_that_did_not_learn() -> None:
    summarise = load_script("summarise_depth")
    learnt = _bars_record("s0", [0.5], decoded=0.20, teacher=0.25, dh=0.8, dc=0.6)
    lost = _bars_record("s1", [0.5], decoded=0.8, teacher=1.8, dh=2.3, dc=2.3)  # far below its teacher
    text = summarise.learning_bars([learnt, lost])
    assert "not judged: 1 of 2 teachers did not learn (AbsRel >= 0.5)" in text
    assert ": met" not in text


def test_oracle_cost_volume_ranks_the_bin_floor_above_matching(tmp_path: Path, capsys) -> None:
    argv = ["--seeds", "1000", "--frames", "2", "--height", "64", "--width", "192", "--bins", "16",
            "--scales", "1", "0.01", "--out", str(tmp_path / "oracle.json")]  # fmt: skip
    record = load_script("tools.oracle_cost_volume").main(argv)
    written = json.loads((tmp_path / "oracle.json").read_text())["results"]
    assert written == json.loads(json.dumps(record["results"]))
    rows = {(str(r["setting"]["range"]), r["setting"]["scale"]): r for r in written}
    assert set(rows) == {("gt", 1.0), ("[0.1, 100.0]", 1.0), ("[0.1, 100.0]", 0.01)}
    for row in rows.values():
        assert row["frames"] >= 1
        # Snapping the truth to the bins scores better than any arg-min (the probe can tell).
        assert row["bin_floor"]["abs_rel"] < min(row["sad"]["abs_rel"], row["ssim"]["abs_rel"])
        # and explains more of each frame's own depth, beyond the layout the frames share (16 bins: not all)
        r = row["frame_specific_r"]
        assert r["bin_floor"] > 0.5 and all(-1.0 <= r[k] < r["bin_floor"] for k in ("sad", "ssim"))
    assert "bin_floor AbsRel" in capsys.readouterr().out


def test_oracle_cost_volume_by_parallax_bands_add_up_to_the_mean(tmp_path: Path) -> None:
    """``--by-parallax``: the bands' pixels are every evaluated pixel, and their pixel-weighted
    AbsRel of the bin floor is the per-pixel mean over the frames (one frame: the image's mean)."""
    argv = ["--seeds", "1000", "--frames", "1", "--height", "64", "--width", "192", "--bins", "16",
            "--scales", "1", "--by-parallax"]  # fmt: skip
    record = load_script("tools.oracle_cost_volume").main(argv)
    for row in record["results"]:
        bands = row["by_parallax"]
        assert bands["bands"][-1][1] is None and len(bands["pixels"]) == len(bands["bands"])
        pixels = np.array(bands["pixels"])
        assert pixels.sum() > 0 and (pixels > 0).sum() >= 2  # the frame spans several bands
        for name in ("sad", "ssim", "bin_floor"):
            weighted = float((np.array(bands["abs_rel"][name]) * pixels).sum() / pixels.sum())
            assert weighted == pytest.approx(row[name]["abs_rel"], rel=1e-4), name
    with pytest.raises(SystemExit, match="synthetic"):
        load_script("tools.oracle_cost_volume").main(["--kitti", str(tmp_path), "--by-parallax"])


def test_bench_attention_ratios_without_a_peak_keep_the_speedup() -> None:
    """A CUDA-graph run has no comparable peak: its speed-up is still reported, its memory
    ratio left out (not divided by a missing number)."""
    bench = load_script("bench_attention")
    reference = {"forward": {"median_ms": 40.0, "peak_bytes": 1000}}
    fused = {"forward": {"median_ms": 8.0, "peak_bytes": None, "peak_note": bench.GRAPH_POOL_NOTE}}
    assert bench.ratios(reference, fused) == {"forward": {"speedup": 5.0}}
    fused["forward"]["peak_bytes"] = 100
    assert bench.ratios(reference, fused) == {"forward": {"speedup": 5.0, "memory_ratio": 10.0}}


def test_train_curve_from_metrics_writes_the_record(tmp_path, monkeypatch) -> None:
    """A run stopped from outside: the record comes from its metrics.jsonl, steps and peak from
    the last logged training line (not a validation line), no wall time, and the note kept."""
    curve = load_script("train_curve")
    keys = ("total", "multi_scale/0", "high_response", "context", "teacher")
    keys += ("confident_fraction", "unreliable_fraction")
    lines = [
        {"step": 10 * (i + 1), "kind": "train", "peak_mem_gib": 1.5, **{k: float(i) for k in keys}}
        for i in range(20)
    ]
    metrics = tmp_path / "metrics.jsonl"
    lines.append({"step": 200, "kind": "val", "decoded_s0/abs_rel": 0.5})  # a validation line last
    metrics.write_text("\n".join(json.dumps(line) for line in lines) + "\n")
    argv = ["train_curve.py", "--from-metrics", str(metrics), "--card", "GPU X", "--note", "cut"]
    argv += ["--commit", "abc", "--out", str(tmp_path / "out")]
    argv += ["--config", str(BENCHMARKS.parent / "configs" / "tiny.yaml")]
    monkeypatch.setattr(sys, "argv", argv)
    curve.main()
    record = json.loads((tmp_path / "out" / "train_curve.json").read_text())
    assert (record["steps"], record["peak_memory_gib"], record["wall_seconds"]) == (200, 1.5, None)
    assert record["card"] == "GPU X" and record["note"] == "cut" and record["commit"] == "abc"
    assert record["first_10pct"]["confident_fraction"] == 0.5  # mean of steps 10, 20 (values 0, 1)
    assert record["last_10pct"]["confident_fraction"] == 18.5
    assert len(record["curve"]) == 20


def test_gpu_check_launch_options_reach_the_ops_launch_module(monkeypatch) -> None:
    """``--dot-precision`` / ``--override`` must land in the module the ops read (a second copy
    of ``kernels/launch.py`` imported as ``kernels.launch`` would silently ignore them)."""
    pytest.importorskip("triton")
    from depthformer.kernels import launch

    check = load_script("tools.gpu_check_attention")
    monkeypatch.setattr(launch, "OVERRIDES", {})
    args = check.parse_args(["--dot-precision", "ieee", "--override", "fuse_dots=1"])
    assert check.apply_launch_options(args) is launch
    config = launch.launch_config("bwd", 128, 128, 8, torch.bfloat16)
    assert config.precision == "ieee" and config.fuse_dots
    with pytest.raises(SystemExit):
        check.apply_launch_options(check.parse_args(["--override", "precision=1"]))
    with pytest.raises(SystemExit, match="integer"):
        check.apply_launch_options(check.parse_args(["--override", "fuse_dots=yes"]))


def test_kernel_resources_occupancy_arithmetic() -> None:
    resources = load_script("tools.kernel_resources")
    # 255 registers a thread: ceil(255·32 / 256)·256 = 8192 a warp, so 65536 / (8192·4) = 2 programs.
    limits = resources.programs_per_sm(255, 48 * 1024, 4)
    assert limits["registers"] == 2 and limits["shared"] == 4 and limits["resident"] == 2
    assert resources.programs_per_sm(128, 0, 4)["resident"] == 4
    assert resources.programs_per_sm(32, 200 * 1024, 4)["resident"] == 1  # shared-memory bound


def test_kernel_resources_deterministic_variant_is_the_fixed_point_pass() -> None:
    resources = load_script("tools.kernel_resources")
    shape = {"heads": 8, "P": 7680, "D": 128, "C": 128, "h": 48, "w": 160}
    assert any(v.overrides == (("deterministic", 1),) for v in resources.variants(sweep=True))
    for overrides, scatter, buffer in (((("deterministic", 1),), 2, "*i64"), ((), 0, "*fp32")):
        variant = resources.Variant("bwd", "float32", overrides)
        source = resources._source(variant, resources._config(variant, 128, 128, 8), shape)
        assert source.signature["dctx_ptr"] == buffer
        assert source.constants[(source.fn.arg_names.index("SCATTER"),)] == scatter


def test_kernel_resources_counts_the_instructions_of_each_loop() -> None:
    resources = load_script("tools.kernel_resources")
    sass = """
        /*0000*/                   MOV R1, c[0x0][0x28] ;
        /*0010*/                   IMAD R2, R3, R4, RZ ;
        /*0020*/              @P0  FFMA R5, R6, R7, R5 ;
        /*0030*/                   ISETP.GE.AND P0, PT, R2, 0x4, PT ;
        /*0040*/              @!P0 BRA 0x10 ;
        /*0050*/                   BRA 0x60 ;
        /*0060*/                   LDG.E R8, desc[UR4][R2.64] ;
        /*0070*/                   BRA 0x60 ;
        /*0080*/                   EXIT ;
    """
    assert resources.loop_instructions(sass) == [4, 2]  # 0x10–0x40, then the self-loop 0x60–0x70


def test_kernel_resources_compiles_the_backward_for_hopper(tmp_path: Path) -> None:
    """Ahead-of-time compile for sm_90a on the CPU (a subprocess: the tests run under the
    interpreter, which compiles nothing)."""
    import os
    import subprocess

    out = tmp_path / "resources.json"
    env = {k: v for k, v in os.environ.items() if k != "TRITON_INTERPRET"}
    subprocess.run(
        [sys.executable, "-m", "benchmarks.tools.kernel_resources", "--only", "bwd", "--dtypes", "bfloat16",
         "--D", "32", "--C", "32", "--heads", "2", "--grid", "5", "16", "--out", str(out), "--commit", "abc"],
        check=True, env=env, capture_output=True, text=True, timeout=600, cwd=BENCHMARKS.parent,
    )  # fmt: skip
    record = json.loads(out.read_text())
    assert record["arch"] == "sm_90" and record["commit"] == "abc"
    (row,) = record["variants"]
    assert "error" not in row, row
    assert 0 < row["regs"] <= 255 and row["stack"] >= 0 and row["shared"] >= 0
    assert row["config"]["precision"] == "tf32" and row["config"]["block_d"] == 32
    # The context-gradient scatter: Hopper's 16-byte vector reductions, relaxed, never atomics with a result.
    reductions = {k: v for k, v in row["sass"].items() if k.startswith(("REDG", "ATOMG"))}
    assert reductions and all(k.startswith("REDG.E.ADD.F32x4") for k in reductions), reductions
    assert any(k.startswith(("HMMA", "HGMMA")) for k in row["sass"])  # the products on tensor cores
    assert 1 <= row["programs_per_sm"]["resident"] <= 32
    assert row["loop_instructions"] and all(n > 0 for n in row["loop_instructions"])  # the bin loop(s)


def test_probe_volume_use_tells_an_ignored_volume_from_a_used_one(tmp_path: Path, capsys) -> None:
    from depthformer.config import load_config
    from depthformer.models.factory import build_model
    from depthformer.training.checkpoint import Checkpoint, save_checkpoint

    cfg = load_config(BENCHMARKS.parent / "configs" / "tiny.yaml",
                      ["data.synthetic.frames_per_sequence=5", "data.synthetic.num_boxes=2",
                       "data.synthetic.val_seeds=[7]", "model.volume_mask=none"])  # fmt: skip
    torch.manual_seed(0)
    model = build_model(cfg.model)
    conv = model.depth_net.fusion[0]
    probe = load_script("tools.probe_volume_use")
    reports = {}
    for gain in (0.0, 30.0):  # the fusion conv's weights on the volume channels, zeroed or large
        with torch.no_grad():
            conv.weight[:, conv.in_channels - cfg.model.num_bins :] = gain * torch.randn_like(
                conv.weight[:, conv.in_channels - cfg.model.num_bins :]
            )
        path = save_checkpoint(tmp_path / f"g{gain}.pt", Checkpoint(model.state_dict(), cfg, 3, 0, 0))
        reports[gain] = probe.main([str(path), "--batch-size", "2", "--out", str(tmp_path / f"g{gain}.json")])
    ignored, used = reports[0.0], reports[30.0]
    assert set(ignored["decoded"]) == {"as_computed", "zero", "uniform", "other_frame", "mirrored"}
    assert len({m["abs_rel"] for m in ignored["decoded"].values()}) == 1  # the volume changes nothing
    assert ignored["fusion_output_std"]["volume"] == 0.0 < ignored["fusion_output_std"]["features"]
    assert used["decoded"]["zero"]["abs_rel"] != used["decoded"]["as_computed"]["abs_rel"]
    assert used["decoded"]["mirrored"]["abs_rel"] != used["decoded"]["as_computed"]["abs_rel"]
    assert json.loads((tmp_path / "g0.0.json").read_text())["step"] == 3
    assert "volume zero" in capsys.readouterr().out


def test_probe_volume_use_batches_the_frames_out_of_time_order() -> None:
    """``other_frame`` rolls a batch by one: with the frames in time order that is the next
    frame, whose volume is nearly the same; the probe's fixed random order pairs distant ones."""
    from torch.utils.data import DataLoader

    probe = load_script("tools.probe_volume_use")
    loader = DataLoader(list(range(40)), batch_size=4)
    order = [i for batch in probe.shuffled_loader(loader) for i in batch.tolist()]
    assert sorted(order) == list(range(40)) and order != list(range(40))
    assert order == [i for batch in probe.shuffled_loader(loader) for i in batch.tolist()]  # fixed
    neighbours = sum(abs(a - b) == 1 for a, b in zip(order[::4], order[1::4]))
    assert neighbours <= 2  # of the 10 pairs that roll(1) puts side by side


def test_probe_geometry_scores_the_truth_one_and_a_turning_camera_zero() -> None:
    from types import SimpleNamespace

    from depthformer.config import load_config
    from depthformer.data.batch import collate_frames
    from depthformer.data.factory import build_dataset

    probe = load_script("tools.probe_geometry")
    cfg = load_config(BENCHMARKS.parent / "configs" / "tiny.yaml",
                      ["data.synthetic.frames_per_sequence=5", "data.synthetic.num_boxes=2"])  # fmt: skip
    batch = collate_frames([build_dataset(cfg.data, "train")[i] for i in (1, 2)])

    class Fake(torch.nn.Module):
        """Returns the true geometry, or a camera that only turns (depth far, no translation)."""

        def __init__(self, truth: bool) -> None:
            super().__init__()
            self.truth = truth

        def forward(self, b):
            gt = b.depth_gt
            depth = torch.where(gt > 0, gt, torch.full_like(gt, probe.FAR_M)) if self.truth else gt * 0 + probe.FAR_M
            T = b.T_ctx_tgt_gt.clone()
            if not self.truth:
                T[..., :3, 3] = T[..., :3, 3] * 1e-3  # same direction, a thousandth of the length
            return SimpleNamespace(teacher_depths=[depth], depths=[depth], context_depth=depth, T_ctx_tgt=T)

    Fake.matching_offset = -1
    good = probe.geometry_fit(Fake(True), [batch], torch.device("cpu"))
    bad = probe.geometry_fit(Fake(False), [batch], torch.device("cpu"))
    assert good["parallax_explained"]["teacher"] == pytest.approx(1.0, abs=1e-3)
    assert abs(bad["parallax_explained"]["decoded"]) < 0.05
    assert good["photometric_error"]["truth"] < good["photometric_error"]["rotation_only"]
    assert good["translation_cosine_mean"] == pytest.approx(1.0) and good["translation_ratio_median"] == pytest.approx(1.0)
    assert bad["translation_ratio_median"] == pytest.approx(1e-3, rel=1e-3)
    assert good["rotation_error_deg_median"] == pytest.approx(0.0, abs=1e-2)  # both keep the true rotation
    assert bad["rotation_error_deg_median"] == pytest.approx(0.0, abs=1e-2)

    class Turned(Fake):  # the truth with its rotation turned 2 degrees further about the y axis
        def forward(self, b):
            out = super().forward(b)
            a = math.radians(2.0)
            turn = torch.tensor([[math.cos(a), 0.0, math.sin(a)], [0.0, 1.0, 0.0], [-math.sin(a), 0.0, math.cos(a)]])
            out.T_ctx_tgt[..., :3, :3] = turn @ out.T_ctx_tgt[..., :3, :3]
            return out

    turned = probe.geometry_fit(Turned(True), [batch], torch.device("cpu"))
    assert turned["rotation_error_deg_median"] == pytest.approx(2.0, abs=1e-2)
    assert good["translation_direction_error_deg_median"] == pytest.approx(0.0, abs=1e-3)

    class Veered(Fake):  # the true translation turned 3 degrees about an axis across it
        def forward(self, b):
            out = super().forward(b)
            t = out.T_ctx_tgt[..., :3, 3].double()
            across = torch.linalg.cross(t, torch.tensor([0.3, 1.0, 0.2], dtype=torch.float64).expand_as(t))
            across = across / across.norm(dim=-1, keepdim=True)
            a = math.radians(3.0)  # Rodrigues for a vector perpendicular to the axis
            veered = t * math.cos(a) + torch.linalg.cross(across, t) * math.sin(a)
            out.T_ctx_tgt[..., :3, 3] = veered.float()
            return out

    veered = probe.geometry_fit(Veered(True), [batch], torch.device("cpu"))
    assert veered["translation_direction_error_deg_median"] == pytest.approx(3.0, abs=1e-2)
    assert veered["translation_direction_error_deg_tail"]["max"] == pytest.approx(3.0, abs=1e-2)
    assert turned["rotation_error_deg_tail"]["p90"] == pytest.approx(2.0, abs=1e-2)
    assert veered["rotation_error_deg_median"] == pytest.approx(0.0, abs=1e-2)
    frames = turned["frames"]  # per frame of the matching context
    assert len(frames["rotation_error_deg"]) == len(frames["decoded_abs_rel"]) == batch.batch_size
    assert all(v == pytest.approx(2.0, abs=1e-2) for v in frames["rotation_error_deg"])
    assert all(v == pytest.approx(0.0, abs=1e-6) for v in good["frames"]["decoded_abs_rel"])  # the truth itself

    assert probe._spearman([1.0, 2.0, 3.0, 4.0], [0.1, 0.2, 0.4, 0.3]) == pytest.approx(0.8)
    assert probe._spearman([1.0, float("nan")], [1.0, 2.0]) is None
    report = probe.frames_report({"rotation_error_deg": [float(i) for i in range(20)], "direction_error_deg": [0.0] * 20,
                                   "decoded_abs_rel": [0.1] * 18 + [0.9, 0.9], "teacher_abs_rel": [0.1] * 20})  # fmt: skip
    assert report["decoded_abs_rel_worst_rotation_tenth"] == 0.9 and report["decoded_abs_rel_other_frames"] == 0.1

    # Per band of true parallax (the evaluation's one context, t-1; a second one that saw a
    # paused camera would explain every pixel): the truth's own warp ties with itself, and beats
    # a far depth with a camera that hardly moves wherever the true parallax is large.
    cfg = load_config(BENCHMARKS.parent / "configs" / "tiny.yaml",
                      ["data.synthetic.frames_per_sequence=5", "data.synthetic.num_boxes=2", "data.context_offsets=[-1]"])  # fmt: skip
    batch = collate_frames([build_dataset(cfg.data, "train")[i] for i in (1, 2)])
    good = probe.photometric_by_parallax(Fake(True), [batch], torch.device("cpu"))
    assert len(good["pixels"]) == len(good["bands"]) == 5 and sum(good["pixels"]) > 0
    assert good["error"]["teacher"] == good["error"]["truth"] == good["error"]["context"]
    assert good["truth_below"]["teacher"] == [0.0] * 5  # never strictly below itself
    bad = probe.photometric_by_parallax(Fake(False), [batch], torch.device("cpu"))
    moving = [i for i, n in enumerate(bad["pixels"]) if n > 0 and bad["bands"][i][0] >= 1.0]
    assert moving and all(bad["truth_below"]["decoded"][i] > 0.5 for i in moving)
    assert all(bad["error"]["decoded"][i] > bad["error"]["truth"][i] for i in moving)


def test_true_pose_eval_swaps_in_the_true_pose_at_the_runs_scale(tmp_path: Path, capsys) -> None:
    from depthformer.config import load_config
    from depthformer.data.batch import collate_frames
    from depthformer.data.factory import build_dataset
    from depthformer.models.factory import build_model
    from depthformer.training.checkpoint import Checkpoint, save_checkpoint

    script = load_script("tools.true_pose_eval")
    cfg = load_config(BENCHMARKS.parent / "configs" / "tiny.yaml",
                      ["data.synthetic.frames_per_sequence=5", "data.synthetic.num_boxes=2",
                       "data.synthetic.val_seeds=[7]"])  # fmt: skip
    torch.manual_seed(0)
    model = build_model(cfg.model).eval()
    batch = collate_frames([build_dataset(cfg.data, "val")[i] for i in (0, 1)])
    own = model.predict_poses(batch.target, batch.contexts, batch.context_offsets)
    T_true = batch.T_ctx_tgt_gt
    for scale in ("predicted", "metric"):
        with script.TruePose(model, scale) as swap:
            model(batch)  # the hook remembers the batch
            got = swap.predict_poses(batch.target, batch.contexts, batch.context_offsets)
            assert model.predict_poses == swap.predict_poses
        assert torch.allclose(got[..., :3, :3], T_true[..., :3, :3])
        lengths, true_lengths = got[..., :3, 3].norm(dim=-1), T_true[..., :3, 3].norm(dim=-1)
        moved = true_lengths > script.STILL_TRANSLATION  # a still camera stays still
        expected = own[..., :3, 3].norm(dim=-1) * moved if scale == "predicted" else true_lengths
        assert torch.allclose(lengths, expected, rtol=1e-5) and moved.any()
        cosine = torch.nn.functional.cosine_similarity(got[..., :3, 3], T_true[..., :3, 3], dim=-1)
        assert torch.allclose(cosine[moved], torch.ones_like(cosine[moved]), atol=1e-5)
    for part in ("rotation", "translation"):  # one half of the true motion, the other the network's
        with script.TruePose(model, "predicted", part) as swap:
            model(batch)
            got = swap.predict_poses(batch.target, batch.contexts, batch.context_offsets)
        if part == "rotation":
            assert torch.allclose(got[..., :3, :3], T_true[..., :3, :3])
            assert torch.equal(got[..., :3, 3], own[..., :3, 3])
        else:
            assert torch.equal(got[..., :3, :3], own[..., :3, :3])
            cosine = torch.nn.functional.cosine_similarity(got[..., :3, 3], T_true[..., :3, 3], dim=-1)
            assert torch.allclose(cosine[moved], torch.ones_like(cosine[moved]), atol=1e-5)
    with pytest.raises(ValueError, match="part"):
        script.TruePose(model, "predicted", "scale")
    with script.TruePose(model, "metric", turn_deg=0.5) as swap:  # a yaw error on the true rotation
        model(batch)
        got = swap.predict_poses(batch.target, batch.contexts, batch.context_offsets)
    assert torch.equal(got[..., :3, 3], T_true[..., :3, 3].to(got))
    turn = got[..., :3, :3] @ T_true[..., :3, :3].transpose(-1, -2)
    assert torch.allclose(turn[..., 0, 2], torch.full_like(turn[..., 0, 2], math.sin(math.radians(0.5))), atol=1e-6)
    assert torch.allclose(turn[..., 1, 1], torch.ones_like(turn[..., 1, 1]), atol=1e-6)  # about y
    with script.TruePose(model, "metric", turn_deg=0.5, turn_axis="x") as swap:
        model(batch)
        got = swap.predict_poses(batch.target, batch.contexts, batch.context_offsets)
    turn = got[..., :3, :3] @ T_true[..., :3, :3].transpose(-1, -2)
    assert torch.allclose(turn[..., 0, 0], torch.ones_like(turn[..., 0, 0]), atol=1e-6)  # about x
    with pytest.raises(ValueError, match="turn_axis"):
        script.TruePose(model, "metric", turn_deg=1.0, turn_axis="w")
    assert model.predict_poses.__func__ is type(model).predict_poses  # restored
    assert not model._forward_pre_hooks
    path = save_checkpoint(tmp_path / "c.pt", Checkpoint(model.state_dict(), cfg, 2, 0, 0))
    report = script.main([str(path), "--batch-size", "2", "--by-parallax", "--split-motion",
                          "--out", str(tmp_path / "r.json")])
    assert set(report["true_rotation_only"]) == set(report["true_translation_only"]) == set(report["own_pose"])
    assert set(report["own_pose"]) == set(report["true_pose"]) and "high_response" in report["true_pose"]
    bands = report["true_pose_by_parallax"]
    assert len(bands["pixels"]) == len(bands["bands"]) == len(bands["abs_rel"]["teacher"]) and sum(bands["pixels"]) > 0
    assert bands["bands"][-1][1] is None  # open last band (JSON has no infinity)
    for share in (bands["a1"]["teacher"], bands["over_2x"]["teacher"]):
        assert all(0.0 <= v <= 1.0 for v in share)
    assert all(a + o <= 1.0 + 1e-9 for a, o in zip(bands["a1"]["decoded_s0"], bands["over_2x"]["decoded_s0"]))
    assert report["own_pose"]["teacher"] == report["true_pose"]["teacher"]  # the teacher sees no pose
    assert report["own_pose"]["teacher"]["median_scale"] > 0  # the protocol's truth / prediction factor
    floor = report["depth_floor"]
    assert floor["min_depth"] == cfg.model.min_depth and set(floor["own_pose"]) == set(report["own_pose"])
    for f in floor["own_pose"].values():
        assert 0.0 <= f["at_floor"] <= 1.0 and 0 < f["p01"] <= f["median"]
    assert "true pose" in capsys.readouterr().out


def test_floor_share_counts_the_raw_depth_at_the_floor() -> None:
    """Half the pixels at 0.12 m (within 1.5× of a 0.1 m floor), half at 10 m: a share of 0.5."""
    script = load_script("tools.true_pose_eval")
    depth = torch.cat([torch.full((1, 1, 2, 4), 0.12), torch.full((1, 1, 2, 4), 10.0)], dim=2)

    class Model(torch.nn.Module):
        def eval(self):
            return self

    class Batch:
        def to(self, device):
            return self

    original = script.predict_all_outputs
    script.predict_all_outputs = lambda model, batch: {"teacher": depth}
    try:
        got = script.floor_share(Model(), [(Batch(), None)] * 2, torch.device("cpu"), 0.1)
    finally:
        script.predict_all_outputs = original
    assert got["teacher"]["at_floor"] == 0.5 and got["teacher"]["median"] == pytest.approx(5.06)
    assert got["teacher"]["p01"] == pytest.approx(0.12)


def test_grid_parallax_is_the_depth_dependent_motion_in_grid_pixels() -> None:
    script = load_script("tools.true_pose_eval")
    K = torch.tensor([[100.0, 0.0, 10.0], [0.0, 100.0, 5.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    depth = torch.full((10, 20), 5.0, dtype=torch.float64)
    depth[0, 0] = 50.0
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = 0.2  # sideways: every pixel moves f·t/z image pixels, a quarter of that on the grid
    parallax = script.grid_parallax(depth, K, T)
    assert torch.allclose(parallax[1:], torch.full_like(parallax[1:], 100 * 0.2 / 5.0 / 4))
    assert parallax[0, 0].item() == pytest.approx(100 * 0.2 / 50.0 / 4)
    R = torch.eye(4, dtype=torch.float64)
    c, s = math.cos(0.1), math.sin(0.1)  # a turn of 0.1 rad about the vertical axis
    R[:3, :3] = torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)
    assert torch.allclose(script.grid_parallax(depth, K, R), torch.zeros_like(depth))  # rotation: no depth cue
    T[2, 3] = -10.0  # backwards past every point: behind the context camera
    assert torch.isinf(script.grid_parallax(depth, K, T)[1:]).all()


def test_ncu_attention_variants_and_raw_page() -> None:
    ncu = load_script("tools.ncu_attention")
    v = ncu.Variant.parse("bwd:bf16:pixels_bwd=2:precision=ieee")
    assert (v.kernel, v.dtype, v.overrides) == ("bwd", "bf16", (("pixels_bwd", 2), ("precision", "ieee")))
    assert ncu.Variant.parse(v.name) == v
    for bad in ("fwd", "fwd:fp16", "attn:bf16", "fwd:bf16:pixels=2", "fwd:bf16:pixels_fwd", "fwd:bf16:pixels_fwd=x"):
        with pytest.raises(ValueError):
            ncu.Variant.parse(bad)
    assert all(ncu.Variant.parse(text) for text in ncu.DEFAULT_VARIANTS)
    assert ncu.Variant.parse("cuda_bwd:bf16").kernel == "cuda_bwd"
    with pytest.raises(ValueError, match="Triton kernels only"):
        ncu.Variant.parse("cuda_fwd:bf16:pixels_fwd=2")
    stalled = "smsp__average_warps_issue_stalled_{}_per_issue_active.ratio"
    header = ["ID", "Kernel Name", "gpu__time_duration.sum", "sm__throughput.avg.pct_of_peak_sustained_elapsed",
              *(stalled.format(r) for r in ("long_scoreboard", "barrier", "not_selected"))]  # fmt: skip
    rows = [header, ["", "", "usecond", "%", "ratio", "ratio", "ratio"],
            ["0", "k", "700.5", "40.0", "1.0", "0.5", "0.1"], ["1", "k", "1,234.5", "41.5", "3.25", "0.75", "0.2"]]  # fmt: skip
    raw = "==PROF== Connected to process 1\n" + "\n".join(",".join(f'"{c}"' for c in row) for row in rows)
    assert ncu.kernel_metrics({"profiler__replayer_passes": "40", "gpu__time_duration.sum": "1 us"}) == {
        "gpu__time_duration.sum": "1 us"}
    launches = ncu.parse_raw_csv(raw)
    assert len(launches) == 2 and launches[1]["gpu__time_duration.sum"] == "1,234.5 usecond"
    summary = ncu.summarise(launches[-1])
    assert summary["duration_us"] == 1234.5 and summary["sm_pct"] == 41.5
    assert list(summary["stalls_per_issue"]) == ["long_scoreboard", "barrier", "not_selected"]
    sampled = ncu.summarise({"smsp__pcsamp_warps_issue_stalled_math_pipe_throttle": "40",
                             "smsp__pcsamp_warps_issue_stalled_wait": "90",
                             "smsp__pcsamp_warps_issue_stalled_wait_not_issued": "7"})  # fmt: skip
    assert sampled["stalls_per_issue"] == {"wait": 90.0, "math_pipe_throttle": 40.0}
    assert sampled["stall_metric"].startswith("smsp__pcsamp")
    assert ncu.summarise({"gpu__time_duration.sum": "2.5 msecond"})["duration_us"] == 2500.0
    # Nsight Compute 2025.3 (the GPU image's) abbreviates the unit: "482,464 ns".
    assert ncu.summarise({"gpu__time_duration.sum": "482,464 ns"})["duration_us"] == pytest.approx(482.464)
    with pytest.raises(ValueError, match="unknown time unit"):
        ncu.summarise({"gpu__time_duration.sum": "3 fortnight"})
    assert "long_scoreboard=3.25" in ncu.format_table({v.name: {"summary": summary}})
    with pytest.raises(SystemExit):
        ncu.parse_args(["--variants", "fwd:bf16:nope=1"])


def test_oracle_cost_volume_on_real_kitti_frames(tmp_path: Path, shared_data: Path) -> None:
    """``--kitti``: real frames, OXTS motion, Velodyne truth, Eigen protocol; one test line."""
    root = shared_data / "kitti_raw_mini"
    lines = tmp_path / "one.txt"
    lines.write_text((root / "test_files.txt").read_text().splitlines()[0] + "\n")
    argv = ["--kitti", str(root), "--kitti-lines", str(lines), "--height", "96", "--width", "320", "--bins", "16",
            "--scales", "1", "--out", str(tmp_path / "oracle.json")]  # fmt: skip
    record = load_script("tools.oracle_cost_volume").main(argv)
    assert record["protocol"]["garg_crop"] and "OXTS" in record["data"]["pose"]
    for row in record["results"]:
        assert row["frames"] == 1
        assert row["bin_floor"]["abs_rel"] < min(row["sad"]["abs_rel"], row["ssim"]["abs_rel"])


def test_ncu_attention_profile_runs_the_child_under_ncu(tmp_path: Path) -> None:
    """``profile`` with a stand-in for ncu that checks its command line and prints a raw page."""
    ncu = load_script("tools.ncu_attention")
    fake = tmp_path / "ncu"
    fake.write_text(
        "#!/bin/bash\n"
        'case "$*" in *"--clock-control none"*"--kernel-name regex:epipolar_attention_bwd_kernel"*'
        '"--child bwd_dattn:bf16:pixels_bwd=2"*) ;; *) echo "bad command: $*" >&2; exit 3;; esac\n'
        "echo '==PROF== Connected'\n"
        """echo '"ID","gpu__time_duration.sum","smsp__average_warps_issue_stalled_wait_per_issue_active.ratio"'\n"""
        """echo '"","usecond","ratio"'\n"""
        """echo '"0","2000.5","0.8"'\n"""
    )
    fake.chmod(0o755)
    variant = ncu.Variant.parse("bwd_dattn:bf16:pixels_bwd=2")
    record = ncu.profile(variant, str(fake), timeout=30)
    assert record["launches_profiled"] == 1
    assert record["summary"]["duration_us"] == 2000.5 and record["summary"]["stalls_per_issue"] == {"wait": 0.8}
    cuda = ncu.profile(ncu.Variant.parse("cuda_fwd:bf16"), str(fake), timeout=30)
    tail = " ".join(cuda["output_tail"])  # the fake refuses it, echoing the command line
    assert "--kernel-name regex:^attention_fwd_kernel" in tail and "--child cuda_fwd:bf16" in tail
    failed = ncu.profile(ncu.Variant.parse("fwd:fp32"), str(fake), timeout=30)
    assert "error" in failed and "bad command" in " ".join(failed["output_tail"])


def _register_record(fwd: dict[int, float], bwd: dict[int, tuple[float, float]]) -> dict:
    """A ``--launch-sweep registers`` record of one dtype: defaults first and last, caps between."""
    def row(overrides, f=None, b=None):
        out = {"overrides": overrides}
        if f is not None:
            out["forward"] = {"median_ms": f}
        if b is not None:
            out["backward"], out["backward_with_dattn"] = {"median_ms": b[0]}, {"median_ms": b[1]}
        return out

    runs = [row({}, 0.62, (1.60, 1.90))]
    runs += [row({"maxnreg_fwd": cap}, f=ms) for cap, ms in fwd.items()]
    runs += [row({"maxnreg_bwd": cap}, b=ms) for cap, ms in bwd.items()]
    runs += [row({}, 0.60, (1.62, 1.92))]
    return {"kernels": {"bf16": {"runs": runs}}}


def test_summarise_sweep_picks_only_overrides_that_beat_both_default_rows(tmp_path: Path, capsys) -> None:
    summarise = load_script("tools.summarise_sweep")
    # forward: 168 beats the better default (0.60) by 10 %; backward: 128 wins on 5 plain + 1 dattn
    record = _register_record({168: 0.54, 128: 0.70}, {168: (1.59, 1.89), 128: (1.40, 1.80)})
    picked, why = summarise.pick(record, "bf16", 0.03)
    assert picked == ["maxnreg_fwd=168", "maxnreg_bwd=128"] and len(why) == 2
    # within the margin of the faster default row: not picked
    record = _register_record({168: 0.59}, {168: (1.58, 1.88)})
    assert summarise.pick(record, "bf16", 0.03)[0] == []
    path = tmp_path / "r.json"
    path.write_text(json.dumps(_register_record({168: 0.5}, {})))
    assert summarise.main([str(path), "--pick", "bf16"]) == 0
    out, err = capsys.readouterr()
    assert out.strip() == "maxnreg_fwd=168" and "no configuration was timed" in err
    assert summarise.main([str(path)]) == 0 and 'bf16 {"maxnreg_fwd": 168} forward=0.500' in capsys.readouterr().out
    profiled = {**_register_record({}, {}), "profile": {"bf16": {"total_device_ms": 9.5, "top_kernels": [
        {"name": "epipolar_attention_fwd_kernel", "calls": 6, "self_device_ms_total": 1.857}]}}}  # fmt: skip
    profiled["kernels"]["bf16"]["runs"][0]["forward_no_attn"] = {"median_ms": 0.25}
    text = summarise.table(profiled)
    assert "forward_no_attn=0.250" in text and "profile bf16: total 9.5 ms; epipolar_attention_fwd_kernel 1.857 ms x6" in text
    assert summarise.main([str(path), "--pick", "fp32"]) == 1
    assert summarise.main([str(tmp_path / "missing.json")]) == 1
    # several keys of one kernel win together; a row that mixes both kernels is never picked
    record = _register_record({}, {})
    runs = record["kernels"]["bf16"]["runs"]
    runs.insert(1, {"overrides": {"num_warps_bwd": 8, "maxnreg_bwd": 128},
                    "backward": {"median_ms": 1.3}, "backward_with_dattn": {"median_ms": 1.7}})
    runs.insert(1, {"overrides": {"fuse_dots": 1}, "backward": {"median_ms": 1.5}, "backward_with_dattn": {"median_ms": 1.8}})
    runs.insert(1, {"overrides": {"block_d_fwd": 32, "maxnreg_bwd": 128}, "forward": {"median_ms": 0.1}})
    runs.insert(1, {"overrides": {"num_stages": 2}, "backward": {"median_ms": 0.1}, "backward_with_dattn": {"median_ms": 0.1}})
    assert summarise.pick(record, "bf16", 0.03)[0] == ["num_warps_bwd=8", "maxnreg_bwd=128"]


def test_bench_attention_compile_stats_count_graph_breaks() -> None:
    """The headline's ``compile_stats`` see a graph break (each one costs a CUDA-graph replay and
    host work per call: on torch 2.11 one per layer made the compiled stack host-bound)."""
    import torch._dynamo

    bench = load_script("bench_attention")

    def broken(x):
        x = x + 1
        torch._dynamo.graph_break()
        return x * 2

    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    torch.compile(broken, backend="eager")(torch.ones(3))
    stats = bench._compile_stats()
    assert stats["unique_graphs"] == 2 and sum(stats["graph_breaks"].values()) == 1
    timed = {m: {"median_ms": 1.0, "peak_mib": None} for m in ("forward", "forward_backward", "inference")}
    record = {"headline": {"runs": {"run_x": timed}, "vs_reference_fp32": {}, "compile_stats": {"run_x": stats}}}
    assert "run_x: 2 graphs compiled, 1 graph breaks" in bench.format_table(record)
    torch._dynamo.reset()


def test_bench_train_step_variants_and_tiny_cpu_run(tmp_path: Path) -> None:
    """Variant names map to config overrides (bad ones refused); a tiny CPU run writes the record,
    with the torch fp32 reference added when not asked for."""
    bench = load_script("bench_train_step")
    assert bench.variant_overrides("triton_bf16_tf32_compiled") == [
        "model.attention_backend=triton", "train.precision=bf16", "train.tf32=true", "train.compile=transformer",
    ]  # fmt: skip
    with pytest.raises(ValueError, match="expected"):
        bench.variant_overrides("triton_fp16")
    assert bench.variant_overrides("torch_fp32@2") == bench.variant_overrides("torch_fp32")
    out = tmp_path / "step.json"
    record = bench.main(["--tiny", "--device", "cpu", "--variants", "torch_fp32_tf32", "--reps", "1", "--warmup", "1",
                         "--out", str(out)])  # fmt: skip
    assert list(record["runs"]) == ["torch_fp32", "torch_fp32_tf32"]
    assert all(run["median_ms"] > 0 and math.isfinite(run["last_loss"]) for run in record["runs"].values())
    first = [run["first_loss"] for run in record["runs"].values()]  # the initial weights: one loss on the CPU
    assert first[0] == pytest.approx(first[1], rel=1e-5)
    assert json.loads(out.read_text())["shape"]["height"] == 64


def test_summarise_true_pose_counts_wins_level_runs_and_losses(tmp_path: Path, capsys) -> None:
    script = load_script("tools.summarise_true_pose")

    def record(decoded: float, teacher: float) -> dict:
        outputs = ("decoded_s0", "teacher", "high_response", "context", "sad_argmin", "ssim_argmin")
        own = {o: {"abs_rel": 1.0, "a1": 0.5} for o in outputs}
        own["decoded_s0"], own["teacher"] = {"abs_rel": decoded, "a1": 0.6}, {"abs_rel": teacher, "a1": 0.5}
        bands = {"bands": [[0.0, 4.0], [4.0, None]], "pixels": [3, 1],
                 "abs_rel": {"decoded_s0": [0.1, decoded], "teacher": [0.2, teacher]}}
        return {"benchmark": "true_pose_eval", "step": 10, "frames": 2, "own_pose": own,
                "true_pose": {"decoded_s0": {"abs_rel": 0.25}}, "true_pose_by_parallax": bands}

    paths = []
    for name, (decoded, teacher) in {"win": (0.3, 0.4), "level": (0.399, 0.4), "loss": (0.5, 0.4)}.items():
        paths.append(tmp_path / f"{name}_s0_true_pose.json")
        paths[-1].write_text(json.dumps(record(decoded, teacher)))
    summary = script.main([*map(str, paths), "--out", str(tmp_path / "s.json")])
    total = summary["overall"]
    assert (total["beat_teacher"], total["level_with_teacher"], total["behind_teacher"]) == (1, 1, 1)
    assert [r["name"] for r in summary["rows"]] == ["win_s0", "level_s0", "loss_s0"]
    assert summary["rows"][0]["gain"] == pytest.approx(-0.25)
    assert total["gain_of_means"] == pytest.approx(1.199 / 1.2 - 1)
    assert summary["rows"][0]["largest_band"]["pixel_share"] == pytest.approx(0.25)
    assert json.loads((tmp_path / "s.json").read_text())["overall"] == total
    out = capsys.readouterr().out
    assert "| win_s0 | 10 | 0.300 / 0.600 | 0.400 / 0.500 | -25.0 % |" in out and "≥ 4 grid px" in out
    wrong = tmp_path / "other.json"
    wrong.write_text(json.dumps({"benchmark": "synthetic_depth"}))
    with pytest.raises(SystemExit):
        script.main([str(wrong)])


def test_bench_train_step_budget_variants_and_the_memory_ablation_rows(tmp_path: Path) -> None:
    """``_budget{GB|none}`` sets the candidate stack's budget; the ablation varies one factor at a
    time from the paper's model, which appears once; a tiny CPU run records the ablation."""
    bench = load_script("bench_train_step")
    assert bench.variant_overrides("triton_fp32_budget0.5")[-1] == "model.memory_budget_gb=0.5"
    assert bench.variant_overrides("triton_bf16_tf32_budgetnone")[-1] == "model.memory_budget_gb=null"
    with pytest.raises(ValueError, match="expected"):
        bench.variant_overrides("triton_fp32_budget")
    rows = bench.ablation_rows()
    assert len(rows) == 4 + 4 + 3 - 2 and rows.count({"bins": 128, "channels": 128, "layers": 6}) == 1
    assert {row["bins"] for row in rows} == {16, 48, 96, 128} and {row["layers"] for row in rows} == {2, 4, 6}
    out = tmp_path / "ablation.json"
    record = bench.main([
        "--tiny", "--device", "cpu", "--skip-steps", "--ablation", "--ablation-variants", "torch_fp32",
        "--ablation-default", "8", "16", "2", "--set", "train.batch_size=1", "--out", str(out),
    ])  # fmt: skip
    assert record["runs"] == {}
    (row,) = json.loads(out.read_text())["ablation"]["runs"]["torch_fp32"]
    assert row["bins"] == 8 and row["train_gib"] is None and row["chunk_pixels"] > 0  # memory: CUDA only
    plotted = json.loads(out.read_text())["ablation"]["plot"]  # a figure, or why there is none
    assert plotted == str(out.with_suffix(".png")) or "matplotlib" in plotted["error"]


def test_memory_ablation_figure_takes_each_factor_alone_from_the_default() -> None:
    """Each factor's line holds the rows that vary it alone (the default model on all three), in
    order of its value; a failed row is a gap."""
    plot = load_script("tools.plot_memory_ablation")
    default = {"bins": 128, "channels": 128, "layers": 6}
    rows = [{**default, "bins": 16}, {**default, "channels": 48}, dict(default), {**default, "layers": 2},
            {**default, "bins": 48}]
    runs = {"a": [{**r, "train_gib": r["bins"] / 16 + r["channels"] / 128 + r["layers"], "test_gib": 1.0}
                  for r in rows]}
    runs["a"][1] = {**runs["a"][1], "error": "out of memory", "train_gib": None, "test_gib": None}
    series = plot.factor_series(runs)
    assert series["bins"]["a"]["x"] == [16, 48, 128]
    assert series["bins"]["a"]["train_gib"] == [8.0, 10.0, 15.0]
    assert series["channels"]["a"]["x"] == [48, 128] and series["channels"]["a"]["train_gib"][0] is None
    assert series["channels"]["a"]["failed"] == [True, False]
    assert series["layers"]["a"]["x"] == [2, 6]
    with pytest.raises(SystemExit, match="no memory ablation"):
        plot.plot({"runs": {}}, Path("unused.png"))


def test_profile_step_tiny_on_cpu_attributes_time_and_saved_memory(tmp_path: Path, capsys) -> None:
    """Every region is timed; the unchunked candidate stack keeps its layers' activations for the
    backward, the chunked one (recomputed) keeps none of them."""
    profile = load_script("tools.profile_step")
    out = tmp_path / "profile.json"
    record = profile.main([
        "--tiny", "--device", "cpu", "--variants", "torch_fp32_budgetnone", "torch_fp32_budget0.001",
        "--set", "train.batch_size=1", "--reps", "1", "--warmup", "0", "--out", str(out),
        "--commit", "abc123",
    ])  # fmt: skip
    assert json.loads(out.read_text()) == json.loads(json.dumps(record))
    assert record["environment"]["commit"] == "abc123" and record["environment"]["card"] == "cpu"
    whole, chunked = record["runs"]["torch_fp32_budgetnone"], record["runs"]["torch_fp32_budget0.001"]
    assert whole["chunk_pixels"] is None and 0 < chunked["chunk_pixels"] < record["shape"]["P"]
    expected = {
        "matching", "transformer", "transformer.layer0.cross_attention", "transformer.layer1.cross_attention",
        "transformer.layer0.candidate_self_attention", "context_adjustment", "depth_net", "teacher",
        "pose_net", "loss", "loss.volume_photometric", "optimiser",
    }  # fmt: skip
    for run in (whole, chunked):
        assert expected <= set(run["regions"])
        # D̂_H, D̂_C, the multi-frame and the teacher's 4 scales
        assert sum(name.startswith("loss.photometric.") for name in run["regions"]) == 10
        for name in ("matching", "depth_net", "teacher", "pose_net"):
            assert run["regions"][name]["forward_ms"] > 0 and run["regions"][name]["backward_ms"] > 0, name
            assert run["regions"][name]["saved_mib"] > 0, name
        assert 0 < run["regions"]["depth_net"]["share"] < 1 and run["peak_mib"] is None
        assert run["backward_attributed"] and run["backward_nodes_timed"] > 100
        attributed = sum(r["backward_ms"] for r in run["regions"].values())
        assert 0 < attributed <= run["backward_total_ms"] < run["profiled_step_ms"]
    stack = ("transformer.layer0.cross_attention", "transformer.layer0.candidate_self_attention")
    assert all(whole["regions"][name]["saved_mib"] > 0 for name in stack)
    assert all(chunked["regions"][name]["saved_mib"] == 0 for name in stack)
    assert chunked["regions"]["transformer.layer0.candidate_self_attention"]["recompute_forward_ms"] > 0
    assert "depth_net" in capsys.readouterr().out


def test_data_throughput_times_loading_and_the_loader(kitti_fixture: Path, tmp_path: Path, capsys) -> None:
    split = tmp_path / "train.txt"
    split.write_text("2011_09_26/2011_09_26_drive_0013_sync 0000000100 l\n")
    argv = ["--set", f"data.root={kitti_fixture}", f"data.split={split}", "--workers", "0", "--batches", "2",
            "--samples", "1", "--out", str(tmp_path / "data.json")]  # fmt: skip
    record = load_script("tools.data_throughput").main(argv)
    assert record["dataset"] == "KittiRawDataset" and record["samples_in_split"] == 1
    assert record["per_sample"]["load_ms"] > 0 and record["per_sample"]["augment_ms"] > 0
    assert [row["workers"] for row in record["loader"]] == [0] and record["loader"][0]["first_batch_s"] > 0
    assert json.loads((tmp_path / "data.json").read_text())["per_sample"] == record["per_sample"]
    assert "samples/s" in capsys.readouterr().out


def test_layout_probe_scores_the_truth_one_and_the_layout_zero() -> None:
    """r is 1 for the truth, about 0 for a frame-independent layout; the layout baselines score
    another frame's truth and the per-pixel prior, which are exact for a static scene."""
    from depthformer.config import EvalConfig

    probe = load_script("tools.probe_layout")
    protocol = EvalConfig(min_depth=1e-3, max_depth=80.0, median_scaling=True, garg_crop=False)
    rng = np.random.default_rng(0)
    layout = np.linspace(5.0, 60.0, 12)[:, None] * np.ones((1, 16))
    gts = layout[None] * np.exp(0.3 * rng.standard_normal((20, 12, 16)))  # each frame departs from the layout
    gts[:, 0, :3] = 0.0  # no measurement
    assert probe.frame_specific_r(np.where(gts > 0, gts, 7.0) * 2.0, gts, protocol) > 0.999  # scale is free
    assert abs(probe.frame_specific_r(np.repeat(layout[None], 20, 0), gts, protocol)) < 0.05
    noisy = gts * np.exp(0.3 * rng.standard_normal(gts.shape))
    assert 0.4 < probe.frame_specific_r(np.where(gts > 0, noisy, 7.0), gts, protocol) < 0.9
    static = np.repeat(layout[None], 20, 0)
    partner = [(i + 3) % 20 for i in range(20)]
    exact = probe.layout_baselines(static, partner, protocol)
    assert exact["other_frame_truth"] < 1e-9 and exact["layout_prior"] < 1e-9
    varied = probe.layout_baselines(gts, partner, protocol)
    assert 0.1 < varied["other_frame_truth"] and 0.05 < varied["layout_prior"] < varied["other_frame_truth"]


def test_layout_probe_runs_on_a_tiny_checkpoint(tmp_path: Path) -> None:
    from depthformer.config import load_config
    from depthformer.models.factory import build_model
    from depthformer.training.checkpoint import Checkpoint, save_checkpoint

    cfg = load_config(BENCHMARKS.parent / "configs" / "tiny.yaml",
                      ["data.synthetic.frames_per_sequence=9", "data.synthetic.num_boxes=2",
                       "data.synthetic.val_seeds=[7]"])  # fmt: skip
    torch.manual_seed(0)
    path = save_checkpoint(tmp_path / "m.pt", Checkpoint(build_model(cfg.model).state_dict(), cfg, 3, 0, 0))
    report = load_script("tools.probe_layout").main([str(path), "--batch-size", "3", "--out", str(tmp_path / "l.json")])
    assert set(report["frame_specific_r"]) == {"decoded_s0", "teacher", "context", "high_response", "ssim_argmin"}
    assert all(-1.0 <= r <= 1.0 for r in report["frame_specific_r"].values())
    assert report["layout_baselines"]["other_frame_truth"] > 0
    assert json.loads((tmp_path / "l.json").read_text())["step"] == 3


def test_layout_baselines_of_a_config_need_no_checkpoint(tmp_path: Path) -> None:
    probe = load_script("tools.probe_layout")
    config = str(BENCHMARKS.parent / "configs" / "tiny.yaml")
    report = probe.main([config, "--set", "data.synthetic.frames_per_sequence=9", "--set", "data.synthetic.val_seeds=[7]",
                         "--out", str(tmp_path / "b.json")])  # fmt: skip
    assert report["frames"] > 0 and "frame_specific_r" not in report
    assert 0 < report["layout_baselines"]["layout_prior"] < 1
    assert json.loads((tmp_path / "b.json").read_text())["layout_baselines"] == report["layout_baselines"]


def test_layout_code_control_decodes_without_the_volume(tmp_path: Path) -> None:
    """The control trains a learnt layout in the volume's place: the decoder then ignores every
    edit of the volume, and the layout parameter is trained and saved."""
    control = load_script("tools.layout_code")
    out = tmp_path / "out"
    frames = ["--set", "data.synthetic.train_seeds=[0]", "--set", "data.synthetic.val_seeds=[7]",
              "--set", "data.synthetic.frames_per_sequence=3"]  # fmt: skip
    control.main(["--grid", "16x48", *TINY_RUN, *frames, "--out", str(out), "--name", "lc",
                  "--cache", str(tmp_path / "cache"), "--run-dir", str(tmp_path / "run")])  # fmt: skip
    record = json.loads((out / "lc.json").read_text())
    assert len({v["abs_rel"] for v in record["volume_use"]["decoded"].values()}) == 1
    state = torch.load(tmp_path / "run" / "checkpoints" / "last.pt", weights_only=False)["model"]
    logits = next(v for k, v in state.items() if k.endswith("layout_logits"))
    assert logits.shape[1:] == (16, 16, 48) and logits.abs().max() > 0  # trained from zeros
    from depthformer.models.depth_net import DepthNet

    assert not hasattr(DepthNet(num_bins=4), "layout_logits")  # the patch is undone
    with control.layout_in_place_of_volume((8, 10)):  # another frame size: the layout is resized
        net = DepthNet(num_bins=4)
        assert len(net(torch.rand(2, 3, 64, 96), torch.rand(2, 4, 16, 24))) == 4


def test_adam_step_floor_of_pure_noise_and_of_a_constant_gradient() -> None:
    floor = load_script("tools.adam_step_floor")
    noise = floor.median_step_ratio(0.0, steps=300, elements=4000)
    assert 0.12 < noise < 0.19, noise  # √((1−β₁)/(1+β₁)) · 0.674 ≈ 0.155 for Gaussian noise
    assert floor.median_step_ratio(0.5, steps=300, elements=4000) > noise + 0.2
    assert floor.median_step_ratio(100.0, steps=50, elements=100) > 0.99
    with pytest.raises(ValueError, match="steps"):
        floor.median_step_ratio(0.0, steps=0)


def test_run_seeds_plans_variants_and_controls_and_runs_them_side_by_side(tmp_path: Path) -> None:
    """Each variant and control at each seed, named NAME_sS, the common arguments first; a tiny
    CPU run of one variant and one control writes both records, their logs, the summary and the
    archive."""
    many = load_script("run_seeds")
    runs = many.plan_runs(["base=", "v=--set loss.volume_hints=1"], ["lc="], [0, 3], ["--steps", "2"], "16x48")
    assert [r.name for r in runs] == ["base_s0", "base_s3", "v_s0", "v_s3", "lc_s0", "lc_s3"]
    assert runs[3].args == ("--steps", "2", "--set", "train.seed=3", "--set", "loss.volume_hints=1")
    assert runs[4].module == "benchmarks.tools.layout_code" and runs[4].args[:2] == ("--grid", "16x48")
    for bad in (["=x"], ["a b=1"], ["novalue"]):
        with pytest.raises(ValueError, match="NAME=ARGS"):
            many.plan_runs(bad, [], [0], [], None)
    with pytest.raises(ValueError, match="--grid"):
        many.plan_runs([], ["lc="], [0], [], None)
    with pytest.raises(ValueError, match="twice"):
        many.plan_runs(["a=", "a=--set x=1"], [], [0], [], None)
    assert many.config_args(["--steps", "2", "--config", "c.yaml"]) == ["--config", "c.yaml"]

    out = tmp_path / "out"
    frames = ["--set", "data.synthetic.train_seeds=[0]", "--set", "data.synthetic.val_seeds=[7]",
              "--set", "data.synthetic.frames_per_sequence=3"]  # fmt: skip
    summary = many.main(["--out", str(out), "--variant", "base=", "--control", "lc=", "--grid", "16x48",
                         "--parallel", "2", "--render-processes", "1", "--tar", str(out / "r.tgz"),
                         "--", *TINY_RUN, *frames])  # fmt: skip
    assert summary["exit_codes"] == {"base_s0": 0, "lc_s0": 0}
    assert summary["records"] == ["base_s0.json", "lc_s0.json"]
    assert (out / "base_s0_metrics.jsonl").read_text().strip() and "| base_s0 |" in (out / "summary.md").read_text()
    import tarfile

    with tarfile.open(out / "r.tgz") as archive:
        assert {"base_s0.json", "lc_s0.json", "summary.md", "base_s0.log"} <= set(archive.getnames())

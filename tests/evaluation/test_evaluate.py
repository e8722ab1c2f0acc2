"""depthformer evaluate end to end: a briefly trained tiny model on synthetic scenes and on the
real KITTI frames, every output in the table and the JSON, and bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from depthformer.cli import EXIT_INPUT_ERROR, main
from depthformer.config import config_from_dict, config_to_dict
from depthformer.errors import InputError
from depthformer.evaluation.export_gt import export_ground_truth, save_ground_truth
from depthformer.evaluation.loading import load_model
from depthformer.training.checkpoint import load_checkpoint, save_checkpoint

OUTPUTS = ("decoded_s0", "decoded_s1", "decoded_s2", "decoded_s3", "high_response", "context",
           "sad_argmin", "ssim_argmin", "teacher")
METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def _error_line(capsys) -> str:
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in lines[0], lines
    return lines[0]


@pytest.fixture(scope="module")
def synthetic_report(tiny_checkpoint, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "metrics.json"
    code = main(["evaluate", "--checkpoint", str(tiny_checkpoint), "--split", "synthetic", "--out", str(out),
                 "--device", "cpu"])
    return code, out


def test_synthetic_evaluation_reports_every_output(synthetic_report, capsys):
    code, out = synthetic_report
    assert code == 0
    report = json.loads(out.read_text())
    assert report["split"] == "synthetic" and report["num_images"] == 4  # 5 frames, the first has no t−1
    assert report["protocol"] == {"min_depth": 1e-3, "max_depth": 80.0, "garg_crop": False,
                                  "median_scaling": True, "post_process": False}
    assert tuple(report["metrics"]) == OUTPUTS
    for name in OUTPUTS:
        values = report["metrics"][name]
        assert tuple(values) == METRICS and all(np.isfinite(v) for v in values.values())
        assert 0.0 <= values["a1"] <= values["a2"] <= values["a3"] <= 1.0
        assert report["median_scale_mean"][name] > 0


def test_table_post_processing_and_flags(synthetic_report, tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "pp.json"
    assert main(["evaluate", "--checkpoint", str(tiny_checkpoint), "--split", "synthetic", "--out", str(out),
                 "--post-process", "--skip-bad-samples", "--batch-size", "4", "--set", "eval.min_depth=0.01",
                 "--device", "cpu"]) == 0
    printed = capsys.readouterr().out
    assert "flip post-processing on" in printed and "AbsRel" in printed and f"metrics: {out}" in printed
    for name in OUTPUTS:
        assert any(line.startswith(name) for line in printed.splitlines()), name
    report = json.loads(out.read_text())
    assert report["protocol"]["post_process"] and report["config"]["data"]["skip_bad_samples"]
    assert report["protocol"]["min_depth"] == 0.01 and not report["protocol"]["garg_crop"]  # --set beats the preset
    plain = json.loads(synthetic_report[1].read_text())["metrics"]
    assert any(report["metrics"][k]["abs_rel"] != plain[k]["abs_rel"] for k in OUTPUTS)


def test_real_kitti_frames_with_exported_velodyne_ground_truth(kitti_fixture, tiny_checkpoint, tmp_path, capsys):
    root = kitti_fixture
    lines = root / "test_files.txt"  # one frame with its Velodyne scan
    gt = save_ground_truth(export_ground_truth(root, "eigen", lines), tmp_path / "gt.npz")
    out = tmp_path / "kitti.json"
    argv = ["evaluate", "--checkpoint", str(tiny_checkpoint), "--split", "eigen", "--data", str(root),
            "--split-file", str(lines), "--out", str(out), "--device", "cpu"]
    assert main([*argv, "--gt", str(gt)]) == 0
    report = json.loads(out.read_text())
    assert report["num_images"] == 1 and report["protocol"]["garg_crop"] and set(report["metrics"]) == set(OUTPUTS)
    capsys.readouterr()
    # Without --gt the eigen split says how to make it; a file of another split is refused.
    assert main(argv) == EXIT_INPUT_ERROR and "export-gt" in _error_line(capsys)
    twice = tmp_path / "twice.txt"
    twice.write_text(lines.read_text() * 2)
    other = save_ground_truth(export_ground_truth(root, "eigen", twice), tmp_path / "twice.npz")
    assert main([*argv, "--gt", str(other)]) == EXIT_INPUT_ERROR
    assert "twice.npz" in _error_line(capsys)


def _retargeted(checkpoint, tmp_path, **model_changes):
    """A copy of the checkpoint whose saved config is changed (its weights no longer fit)."""
    ckpt = load_checkpoint(checkpoint)
    values = config_to_dict(ckpt.config)  # the weights stay those of the tiny config
    values["model"].update(model_changes)
    ckpt.config = config_from_dict(values)
    return save_checkpoint(tmp_path / "other_config.pt", ckpt)


def test_checkpoint_of_another_config_is_refused(tiny_checkpoint, tmp_path, capsys):
    other = _retargeted(tiny_checkpoint, tmp_path, num_bins=8)
    with pytest.raises(InputError, match="other_config.pt: weights do not fit"):
        load_model(other, torch.device("cpu"))
    assert main(["evaluate", "--checkpoint", str(other), "--split", "synthetic", "--out", str(tmp_path / "m.json")]) \
        == EXIT_INPUT_ERROR
    assert "other_config.pt" in _error_line(capsys)
    assert not (tmp_path / "m.json").exists()
    with pytest.raises(InputError, match="weights do not fit"):
        load_model(tiny_checkpoint, torch.device("cpu"), overrides=["model.matching_channels=32"])


def test_checkpoint_of_another_version_is_refused(tmp_path, capsys):
    old = tmp_path / "v0.pt"
    torch.save({"format": 0, "model": {}}, old)
    assert main(["evaluate", "--checkpoint", str(old), "--split", "synthetic"]) == EXIT_INPUT_ERROR
    assert "v0.pt" in _error_line(capsys)
    unknown = tmp_path / "future.pt"
    torch.save({"format": 1, "model": {}, "config": {"model": {"warp_drive": True}}, "step": 0, "epoch": 0,
                "epoch_batch": 0}, unknown)
    with pytest.raises(InputError, match="future.pt.*warp_drive"):
        load_model(unknown, torch.device("cpu"))


def test_real_ddad_scene(shared_data, tiny_checkpoint):
    from depthformer.evaluation.evaluate import run_evaluation

    result, report = run_evaluation(tiny_checkpoint, "ddad", data_root=shared_data / "ddad_sample", out=None, device="cpu")
    assert report["protocol"]["max_depth"] == 200.0 and not report["protocol"]["garg_crop"]
    assert result.num_images == 2 and set(result.metrics) == set(OUTPUTS)  # 3 samples, the first has no t−1


def test_folder_of_frames_with_a_ground_truth_file(synthetic_frames, tiny_checkpoint, tmp_path, capsys):
    import shutil

    folder, K, _, depths = synthetic_frames
    frames = tmp_path / "frames"
    shutil.copytree(folder, frames)
    (frames / "intrinsics.txt").write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    gt = tmp_path / "gt.npz"
    np.savez(gt, data=depths)
    out = tmp_path / "folder.json"
    argv = ["evaluate", "--checkpoint", str(tiny_checkpoint), "--split", "folder", "--data", str(frames),
            "--out", str(out), "--device", "cpu"]
    assert main([*argv, "--gt", str(gt)]) == 0
    report = json.loads(out.read_text())
    assert report["num_images"] == 4 and set(report["metrics"]) == set(OUTPUTS)
    capsys.readouterr()
    assert main(argv) == EXIT_INPUT_ERROR and "--gt" in _error_line(capsys)


def test_bf16_evaluation_is_close_to_fp32(synthetic_report, tiny_checkpoint):
    from depthformer.evaluation.evaluate import run_evaluation

    fp32 = json.loads(synthetic_report[1].read_text())
    _, bf16 = run_evaluation(tiny_checkpoint, "synthetic", out=None, device="cpu", precision="bf16")
    assert fp32["precision"] == "fp32" and bf16["precision"] == "bf16"
    for name in ("decoded_s0", "teacher"):
        assert bf16["metrics"][name]["abs_rel"] != fp32["metrics"][name]["abs_rel"], name  # it ran in bf16
        assert bf16["metrics"][name]["abs_rel"] == pytest.approx(fp32["metrics"][name]["abs_rel"], rel=0.05), name


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
def test_gpu_evaluation_matches_cpu(synthetic_report, tiny_checkpoint):
    from depthformer.evaluation.evaluate import run_evaluation

    cpu = json.loads(synthetic_report[1].read_text())["metrics"]
    _, gpu = run_evaluation(tiny_checkpoint, "synthetic", out=None, device="cuda")
    assert set(gpu["metrics"]) == set(OUTPUTS) and gpu["device"].startswith("cuda")
    for name in ("decoded_s0", "teacher"):  # continuous outputs; arg-max ones may flip a bin on near-ties
        assert gpu["metrics"][name]["abs_rel"] == pytest.approx(cpu[name]["abs_rel"], rel=1e-2, abs=1e-3), name

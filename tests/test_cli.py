"""The command line: info runs, bad input gives one line naming the file/key and exit code 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from depthformer.cli import EXIT_INPUT_ERROR, main


def test_info_lists_versions_and_backends(capsys):
    assert main(["info"]) == 0
    out = capsys.readouterr().out
    for needle in ("torch", "triton", "extension", "torch   available", "DEPTHFORMER_"):
        assert needle in out


def test_missing_config_file(capsys, tmp_path):
    assert main(["train", "--config", str(tmp_path / "nope.yaml")]) == EXIT_INPUT_ERROR
    err = capsys.readouterr().err
    assert "nope.yaml" in err and "not found" in err and "Traceback" not in err


def test_bad_override_names_the_key(capsys):
    assert main(["train", "--set", "model.num_bins=lots"]) == EXIT_INPUT_ERROR
    assert "model.num_bins: expected an integer" in capsys.readouterr().err


def test_train_pretrained_weights_must_exist(capsys, tmp_path):
    missing = tmp_path / "1e5 weights.pth"  # a path YAML would read as a number, with a space
    config = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
    code = main(["train", "--config", str(config), "--pretrained", str(missing), "--run-dir", str(tmp_path / "run")])
    assert code == EXIT_INPUT_ERROR
    err = capsys.readouterr().err
    assert str(missing) in err and "not found" in err and "Traceback" not in err


def test_benchmark_lists_and_runs_the_scripts(capfd, tmp_path):
    assert main(["benchmark"]) == 0
    listed = capfd.readouterr().out
    assert "synthetic_depth" in listed and "Depth on synthetic scenes" in listed
    assert "tools.true_pose_eval" in listed  # the diagnostics of benchmarks/tools/ too
    assert "probe_common" not in listed and "depth_run" not in listed  # helper modules, no entry point
    record = tmp_path / "missing.json"
    assert main(["benchmark", "tools/summarise-sweep", str(record)]) == 1  # the script's own exit status
    assert "no record" in capfd.readouterr().err
    assert main(["benchmark", "summarise_depth", "--no-such-option"]) == 2  # the script's argparse error
    assert main(["benchmark", "no_such_script"]) == EXIT_INPUT_ERROR
    assert "available: " in capfd.readouterr().err


def test_benchmark_without_a_checkout_says_where_to_look(capsys, tmp_path, monkeypatch):
    monkeypatch.setenv("DEPTHFORMER_BENCHMARKS", str(tmp_path / "missing"))
    assert main(["benchmark", "--list"]) == EXIT_INPUT_ERROR
    assert "DEPTHFORMER_BENCHMARKS" in capsys.readouterr().err


def test_python_dash_m_entry_point():
    proc = subprocess.run([sys.executable, "-m", "depthformer", "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0
    for command in ("train", "evaluate", "predict", "export-gt", "benchmark", "demo", "info"):
        assert command in proc.stdout


@pytest.mark.slow
def test_demo_runs_end_to_end(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--steps", "2", "--set", "data.synthetic.train_seeds=[0]",
                 "--set", "data.synthetic.frames_per_sequence=6", "--set", "data.synthetic.val_seeds=[7]",
                 "--set", "data.synthetic.frames_per_sequence=6"]) == 0
    out = capsys.readouterr().out
    for name in ("decoded_s0", "high_response", "context", "sad_argmin", "ssim_argmin", "teacher", "abs_rel"):
        assert name in out
    assert (tmp_path / "metrics.json").is_file()
    assert len(list((tmp_path / "depth").glob("depth_*.png"))) == 4


def test_memory_budget_flag_sets_the_model_key(monkeypatch, tmp_path):
    """``--memory-budget GB`` is ``--set model.memory_budget_gb=GB`` (train, evaluate and predict)."""
    import depthformer.training.trainer as trainer

    seen = {}
    monkeypatch.setattr(trainer, "train", lambda cfg, **kwargs: seen.setdefault("cfg", cfg))
    config = Path(__file__).resolve().parents[1] / "configs" / "tiny.yaml"
    assert main(["train", "--config", str(config), "--memory-budget", "0.25", "--run-dir", str(tmp_path)]) == 0
    assert seen["cfg"].model.memory_budget_gb == 0.25


def test_cli_precisions_are_the_library_ones():
    from depthformer import cli, device

    assert cli.PRECISIONS == device.PRECISIONS

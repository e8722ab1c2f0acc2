"""Gradient-flow diagnostics: known answers for the RMS, the step ratio, the volume statistics
and the matching parallax, and their records in a training run's metrics.jsonl."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import torch
from torch import nn

from depthformer.config import load_config
from depthformer.training.diagnostics import (
    StepProbe,
    gradient_rms,
    matching_parallax,
    motion_errors,
    motion_statistics,
    module_groups,
    volume_statistics,
)
from depthformer.training.trainer import train

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


class _Two(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.matching = nn.Linear(2, 2)
        self.pose_net = nn.Linear(3, 1, bias=False)


def test_gradient_rms_counts_every_element():
    model = _Two()
    for p in model.matching.parameters():
        p.grad = torch.full_like(p, 2.0)
    model.pose_net.weight.grad = None
    rms = gradient_rms(module_groups(model))
    assert math.isclose(rms["matching"], 2.0, rel_tol=1e-6)
    assert rms["pose_net"] == 0.0
    model.matching.bias.grad = None  # 4 of 6 elements at 2: RMS 2·sqrt(4/6)
    assert math.isclose(gradient_rms(module_groups(model))["matching"], 2 * math.sqrt(4 / 6), rel_tol=1e-6)


def test_step_ratio_of_sgd_and_adam_on_a_tiny_gradient():
    model = _Two()
    groups = module_groups(model)
    for p in model.parameters():
        p.grad = torch.ones_like(p)
    sgd = torch.optim.SGD(model.parameters(), lr=0.5)
    probe = StepProbe(groups)
    sgd.step()
    assert probe.ratios(0.5) == pytest.approx({"matching": 1.0, "pose_net": 1.0})
    # Adam's first step is lr·g/(|g| + eps): a gradient 100x below eps moves it by ~1 %.
    adam = torch.optim.Adam(model.parameters(), lr=1e-3, eps=1e-8)
    for p in model.parameters():
        p.grad = torch.full_like(p, 1e-10)
    model.pose_net.weight.grad = None  # not reached by the loss: left out, reported as 0
    probe = StepProbe(groups)
    adam.step()
    ratios = probe.ratios(1e-3)
    assert ratios["matching"] == pytest.approx(1e-10 / (1e-10 + 1e-8), rel=1e-3)
    assert ratios["pose_net"] == 0.0


def test_volume_statistics_of_a_uniform_and_a_peaked_volume():
    D = 8
    valid = torch.ones(1, D, 2, 2, dtype=torch.bool)
    uniform = torch.full((1, D, 2, 2), 1 / D)
    stats = volume_statistics(uniform, torch.zeros(1, D, 2, 2), valid, threshold=0.2)
    assert stats.confidence_max == pytest.approx(1 / D) and stats.confident_fraction == 0.0
    assert stats.logit_spread == 0.0 and stats.uniform_confidence == 1 / D
    peaked = uniform.clone()
    peaked[0, :, 0, 0] = torch.eye(D)[3]
    logits = torch.zeros(1, D, 2, 2)
    logits[0, :, :, :] = torch.arange(D, dtype=torch.float)[:, None, None]  # std over bins sqrt(21/4)
    stats = volume_statistics(peaked, logits, valid, threshold=0.2)
    assert stats.confidence_max == 1.0 and stats.confident_fraction == 0.25
    assert stats.logit_spread == pytest.approx(math.sqrt((D * D - 1) / 12), rel=1e-5)


def test_matching_parallax_is_zero_without_translation_and_f_b_over_d_with_it():
    H, W, f = 16, 32, 40.0
    K = torch.tensor([[f, 0.0, W / 2 - 0.5], [0.0, f, H / 2 - 0.5], [0.0, 0.0, 1.0]])[None]
    depth = torch.full((1, 1, H, W), 5.0)
    T = torch.eye(4)[None].clone()
    assert matching_parallax(depth, K, T, (4, 8)) == pytest.approx(0.0, abs=1e-6)
    T[0, 0, 3] = 0.5  # a 0.5 m sideways baseline: f·b/d = 4 image px = 1 grid px at 1/4 scale
    assert matching_parallax(depth, K, T, (4, 8)) == pytest.approx(f * 0.5 / 5.0 / 4, rel=1e-4)


def test_training_logs_gradient_flow(tmp_path):
    cfg = load_config(CONFIGS / "tiny.yaml", [
        "data.synthetic.train_seeds=[0]", "data.synthetic.frames_per_sequence=4", "data.synthetic.num_boxes=2",
        "train.log_every=2", "train.max_steps=2", "loss.volume_photometric=1",
    ])  # fmt: skip
    train(cfg, tmp_path, device="cpu")
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records] == [2]
    record = records[0]
    for name in ("matching", "transformer", "context_adjustment", "depth_net", "teacher", "pose_net"):
        assert record[f"grad_rms/{name}"] > 0.0, name
        assert 0.0 < record[f"step_ratio/{name}"] < 2.0, name
    assert record["matching_parallax_px"] >= 0.0
    assert record["volume_photometric"] >= 0.0
    # synthetic frames carry the true motion: the predicted one is compared with it
    assert -1.0 <= record["pose_translation_cos"] <= 1.0
    assert record["pose_translation_ratio"] > 0.0


def _motion(t: tuple[float, float, float], yaw_deg: float = 0.0) -> torch.Tensor:
    T = torch.eye(4)
    a = math.radians(yaw_deg)
    T[0, 0], T[0, 2], T[2, 0], T[2, 2] = math.cos(a), math.sin(a), -math.sin(a), math.cos(a)
    T[:3, 3] = torch.tensor(t)
    return T


def test_motion_statistics_of_a_true_a_backward_and_a_still_motion():
    true = torch.stack([_motion((0.0, 0.0, -1.0)), _motion((0.0, 0.0, 1.0))]).unsqueeze(0)  # (1, 2, 4, 4)
    half = true.clone()
    half[..., :3, 3] *= 0.5
    expected = {"pose_translation_cos": 1.0, "pose_translation_ratio": 0.5}
    assert motion_statistics(half, true) == pytest.approx(expected)
    backward = true.clone()
    backward[..., :3, 3] *= -0.01
    assert motion_statistics(backward, true)["pose_translation_cos"] == pytest.approx(-1.0)
    assert motion_statistics(half, torch.eye(4).expand(1, 2, 4, 4)) == {}  # the camera stood still
    errors = motion_errors(_motion((1.0, 0.0, 1.0), 3.0), _motion((0.0, 0.0, 2.0)))
    cosine, ratio, angle, direction, moving = errors
    assert float(angle) == pytest.approx(3.0, abs=1e-4)
    assert float(direction) == pytest.approx(45.0, abs=1e-4)
    assert float(cosine) == pytest.approx(math.sqrt(0.5), abs=1e-6)
    assert float(ratio) == pytest.approx(math.sqrt(2.0) / 2.0, abs=1e-6)
    assert bool(moving)


def test_gradient_flow_tool_prints_the_table_for_a_config(tmp_path, capsys):
    from benchmarks.tools import gradient_flow

    out = tmp_path / "flow.json"
    record = gradient_flow.main([
        "--config", str(CONFIGS / "tiny.yaml"), "--set", "data.synthetic.train_seeds=[0]",
        "data.synthetic.frames_per_sequence=4", "data.synthetic.num_boxes=2", "--steps", "2", "--out", str(out),
    ])  # fmt: skip
    assert json.loads(out.read_text())["steps"] == 2
    first = record["first_step"]
    assert set(first["grad_rms"]) >= {"matching", "transformer", "depth_net", "transformer.cross.0"}
    assert first["grad_rms_cost_volume"] > 0 and 0.0 <= first["volume"]["confident_fraction"] <= 1.0
    assert set(record["last_step_ratio"]) >= {"matching", "transformer"}
    table = capsys.readouterr().out
    assert "| transformer |" in table and "matching parallax" in table


def test_translation_push_is_descent_along_the_true_direction():
    from benchmarks.tools.pose_gradient import translation_push

    T_true = torch.eye(4).repeat(2, 2, 1, 1)
    T_true[..., :3, 3] = torch.tensor([0.0, 0.0, 3.0])
    T_pred = torch.eye(4).repeat(2, 2, 1, 1).requires_grad_()
    toward = -(T_pred[..., 2, 3]).sum() / 4  # lower when the translation grows along +z
    assert translation_push(toward, T_pred, T_true) == pytest.approx(0.25)
    assert translation_push((T_pred[..., 2, 3] * 4).sum(), T_pred, T_true) == pytest.approx(-4.0)
    assert translation_push(T_pred[..., 0, 3].sum(), T_pred, T_true) == pytest.approx(0.0)  # sideways
    assert translation_push(torch.tensor(1.0), T_pred, T_true) is None


def test_pose_gradient_tool_reports_each_step(tmp_path):
    from benchmarks.tools import pose_gradient

    out = tmp_path / "pose.json"
    record = pose_gradient.main([
        "--config", str(CONFIGS / "tiny.yaml"), "--set", "data.synthetic.train_seeds=[0]",
        "data.synthetic.frames_per_sequence=8", "data.synthetic.num_boxes=2",
        "--steps", "2", "--out", str(out),
    ])  # fmt: skip
    assert [row["step"] for row in json.loads(out.read_text())["steps"]] == [0, 1]
    rows = [row for row in record["steps"] if row["cos"] is not None]
    assert rows, "no moving pair in two batches"
    for row in rows:
        assert -1.0 <= row["cos"] <= 1.0 and row["alpha"] > 0
        assert set(row["push"]) == {"decoded", "teacher", "high_response", "context", "consistency", "total"}
        assert row["push"]["decoded"] is not None and math.isfinite(row["push"]["total"])
        assert -1.0 <= row["depth_corr"] <= 1.0
        assert set(row["loss_at"]) == {"pred", "zero", "true"} and all(v >= 0 for v in row["loss_at"].values())


def test_depth_correlation_sees_scale_free_and_inverted_layouts():
    from benchmarks.tools.pose_gradient import depth_correlation

    gt = torch.rand(2, 1, 8, 12) * 30 + 1
    gt[0, 0, 0, 0] = 0  # invalid: ignored
    nearest = torch.nn.functional.interpolate(gt, size=(4, 6), mode="nearest")
    assert depth_correlation(3 * nearest.clamp_min(1), gt) == pytest.approx(1.0, abs=1e-5)
    assert depth_correlation(1 / nearest.clamp_min(1), gt) == pytest.approx(-1.0, abs=1e-5)


def test_motion_descent_points_toward_the_true_motion_with_the_true_depth(tmp_path):
    """With the true depth and half the true translation, the descent direction of the
    photometric loss lengthens the motion along the truth (positive cosine) in most pairs."""
    from benchmarks.tools import motion_descent

    out = tmp_path / "descent.json"
    record = motion_descent.main([
        "--config", str(CONFIGS / "tiny.yaml"), "--set", "data.synthetic.train_seeds=[0]",
        "data.synthetic.frames_per_sequence=16",
        "--eps", "0.5", "--depth", "true", "--samples", "3", "--out", str(out),
    ])  # fmt: skip
    assert json.loads(out.read_text())["samples"] == record["samples"] == 3
    rows = {row["pool"]: row for row in record["results"]}
    assert set(rows) == set(motion_descent.POOLS)
    assert all(-1.0 <= c <= 1.0 for row in rows.values() for c in row["cos"])
    assert rows[1]["fraction_forward"] >= 0.8 and rows[1]["mean_cos"] > 0.2

"""Tests of the LossWeights factory: every loss option reaches the objective."""

from __future__ import annotations

from dataclasses import fields

import pytest

from depthformer.config import LossConfig, load_config
from depthformer.losses.factory import NOT_LOSS_OPTIONS, TRAINER_OPTIONS, build_loss_weights
from depthformer.losses.objective import LossWeights


def test_loss_config_and_loss_weights_have_the_same_fields_and_defaults() -> None:
    """A switch added to one and not the other fails here, not silently in training."""
    config = {f.name: f.default for f in fields(LossConfig)}
    weights = {f.name: f.default for f in fields(LossWeights)}
    assert set(config) - set(TRAINER_OPTIONS) == set(weights) - set(NOT_LOSS_OPTIONS)
    for name in set(config) & set(weights):
        assert config[name] == weights[name], name


def test_every_shared_option_is_copied_not_left_at_its_default() -> None:
    switches = {
        "automask": "false", "use_teacher_mask": "false", "teacher_mask_confident_only": "true",
        "automask_multi": "false", "consistency_mean": "mask",
    }  # fmt: skip
    shared = {f.name for f in fields(LossWeights)} - set(NOT_LOSS_OPTIONS)
    numbers = {name: "3" for name in shared if name not in switches}
    numbers["ssim_alpha"] = "0.5"
    cfg = load_config(None, [f"loss.{k}={v}" for k, v in {**switches, **numbers}.items()])
    weights, default = build_loss_weights(cfg.loss, 0.25), LossWeights()
    assert weights.confidence_threshold == 0.25
    for name in sorted(shared):
        assert getattr(weights, name) != getattr(default, name), name


def test_a_value_the_objective_rejects_names_the_field() -> None:
    cfg = load_config(None, ["loss.teacher_ratio=0.5"])
    with pytest.raises(ValueError, match="teacher_ratio"):
        build_loss_weights(cfg.loss, 0.1)

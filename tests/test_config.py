"""Config loading: defaults, YAML differences, dotted overrides, errors naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from depthformer.config import Config, ConfigError, config_from_dict, config_to_dict, dump_config, load_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_defaults_are_the_paper_setting():
    cfg = Config()
    assert (cfg.data.height, cfg.data.width) == (192, 640)
    assert cfg.model.num_bins == 128 and cfg.model.matching_channels == 128
    assert cfg.model.attention_layers == 6 and cfg.model.attention_heads == 8
    assert cfg.model.self_attention == "candidates"
    assert (cfg.model.min_depth, cfg.model.max_depth) == (0.1, 100.0)
    assert cfg.model.confidence_threshold == 0.1 and cfg.model.high_response_radius == 1
    assert cfg.train.learning_rate == 2e-4 and cfg.train.epochs == 50 and cfg.train.lr_step_epochs == 20
    assert cfg.loss.ssim_alpha == 0.85 and cfg.loss.high_response == 0.5 and cfg.loss.smoothness == 1e-4


def test_tiny_yaml_and_overrides():
    cfg = load_config(CONFIGS / "tiny.yaml", ["model.num_bins=7", "train.grad_clip=1.5", "data.context_offsets=[-1]"])
    assert (cfg.data.height, cfg.data.width, cfg.model.matching_channels) == (64, 192, 16)
    assert cfg.model.num_bins == 7
    assert cfg.train.grad_clip == 1.5
    assert cfg.data.context_offsets == (-1,)
    assert cfg.model.attention_layers == 2
    # Unchanged keys keep their defaults.
    assert cfg.model.max_depth == 100.0


def test_int_is_accepted_for_float_but_not_the_reverse():
    assert load_config(None, ["train.learning_rate=1"]).train.learning_rate == 1.0
    with pytest.raises(ConfigError, match=r"model\.num_bins: expected an integer"):
        load_config(None, ["model.num_bins=1.5"])


@pytest.mark.parametrize(
    "override, message",
    [
        ("model.num_binz=3", r"model\.num_binz: unknown key"),
        ("modle.num_bins=3", r"modle: unknown key"),
        ("model.self_attention=full", r"model\.self_attention: expected one of"),
        ("train.deterministic=yes please", r"train\.deterministic: expected true/false"),
        ("data.context_offsets=3", r"data\.context_offsets: expected a list"),
        ("model", r"expected KEY=VALUE"),
    ],
)
def test_override_errors_name_the_key(override, message):
    with pytest.raises(ConfigError, match=message):
        load_config(None, [override])


def test_yaml_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model:\n  num_bins: many\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: model\.num_bins: expected an integer"):
        load_config(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.yaml")
    broken = tmp_path / "broken.yaml"
    broken.write_text("model: [unclosed\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_config(broken)


def test_optional_values_and_round_trip(tmp_path):
    cfg = load_config(None, ["model.attention_backend=torch", "train.max_steps=null"])
    assert cfg.model.attention_backend == "torch" and cfg.train.max_steps is None
    assert config_from_dict(config_to_dict(cfg)) == cfg
    dump_config(cfg, tmp_path / "resolved.yaml")
    assert load_config(tmp_path / "resolved.yaml") == cfg


def test_config_is_frozen():
    with pytest.raises(Exception):
        Config().model.num_bins = 3  # type: ignore[misc]


def test_tf32_is_off_unless_asked():
    """Exact fp32 products by default (PyTorch's own); ``train.tf32`` is a bool option."""
    assert Config().train.tf32 is False
    assert load_config(None, ["train.tf32=true"]).train.tf32 is True
    with pytest.raises(ConfigError):
        load_config(None, ["train.tf32=3"])

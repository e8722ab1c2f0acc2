"""Every recipe in ``configs/`` loads, and every one is documented with its command."""

from __future__ import annotations

from pathlib import Path

import pytest

from depthformer.config import load_config

ROOT = Path(__file__).resolve().parents[1]
RECIPES = sorted((ROOT / "configs").glob("*.yaml"))


def test_there_are_recipes() -> None:
    assert {p.name for p in RECIPES} >= {"tiny.yaml", "kitti.yaml", "synthetic_benchmark.yaml",
                                         "matcher_pretrain.yaml", "matcher_frozen.yaml"}


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: p.name)
def test_recipe_loads(path: Path) -> None:
    """A misspelt key or a wrong type raises here, naming the dotted path."""
    load_config(path)


@pytest.mark.parametrize("path", RECIPES, ids=lambda p: p.name)
def test_recipe_is_in_the_readme(path: Path) -> None:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert f"configs/{path.name}" in readme, f"README.md does not document configs/{path.name}"


def test_transfer_recipes_fit_together() -> None:
    """The frozen fine-tuning reads the checkpoint the pre-training recipe's command writes."""
    pretrain = load_config(ROOT / "configs" / "matcher_pretrain.yaml")
    frozen = load_config(ROOT / "configs" / "matcher_frozen.yaml")
    assert pretrain.train.objective == "matching_supervised" and pretrain.loss.matching_volume > 0
    assert frozen.train.objective == "photometric" and frozen.train.freeze_matcher
    assert frozen.train.matcher_init == "runs/matcher_pretrain/checkpoints/last.pt"
    assert "--run-dir runs/matcher_pretrain" in (ROOT / "configs" / "matcher_pretrain.yaml").read_text()
    assert frozen.model == pretrain.model  # the matcher's shapes must match to be copied
    assert frozen.loss.use_teacher_mask and frozen.loss.volume_hints > 0

"""Matcher pre-training (train.objective=matching_supervised) and its transfer (train.matcher_init,
train.freeze_matcher): what each trains, what it copies, and what it refuses."""

from __future__ import annotations

import json

import pytest
import torch

from depthformer.errors import InputError
from depthformer.models.factory import build_model
from depthformer.testing import short_synthetic, tiny_config
from depthformer.training.checkpoint import load_checkpoint
from depthformer.training.matcher import MATCHER_MODULES, load_matcher
from depthformer.training.trainer import Trainer

SMALL = [
    *short_synthetic(6),
    "data.synthetic.speed_range=[1.0,1.5]",
    "train.checkpoint_every=100",
    "train.log_every=1",
]


def _config(steps: int, *extra: str):
    return tiny_config(*SMALL, f"train.max_steps={steps}", *extra)


def _changed(before: dict, after: dict, prefix: str) -> bool:
    return any(not torch.equal(before[k], after[k]) for k in before if k.startswith(prefix) and before[k].is_floating_point())


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("pretrain")
    trainer = Trainer(_config(3, "train.objective=matching_supervised"), run_dir, torch.device("cpu"))
    start = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    return start, trainer.run(), run_dir


def test_pretraining_trains_the_matching_module_only(pretrained):
    start, result, run_dir = pretrained
    after = load_checkpoint(result.checkpoint).model
    for name in MATCHER_MODULES:
        assert _changed(start, after, f"{name}."), name
    for name in ("depth_net.", "teacher.", "pose_net."):
        assert not _changed(start, after, name), name
    logs = (run_dir / "metrics.jsonl").read_text()
    assert '"within_one_bin"' in logs and '"high_response"' in logs


def test_matcher_init_copies_the_matching_module_and_freeze_keeps_it(pretrained, tmp_path):
    _, result, _ = pretrained
    source = load_checkpoint(result.checkpoint).model
    cfg = _config(2, f"train.matcher_init={result.checkpoint}", "train.freeze_matcher=true", "train.seed=3")
    trainer = Trainer(cfg, tmp_path, torch.device("cpu"))
    initial = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    for key, value in initial.items():
        if key.startswith(tuple(f"{n}." for n in MATCHER_MODULES)):
            assert torch.equal(value, source[key]), key
    assert _changed(source, initial, "depth_net.")  # the rest is this run's own (seed 3)
    trainer.run()
    after = trainer.model.state_dict()
    for name in MATCHER_MODULES:
        assert not _changed(initial, after, f"{name}."), name
    assert _changed(initial, after, "depth_net.") and _changed(initial, after, "pose_net.")


def test_without_freeze_the_copied_matcher_is_fine_tuned(pretrained, tmp_path):
    _, result, _ = pretrained
    trainer = Trainer(_config(2, f"train.matcher_init={result.checkpoint}"), tmp_path, torch.device("cpu"))
    initial = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.run()
    assert _changed(initial, trainer.model.state_dict(), "matching.")


def test_matcher_init_refuses_a_missing_file_or_another_matcher(pretrained, tmp_path):
    _, result, _ = pretrained
    with pytest.raises(InputError, match="not found"):
        load_matcher(build_model(_config(1).model), tmp_path / "none.pt")
    other = build_model(_config(1, "model.matching_channels=8").model)
    with pytest.raises(InputError, match="another matching module"):
        load_matcher(other, result.checkpoint)


def test_supervised_objective_needs_true_depth_and_one_process(tmp_path):
    for bad in ("train.val_every=1", "train.freeze_matcher=true"):
        with pytest.raises(InputError, match="without"):
            Trainer(_config(1, "train.objective=matching_supervised", bad), tmp_path, torch.device("cpu"))
    trainer = Trainer(_config(1, "train.objective=matching_supervised"), tmp_path, torch.device("cpu"))
    batch = next(iter(trainer._loader(0)))
    with pytest.raises(InputError, match="no true depth"):
        trainer._supervised_matching_terms(batch.__class__(**{**batch.__dict__, "depth_gt": None}))


def test_resume_refuses_a_matcher_init_its_checkpoint_did_not_start_from(pretrained, tmp_path):
    _, result, _ = pretrained
    trainer = Trainer(_config(4, f"train.matcher_init={result.checkpoint}"), tmp_path, torch.device("cpu"))
    with pytest.raises(InputError, match="keeps the checkpoint's matcher"):
        trainer.resume(result.checkpoint)  # the pre-training run itself started from no matcher_init
    first = Trainer(_config(1, f"train.matcher_init={result.checkpoint}"), tmp_path, torch.device("cpu"))
    first.run()
    again = Trainer(_config(2, f"train.matcher_init={result.checkpoint}"), tmp_path, torch.device("cpu"))
    again.resume(first.checkpoint_path())  # the same run, resumed: fine
    assert again.step == 1


def test_the_volume_cross_entropies_reach_the_trainers_logs(tmp_path):
    """loss.matching_volume (pre-training) and loss.volume_photometric (self-supervised) are
    computed and logged by the trainer when set."""
    def last_log(name: str, *extra: str) -> dict:
        Trainer(_config(1, *extra), tmp_path / name, torch.device("cpu")).run()
        return json.loads((tmp_path / name / "metrics.jsonl").read_text().splitlines()[-1])

    assert last_log("pre", "train.objective=matching_supervised", "loss.matching_volume=1")["volume"] > 0
    assert last_log("self", "loss.volume_photometric=1")["volume_photometric"] >= 0
    assert "volume_photometric" not in last_log("paper", "loss.volume_photometric=0")

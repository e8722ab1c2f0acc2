"""`train` says what the paper's KITTI setting takes when a run claims it without it."""

from __future__ import annotations

import logging
from pathlib import Path

import torch
from torch.utils.data import Dataset

from depthformer.config import load_config
from depthformer.training.trainer import Trainer, paper_setting_gaps

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def test_the_kitti_config_lacks_pretrained_weights_and_the_batch_of_8():
    cfg = load_config(CONFIGS / "kitti.yaml")
    gaps = paper_setting_gaps(cfg, world_size=1)
    assert len(gaps) == 2 and "--pretrained PATH" in gaps[0] and "torchrun --nproc_per_node 8" in gaps[1]
    pretrained = load_config(CONFIGS / "kitti.yaml", ["model.pretrained=resnet.pth"])
    assert paper_setting_gaps(pretrained, world_size=8) == []
    one_gpu = load_config(CONFIGS / "kitti.yaml", ["model.pretrained=resnet.pth", "train.batch_size=8"])
    assert paper_setting_gaps(one_gpu, world_size=1) == []
    assert paper_setting_gaps(load_config(CONFIGS / "kitti.yaml", ["train.batch_size=8"]), 1) == [gaps[0]]


def test_configs_that_do_not_claim_it_are_left_alone():
    assert paper_setting_gaps(load_config(CONFIGS / "tiny.yaml"), world_size=1) is None
    assert paper_setting_gaps(load_config(CONFIGS / "kitti.yaml", ["loss.volume_hints=0.1"]), 1) is None
    assert paper_setting_gaps(load_config(CONFIGS / "kitti.yaml", ["model.num_bins=64"]), 1) is None


class _Unread(Dataset):
    """Eight samples that the constructor counts and never loads."""

    def __len__(self) -> int:
        return 8

    def __getitem__(self, index: int):
        raise AssertionError("not loaded")


def test_trainer_warns_once(tmp_path, caplog):
    cfg = load_config(CONFIGS / "kitti.yaml")
    with caplog.at_level(logging.WARNING, logger="depthformer.training.trainer"):
        Trainer(cfg, tmp_path, torch.device("cpu"), dataset=_Unread())
    warnings = [r.getMessage() for r in caplog.records if "paper's KITTI setting" in r.getMessage()]
    assert len(warnings) == 1 and "--pretrained PATH" in warnings[0], warnings

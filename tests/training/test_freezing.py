"""Frozen networks are frozen (the pose network and teacher are fixed for the last
epochs): eval mode, no gradients, no optimiser step, BatchNorm running statistics unchanged."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import torch
import torch.multiprocessing as mp

from depthformer.config import load_config
from depthformer.data.batch import collate_frames
from depthformer.training.trainer import Trainer

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SMALL = ["data.synthetic.train_seeds=[0]", "data.synthetic.frames_per_sequence=4", "data.synthetic.num_boxes=2",
         "train.epochs=2"]


def _trainer(tmp_path: Path, freeze_last_epochs: int) -> Trainer:
    cfg = load_config(CONFIGS / "tiny.yaml", [*SMALL, f"train.freeze_last_epochs={freeze_last_epochs}"])
    return Trainer(cfg, tmp_path, torch.device("cpu"))


def _step(trainer: Trainer) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """One training step as ``run`` takes it (whole model in train mode); the state before and after."""
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.net.train()
    batch = collate_frames([trainer.dataset[i] for i in range(trainer.cfg.train.batch_size)])
    trainer.train_step(batch)
    return before, trainer.model.state_dict()


def _moved(before: dict[str, torch.Tensor], after: dict[str, torch.Tensor], prefix: str, suffix: str = "") -> list[str]:
    return [k for k in before if k.startswith(prefix) and k.endswith(suffix) and not torch.equal(before[k], after[k])]


def test_frozen_teacher_and_pose_network_keep_weights_and_batchnorm_statistics(tmp_path):
    trainer = _trainer(tmp_path, freeze_last_epochs=2)  # every epoch is frozen
    assert trainer._frozen()
    before, after = _step(trainer)
    for name in ("teacher.", "pose_net."):
        assert any(k.startswith(name) and k.endswith("running_mean") for k in before), name
        assert _moved(before, after, name, "running_mean") == [], name  # BatchNorm statistics kept
        assert _moved(before, after, name) == [], name  # weights, statistics and counters
        module = getattr(trainer.model, name[:-1])
        assert not module.training and not any(p.requires_grad for p in module.parameters())
    assert _moved(before, after, "depth_net.", "weight") and _moved(before, after, "depth_net.", "running_mean")
    for name in ("teacher", "pose_net"):  # Adam keeps no state for what it never stepped
        assert all(p not in trainer.optimizer.state for p in getattr(trainer.model, name).parameters())


def test_before_the_frozen_epochs_teacher_and_pose_network_train(tmp_path):
    trainer = _trainer(tmp_path, freeze_last_epochs=1)  # epoch 0 of 2 trains everything
    assert not trainer._frozen()
    before, after = _step(trainer)
    for name in ("teacher.", "pose_net."):
        assert _moved(before, after, name, "running_mean") and _moved(before, after, name, "weight"), name
        assert getattr(trainer.model, name[:-1]).training


def _ddp_worker(rank: int, world_size: int, port: int, out: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    from depthformer.training.distributed import shutdown

    cfg = load_config(CONFIGS / "tiny.yaml", [*SMALL, "data.synthetic.frames_per_sequence=6", "train.epochs=1",
                                              "train.freeze_last_epochs=1", "train.max_steps=1"])
    trainer = Trainer(cfg, Path(out) / "run", torch.device("cpu"))
    initial = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.run()
    torch.save({"initial": initial, "final": trainer.model.state_dict()}, Path(out) / f"rank{rank}.pt")
    shutdown(trainer.dist)


def test_frozen_under_ddp(tmp_path):
    """Two gloo ranks: the frozen networks keep weights and statistics, the rest trains."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_ddp_worker, args=(2, port, str(tmp_path)), nprocs=2, join=True)
    for rank in (0, 1):
        state = torch.load(tmp_path / f"rank{rank}.pt", weights_only=True)
        for name in ("teacher.", "pose_net."):
            assert _moved(state["initial"], state["final"], name) == [], (rank, name)
        assert _moved(state["initial"], state["final"], "depth_net.", "weight"), rank

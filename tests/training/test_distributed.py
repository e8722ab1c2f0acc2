"""Data-parallel training with 2 CPU processes on gloo: both ranks end with identical weights."""

from __future__ import annotations

import os
import socket
from pathlib import Path

import torch
import torch.multiprocessing as mp

from depthformer.testing import short_synthetic, tiny_config

OVERRIDES = [
    *short_synthetic(6),
    "train.max_steps=2",
    "train.checkpoint_every=100",
    "train.log_every=1",
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _worker(rank: int, world_size: int, port: int, out: str) -> None:
    os.environ.update(RANK=str(rank), WORLD_SIZE=str(world_size), LOCAL_RANK=str(rank),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    from depthformer.training.distributed import shutdown
    from depthformer.training.trainer import Trainer

    cfg = tiny_config(*OVERRIDES)
    trainer = Trainer(cfg, Path(out) / "run", torch.device("cpu"))
    initial = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    result = trainer.run()
    params = {name: p.detach() for name, p in trainer.model.named_parameters()}
    torch.save({"final": params, "initial": initial, "step": result.step,
                "steps_per_epoch": trainer.steps_per_epoch}, Path(out) / f"rank{rank}.pt")
    shutdown(trainer.dist)


def test_two_gloo_ranks_hold_identical_weights(tmp_path):
    mp.spawn(_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    r0 = torch.load(tmp_path / "rank0.pt", weights_only=True)
    r1 = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert r0["step"] == r1["step"] == 2
    assert r0["steps_per_epoch"] == 1  # 4 samples / 2 ranks / batch 2: the data was sharded
    # Parameters are identical; BatchNorm running statistics are per rank (DDP broadcasts rank 0's
    # at the start of every forward), so they are not compared.
    for key, value in r0["final"].items():
        assert torch.equal(value, r1["final"][key]), f"ranks disagree on {key}"
    moved = [k for k, v in r0["final"].items() if not torch.equal(v, r0["initial"][k])]
    assert moved, "training changed no weight"
    # Rank 0 alone wrote the checkpoint and the metrics.
    assert (tmp_path / "run" / "checkpoints" / "last.pt").is_file()
    assert len((tmp_path / "run" / "metrics.jsonl").read_text().splitlines()) == 2

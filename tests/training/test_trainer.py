"""Trainer: a few CPU steps on synthetic scenes, checkpoints, bit-for-bit resume, interruption."""

from __future__ import annotations

import math
import os
import signal

import pytest
import torch

from depthformer.errors import InputError
from depthformer.testing import short_synthetic, tiny_config
from depthformer.training.checkpoint import load_checkpoint
from depthformer.training.trainer import train

# 1 sequence of 6 frames → 4 samples → 2 steps per epoch at batch 2: 4 steps cross an epoch.
SMALL = [
    *short_synthetic(6),
    "train.checkpoint_every=2",
    "train.log_every=1",
    "train.lr_step_epochs=1",
    "train.matching_augmentation=0.5",
]


def small_config(steps: int, *extra: str):
    return tiny_config(*SMALL, f"train.max_steps={steps}", *extra)


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("straight")
    result = train(small_config(4), run_dir, device="cpu")
    return run_dir, result


def test_training_writes_checkpoint_metrics_and_config(straight_run):
    run_dir, result = straight_run
    assert result.step == 4 and not result.interrupted
    ckpt = load_checkpoint(result.checkpoint)
    assert ckpt.step == 4 and ckpt.epoch == 2 and ckpt.epoch_batch == 0
    assert ckpt.config.train.max_steps == 4
    # StepLR halves the rate every epoch here: two epochs done.
    assert ckpt.scheduler["last_epoch"] == 2
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 4 and '"total"' in lines[0]
    assert (run_dir / "config.yaml").is_file()
    assert all(torch.isfinite(v).all() for v in ckpt.model.values() if v.is_floating_point())


def test_resume_is_bit_for_bit(straight_run, tmp_path):
    _, straight = straight_run
    first = train(small_config(1), tmp_path, device="cpu")  # stops mid-epoch
    assert first.step == 1
    resumed = train(small_config(4), tmp_path, device="cpu", resume="last")
    assert resumed.step == 4
    a = load_checkpoint(straight.checkpoint).model
    b = load_checkpoint(resumed.checkpoint).model
    mismatched = [k for k in a if not torch.equal(a[k], b[k])]
    assert not mismatched, f"resumed weights differ from the straight run: {mismatched[:5]}"


def test_compiled_transformer_trains_like_eager(tmp_path):
    """``train.compile=transformer``: the first step's loss of eager up to Inductor's reordering
    of fp32 sums, the second close (after Adam's first, sign-like update, the eager loss itself
    moved by 3e-3 between this test and a script run of the same config), and a checkpoint with
    the eager model's keys (compiled in place).
    The compiled stack's gradients are checked against eager in tests/kernels. The cost volume's
    photometric loss is off here: it gives the transformer small gradients whose signs follow
    the fp32 summation order, and Adam's first, sign-like step turns those into second losses
    30 % apart, a property of the optimiser, not of the compiled stack."""
    import json

    paper = "loss.volume_photometric=0"
    eager = train(small_config(2, paper), tmp_path / "eager", device="cpu")
    torch._dynamo.reset()
    compiled = train(small_config(2, paper, "train.compile=transformer"), tmp_path / "compiled", device="cpu")
    torch._dynamo.reset()

    def totals(name):
        return [json.loads(line)["total"] for line in (tmp_path / name / "metrics.jsonl").read_text().splitlines()]

    (first, second), (first_eager, second_eager) = totals("compiled"), totals("eager")
    assert first == pytest.approx(first_eager, rel=1e-4) and second == pytest.approx(second_eager, rel=2e-2)
    assert load_checkpoint(compiled.checkpoint).model.keys() == load_checkpoint(eager.checkpoint).model.keys()


def test_sigterm_writes_a_checkpoint(tmp_path):
    from depthformer.data.factory import build_dataset

    cfg = small_config(4)
    dataset = build_dataset(cfg.data, "train")
    calls = {"n": 0}

    class Interrupting(torch.utils.data.Dataset):
        def __len__(self):
            return len(dataset)

        def __getitem__(self, i):
            calls["n"] += 1
            if calls["n"] == 3:  # during the second batch
                os.kill(os.getpid(), signal.SIGTERM)
            return dataset[i]

    result = train(cfg, tmp_path, device="cpu", dataset=Interrupting())
    assert result.interrupted and result.step == 2
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt").step == 2


def test_resume_rejects_another_model(straight_run, tmp_path):
    _, straight = straight_run
    with pytest.raises(InputError, match="different model config"):
        train(small_config(5, "model.num_bins=8"), tmp_path, device="cpu", resume=straight.checkpoint)


def test_bad_checkpoint_file(tmp_path):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(InputError, match="bad.pt"):
        load_checkpoint(bad)
    with pytest.raises(InputError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_periodic_validation_is_logged(tmp_path):
    import json

    cfg = small_config(2, "train.val_every=2", "data.synthetic.val_seeds=[7]")
    train(cfg, tmp_path, device="cpu")
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    val = [r for r in records if r["kind"] == "val"]
    assert len(val) == 1 and val[0]["step"] == 2
    for name in ("decoded_s0", "high_response", "context", "sad_argmin", "ssim_argmin", "teacher"):
        assert 0 < val[0][f"{name}/abs_rel"] < 10


def test_group_sigterm_with_loader_workers_still_checkpoints(tmp_path):
    """Ctrl-C / ``timeout`` signal the whole process group: the worker must survive it and the
    main process must stop after its step and write the checkpoint."""
    from depthformer.data.factory import build_dataset

    cfg = small_config(4, "data.num_workers=1")
    dataset = build_dataset(cfg.data, "train")
    main_pid = os.getpid()

    class GroupSignal(torch.utils.data.Dataset):
        def __init__(self):
            self.calls = 0

        def __len__(self):
            return len(dataset)

        def __getitem__(self, i):
            self.calls += 1  # counted in the worker process
            if self.calls == 3 and os.getpid() != main_pid:
                os.kill(os.getpid(), signal.SIGTERM)  # the worker's share of a group signal
                os.kill(main_pid, signal.SIGTERM)
            return dataset[i]

    result = train(cfg, tmp_path, device="cpu", dataset=GroupSignal())
    assert result.interrupted and 1 <= result.step < 4
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt").step == result.step


def test_max_minutes_stops_after_the_step_that_would_overrun_it(tmp_path):
    # A budget shorter than any step: the first step ends past it, so the run stops there.
    result = train(small_config(4, "train.max_minutes=0.000001"), tmp_path, device="cpu")
    assert result.out_of_time and not result.interrupted and result.step == 1
    assert load_checkpoint(tmp_path / "checkpoints" / "last.pt").step == 1


def test_deadline_expects_the_next_step_to_last_as_long_as_the_last(monkeypatch):
    from depthformer.training import trainer

    clock = {"now": 100.0}
    monkeypatch.setattr(trainer.time, "perf_counter", lambda: clock["now"])
    deadline = trainer._Deadline(1.0)  # 60 s from t = 100 s
    steps = []
    for _ in range(5):
        clock["now"] += 25.0  # every step takes 25 s
        steps.append(deadline.step_done())
    # After 2 steps (t = 150 s) a third would end at 175 s > 160 s.
    assert steps[:2] == [False, True]
    unlimited = trainer._Deadline(None)
    clock["now"] += 1e6
    assert not unlimited.step_done()


def test_max_minutes_must_be_positive(tmp_path):
    with pytest.raises(InputError, match="train.max_minutes"):
        train(small_config(2, "train.max_minutes=0"), tmp_path, device="cpu")




def test_automask_warmup_steps_train_unmasked_first(tmp_path):
    """``loss.automask_warmup_steps=N``: no pixel is auto-masked in steps 0..N−1, some after."""
    import json

    cfg = small_config(3, "loss.automask_warmup_steps=2")
    train(cfg, tmp_path, device="cpu")
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    fractions = [r["automasked_fraction"] for r in records if r.get("kind", "train") == "train"]
    assert len(fractions) == 3
    assert fractions[0] == 0.0 and fractions[1] == 0.0
    assert fractions[2] > 0.0


def test_bf16_step_matches_fp32_step(tmp_path):
    """``train.precision=bf16`` (autocast) runs end to end and its first loss is fp32's up to the
    networks' bf16 rounding. At this 64×192 size bf16 geometry would pass too: its own test is
    ``tests/geometry/test_precision.py``; the triton backend under autocast is tested in
    ``tests/kernels/test_triton_attention.py`` (a whole step on the interpreter takes minutes)."""
    losses = {}
    for precision in ("fp32", "bf16"):
        cfg = small_config(1, f"train.precision={precision}")
        losses[precision] = train(cfg, tmp_path / precision, device="cpu").last_losses
    assert math.isfinite(losses["bf16"]["total"])
    assert losses["bf16"]["teacher"] == pytest.approx(losses["fp32"]["teacher"], rel=0.03)
    assert losses["bf16"]["multi_scale/0"] == pytest.approx(losses["fp32"]["multi_scale/0"], rel=0.1)


def test_dataset_pose_source_trains_without_the_pose_network(tmp_path):
    """``model.pose_source=dataset``: the known motion drives every warp, so two steps change
    the depth networks and leave the pose network exactly as initialised."""
    from depthformer.models.factory import build_model

    cfg = small_config(2, "model.pose_source=dataset")
    torch.manual_seed(cfg.train.seed)
    initial = build_model(cfg.model).state_dict()
    result = train(cfg, tmp_path, device="cpu")
    trained = load_checkpoint(result.checkpoint).model
    pose = [k for k in trained if k.startswith("pose_net.") and trained[k].is_floating_point()]
    assert pose and all(torch.equal(trained[k], initial[k]) for k in pose)
    teacher = [k for k in trained if k.startswith("teacher.") and k.endswith(".weight")]
    assert any(not torch.equal(trained[k], initial[k]) for k in teacher)


def test_pose_warmup_steps_train_the_pose_network_alone_first(tmp_path):
    """``train.pose_warmup_steps=N``: in steps 0..N−1 the two depth networks keep their weights
    (BatchNorm statistics still follow the batches) while the pose network learns; after, both."""
    from depthformer.models.factory import build_model

    def weights(state, prefix):
        return [k for k in state if k.startswith(prefix) and k.endswith(".weight")]

    cfg = small_config(2, "train.pose_warmup_steps=2")
    torch.manual_seed(cfg.train.seed)
    initial = build_model(cfg.model).state_dict()
    warm = load_checkpoint(train(cfg, tmp_path / "warm", device="cpu").checkpoint).model
    for prefix in ("teacher.", "depth_net."):
        assert weights(warm, prefix) and all(torch.equal(warm[k], initial[k]) for k in weights(warm, prefix))
    assert any(not torch.equal(warm[k], initial[k]) for k in weights(warm, "pose_net."))
    after = load_checkpoint(train(small_config(3, "train.pose_warmup_steps=2"), tmp_path / "after",
                                  device="cpu").checkpoint).model
    assert any(not torch.equal(after[k], initial[k]) for k in weights(after, "teacher."))


def test_coarse_steps_train_the_first_steps_on_resized_frames(tmp_path, caplog):
    """``train.coarse_steps=N``: steps 0..N−1 see ``train.coarse_size``, later ones the data's size."""
    from depthformer.data.factory import build_dataset
    from depthformer.training.trainer import Trainer

    cfg = small_config(2, "train.coarse_steps=1", "train.coarse_size=[64,128]")
    trainer = Trainer(cfg, tmp_path, torch.device("cpu"), build_dataset(cfg.data, "train", cfg.train.seed))
    batch = next(iter(trainer._loader(0)))
    with caplog.at_level("INFO", logger="depthformer.training.trainer"):
        assert trainer.step_batch(batch).target.shape[-2:] == (64, 128)
    assert "steps 1-1 train on frames resized to 128x64" in caplog.text
    assert math.isfinite(trainer.train_step(batch)["total"])
    trainer.step += 1
    assert trainer.step_batch(batch) is batch
    with pytest.raises(InputError, match="coarse_size"):
        Trainer(small_config(2, "train.coarse_steps=1", "train.coarse_size=[64,100]"), tmp_path / "bad", torch.device("cpu"),
                build_dataset(cfg.data, "train", cfg.train.seed))
    same = small_config(2, "train.coarse_steps=1", f"train.coarse_size=[{cfg.data.height},{cfg.data.width}]")
    trainer = Trainer(same, tmp_path / "same", torch.device("cpu"), build_dataset(same.data, "train", same.train.seed))
    with caplog.at_level("INFO", logger="depthformer.training.trainer"):
        assert trainer.step == 0 and trainer.step_batch(batch) is batch  # nothing coarser to train on
    assert "no larger than train.coarse_size" in caplog.text


def test_the_loop_not_train_step_applies_the_coarse_steps(tmp_path):
    """``Trainer.run`` hands ``train_step`` the resized frames during the coarse steps, so that a
    direct ``train_step`` call (what the step benchmarks time) trains on the frames as given."""
    from depthformer.data.factory import build_dataset
    from depthformer.training.trainer import Trainer

    cfg = small_config(2, "train.coarse_steps=1", "train.coarse_size=[64,128]")
    trainer = Trainer(cfg, tmp_path, torch.device("cpu"), build_dataset(cfg.data, "train", cfg.train.seed))
    seen = []
    step = trainer.train_step

    def recording(batch):
        seen.append(tuple(batch.target.shape[-2:]))
        return step(batch)

    trainer.train_step = recording
    trainer.run()
    full = (cfg.data.height, cfg.data.width)
    assert seen == [(64, 128), full]

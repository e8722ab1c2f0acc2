"""Self-supervised training loop (paper §4.2): Adam, StepLR, checkpoints, resume, interruption.

Reproducibility: the sample order of epoch ``e`` comes from a generator seeded with
``(seed, e)``, augmentation draws from ``(seed, e, index)`` and every step re-seeds torch's RNG
with ``seed + step`` (auto-masking noise, matching augmentation), so ``--resume`` continues the
same sequence of batches, schedule and random draws as an uninterrupted run.
Ctrl-C or SIGTERM finishes the current step, writes a checkpoint, and exits; so does a
``train.max_minutes`` wall-clock budget, at the step boundary where the next step would overrun it.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from tqdm import tqdm

from depthformer.config import Config, LossConfig, ModelConfig, dump_config
from depthformer.data.batch import FrameBatch, collate_frames
from depthformer.data.factory import build_dataset
from depthformer.data.transforms import resize_batch
from depthformer.device import autocast, resolve_device
from depthformer.errors import InputError
from depthformer.evaluation.evaluate import evaluate_model
from depthformer.evaluation.protocol import eval_preset
from depthformer.losses.factory import build_loss_weights
from depthformer.losses.objective import LossTerms, LossWeights, compute_objective
from depthformer.losses.supervised import SupervisedMatchingTerms, still_camera, supervised_matching_loss
from depthformer.models.depthformer import DepthFormer
from depthformer.models.outputs import DepthFormerOutput
from depthformer.models.factory import build_model
from depthformer.training.checkpoint import Checkpoint, git_commit, load_checkpoint, save_checkpoint
from depthformer.training.diagnostics import (
    StepProbe,
    gradient_rms,
    matching_parallax,
    module_groups,
    motion_statistics,
)
from depthformer.training.distributed import DistInfo, barrier, init_distributed, shutdown
from depthformer.training.logging import RunLogger
from depthformer.training.matcher import MATCHER_MODULES, load_matcher

logger = logging.getLogger(__name__)
# Seconds between progress-bar refreshes when stderr is not a terminal (a log file).
PROGRESS_INTERVAL_FILE_S = 60.0


@dataclass(frozen=True)
class TrainResult:
    """Where a run ended: its last step, checkpoint, and whether a stop signal (``interrupted``)
    or the ``train.max_minutes`` budget (``out_of_time``) ended it before ``total_steps``."""

    step: int
    checkpoint: Path
    interrupted: bool
    last_losses: dict[str, float]
    out_of_time: bool = False


# The paper's KITTI run: 8 GPUs, batch 1 on each, ResNets initialised from ImageNet.
PAPER_GPUS = 8


def paper_setting_gaps(cfg: Config, world_size: int) -> list[str] | None:
    """What a run that claims the paper's KITTI setting lacks of it; None if it claims none.

    A config claims the setting when it trains on KITTI with the default model and loss (the
    defaults are the paper's, ``configs/kitti.yaml``). It reaches it with ImageNet-pretrained
    ResNets (``model.pretrained``, ``--pretrained PATH``) and an effective batch of 8:
    ``torchrun --nproc_per_node 8`` at ``train.batch_size=1``, or on one GPU
    ``train.batch_size=8`` at the same learning rate (DDP averages the 8 ranks' gradients, so
    both take the same step; only BatchNorm sees 8 images instead of 1 per statistic).
    """
    if cfg.data.dataset != "kitti" or replace(cfg.model, pretrained=None) != ModelConfig() or cfg.loss != LossConfig():
        return None
    gaps = []
    if cfg.model.pretrained is None:
        gaps.append("no ImageNet-pretrained ResNets (model.pretrained, --pretrained PATH)")
    batch = cfg.train.batch_size * world_size
    if batch != PAPER_GPUS:
        gaps.append(f"an effective batch of {batch} = {world_size} process(es) x train.batch_size={cfg.train.batch_size}, "
                    f"not {PAPER_GPUS} (torchrun --nproc_per_node {PAPER_GPUS}, or train.batch_size={PAPER_GPUS} "
                    f"on one GPU at the same learning rate)")
    return gaps


def ignore_stop_signals(worker_id: int = 0) -> None:
    """DataLoader worker init: leave SIGINT/SIGTERM to the main process.

    Ctrl-C, ``timeout`` and ``kill -- -PGID`` signal the whole process group; a worker killed by
    it would make the main process raise mid-step instead of checkpointing. Workers still exit
    when the loader shuts them down or their parent dies.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


class _StopFlag:
    """Turns SIGINT/SIGTERM into a flag checked between steps; restores handlers on exit."""

    def __init__(self) -> None:
        self.stop = False
        self._previous: dict[int, object] = {}

    def __enter__(self) -> _StopFlag:
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: leave signals alone
                pass
        return self

    def _handle(self, signum: int, frame: object) -> None:
        if self.stop:  # a second signal: give up at once
            raise KeyboardInterrupt
        logger.warning("signal %d: finishing this step, writing a checkpoint, then stopping", signum)
        self.stop = True

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class _Deadline:
    """The ``train.max_minutes`` budget of one ``run``: is there time for one more step?

    The next step is assumed to take as long as the last one (data loading included), so the
    run ends before the budget rather than after it; at least one step always runs.
    """

    def __init__(self, minutes: float | None) -> None:
        self.minutes = minutes
        self._last = time.perf_counter()  # end of the previous step (start of the run at first)
        self._end = None if minutes is None else self._last + 60.0 * minutes

    def step_done(self) -> bool:
        """Record the end of a step; True if the next one would end past the budget."""
        now = time.perf_counter()
        last_step, self._last = now - self._last, now
        return self._end is not None and now + last_step > self._end


class Trainer:
    """Owns the model, optimiser, schedule and data of one run (one process of a DDP job).

    Args:
        cfg: the resolved config (saved with every checkpoint).
        run_dir: folder for ``config.yaml``, ``metrics.jsonl`` and ``checkpoints/``.
        device: torch device (under torchrun with CUDA, replaced by this rank's GPU).
        dataset: training dataset (default: built from ``cfg.data``).
    """

    def __init__(self, cfg: Config, run_dir: str | Path, device: torch.device, dataset: Dataset | None = None) -> None:
        self.dist: DistInfo = init_distributed(device.type)
        if self.dist.enabled and device.type == "cuda":
            device = torch.device("cuda", self.dist.local_rank)
        self.cfg, self.device = cfg, device
        self.run_dir = Path(run_dir)
        torch.manual_seed(cfg.train.seed)
        if cfg.train.deterministic:
            torch.use_deterministic_algorithms(True, warn_only=True)
        if device.type == "cuda":  # process-wide, as PyTorch's switch is
            torch.backends.cuda.matmul.allow_tf32 = cfg.train.tf32
        self.dataset = dataset if dataset is not None else build_dataset(cfg.data, "train", cfg.train.seed)
        t = cfg.train
        # Every rank draws the same permutation per epoch and takes its shard (world size 1: all).
        self.sampler = DistributedSampler(
            self.dataset, num_replicas=self.dist.world_size, rank=self.dist.rank, shuffle=True, seed=t.seed, drop_last=True
        )
        self.steps_per_epoch = len(self.sampler) // t.batch_size
        if t.max_minutes is not None and not t.max_minutes > 0:
            raise InputError(f"train.max_minutes: expected a positive number of minutes or null, "
                             f"got {t.max_minutes}")
        if t.coarse_steps and (len(t.coarse_size) != 2 or any(n < 64 or n % 32 for n in t.coarse_size)):
            raise InputError(f"train.coarse_size: expected (height, width), multiples of 32 and at least 64 "
                             f"(the depth network's input), got {t.coarse_size}")
        if self.steps_per_epoch == 0:
            raise InputError(
                f"dataset has {len(self.dataset)} samples: fewer than train.batch_size={t.batch_size} per process "
                f"(x {self.dist.world_size} processes)"
            )
        if t.objective == "matching_supervised" and (self.dist.enabled or t.val_every or t.freeze_matcher):
            raise InputError(
                "train.objective=matching_supervised trains the matcher, in one process, without "
                "train.val_every or train.freeze_matcher (evaluate it with python -m benchmarks.tools.true_pose_eval --scale metric)"
            )
        gaps = paper_setting_gaps(cfg, self.dist.world_size)
        if gaps and self.dist.is_main:
            logger.warning("the paper's KITTI setting (the default model and loss on KITTI) but %s: the "
                           "results will not be the paper's", "; ".join(gaps))
        self.model: DepthFormer = build_model(cfg.model).to(device)
        if t.matcher_init:
            load_matcher(self.model, t.matcher_init)
        if t.compile == "transformer":  # in place: the state dict's keys stay the module's own
            self.model.transformer.compile(dynamic=False)
        self.net: torch.nn.Module = self.model
        if self.dist.enabled:
            ids = [device.index] if device.type == "cuda" else None
            # The last cross layer's value/output projections never reach the loss (only its
            # attention does), so DDP must look for parameters without gradients.
            self.net = DistributedDataParallel(self.model, device_ids=ids, find_unused_parameters=True)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=t.learning_rate, betas=t.betas)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=t.lr_step_epochs, gamma=t.lr_gamma)
        self.weights = build_loss_weights(cfg.loss, cfg.model.confidence_threshold)
        self._val_loader: DataLoader | None = None
        total = t.epochs * self.steps_per_epoch
        self.total_steps = min(total, t.max_steps) if t.max_steps is not None else total
        self.step, self.epoch, self.epoch_batch = 0, 0, 0
        # Diagnostics of the current step's forward pass, merged into its logs.
        self._step_stats: dict[str, float] = {}
        self._coarse_logged = False  # the coarse steps' resolution is logged once

    # ------------------------------------------------------------------ state

    def checkpoint_path(self, name: str = "last") -> Path:
        return self.run_dir / "checkpoints" / f"{name}.pt"

    def save(self, name: str = "last") -> Path:
        """Rank 0 writes the checkpoint; the other ranks wait for it."""
        path = self.checkpoint_path(name)
        if not self.dist.is_main:
            barrier(self.dist)
            return path
        ckpt = Checkpoint(
            model=self.model.state_dict(), config=self.cfg, step=self.step, epoch=self.epoch,
            epoch_batch=self.epoch_batch, optimizer=self.optimizer.state_dict(),
            scheduler=self.scheduler.state_dict(), commit=git_commit(),
        )
        save_checkpoint(path, ckpt)
        logger.info("checkpoint: %s (step %d)", path, self.step)
        barrier(self.dist)
        return path

    def resume(self, path: str | Path) -> None:
        ckpt = load_checkpoint(path, map_location=self.device)
        if ckpt.config.model != self.cfg.model:
            raise InputError(f"{path}: checkpoint was trained with a different model config")
        if self.cfg.train.matcher_init and ckpt.config.train.matcher_init != self.cfg.train.matcher_init:
            # The checkpoint's weights replace the copied matcher: refuse rather than drop it silently.
            raise InputError(
                f"{path}: train.matcher_init={self.cfg.train.matcher_init} but the checkpoint's run started from "
                f"{ckpt.config.train.matcher_init or 'its own matcher'}; a resumed run keeps the checkpoint's matcher "
                "(start a new run to copy another one in)"
            )
        self.model.load_state_dict(ckpt.model)
        if ckpt.optimizer is not None:
            self.optimizer.load_state_dict(ckpt.optimizer)
        if ckpt.scheduler is not None:
            self.scheduler.load_state_dict(ckpt.scheduler)
        self.step, self.epoch, self.epoch_batch = ckpt.step, ckpt.epoch, ckpt.epoch_batch
        logger.info("resumed from %s at step %d (epoch %d, batch %d)", path, self.step, self.epoch, self.epoch_batch)

    # ------------------------------------------------------------------ loop

    def _loader(self, epoch: int, skip_batches: int = 0) -> DataLoader:
        """This rank's batches of ``epoch``, starting after ``skip_batches`` (a resumed epoch):
        skipped samples are never loaded."""
        if hasattr(self.dataset, "set_epoch"):
            self.dataset.set_epoch(epoch)
        self.sampler.set_epoch(epoch)
        indices = list(self.sampler)[skip_batches * self.cfg.train.batch_size :]
        return DataLoader(
            self.dataset, batch_size=self.cfg.train.batch_size, sampler=indices, drop_last=True,
            collate_fn=collate_frames, num_workers=self.cfg.data.num_workers, worker_init_fn=ignore_stop_signals,
            pin_memory=self.device.type == "cuda", persistent_workers=False,
        )

    def train_step(self, batch: FrameBatch) -> dict[str, float]:
        """One optimisation step on ``batch`` (objective, backward, freezing, clipping, Adam); the
        loop advances the step counter and logs. Returns the loss terms as floats."""
        t = self.cfg.train
        torch.manual_seed(t.seed + self.step)
        if t.matching_augmentation > 0:
            flags = torch.rand(batch.batch_size) < t.matching_augmentation
            batch = replace(batch, matching_augmented=flags)
        batch = batch.to(self.device, non_blocking=True)
        frozen = self._freeze()
        if t.objective == "matching_supervised":
            terms = self._supervised_matching_terms(batch)
        else:
            terms = self._photometric_terms(batch)
        self.optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        for p in frozen:  # gradients dropped: see _freeze
            p.grad = None
        if t.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), t.grad_clip)
        probe = None
        if self._logs_step(self.step + 1):  # gradient flow of the steps that are logged
            groups = module_groups(self.model)
            grad_rms, probe = gradient_rms(groups), StepProbe(groups)
        self.optimizer.step()
        logs = terms.as_floats()
        logs.update(self._step_stats)
        self._step_stats = {}
        if probe is not None:
            ratios = probe.ratios(self.optimizer.param_groups[0]["lr"])
            logs.update({f"grad_rms/{name}": value for name, value in grad_rms.items()})
            logs.update({f"step_ratio/{name}": value for name, value in ratios.items()})
        if not math.isfinite(logs["total"]):
            raise FloatingPointError(f"non-finite loss at step {self.step}: {logs}")
        return logs

    def step_batch(self, batch: FrameBatch) -> FrameBatch:
        """``batch`` as the next step trains on it: resized to ``train.coarse_size`` during the
        first ``train.coarse_steps`` steps, as given after them. Frames no larger than the coarse
        size in both dimensions are trained as given (logged once)."""
        if self.step >= self.cfg.train.coarse_steps:
            return batch
        (H, W), (h, w) = batch.target.shape[-2:], self.cfg.train.coarse_size
        coarser = not (h >= H and w >= W)
        if not self._coarse_logged:
            self._coarse_logged = True
            if coarser:
                logger.info("train.coarse_steps: steps %d-%d train on frames resized to %dx%d, then at %dx%d",
                            self.step + 1, self.cfg.train.coarse_steps, w, h, W, H)  # fmt: skip
            else:
                logger.info("train.coarse_steps: the frames (%dx%d) are no larger than train.coarse_size "
                            "(%dx%d); the first steps train at the frames' own size", W, H, w, h)  # fmt: skip
        return resize_batch(batch, (h, w)) if coarser else batch

    def _logs_step(self, step: int) -> bool:
        """Whether step number ``step`` (1-based) writes a ``metrics.jsonl`` record."""
        return step % self.cfg.train.log_every == 0 or step == self.total_steps

    def _autocast(self):
        """bf16 autocast under ``train.precision=bf16``, else nothing."""
        return autocast(self.device, self.cfg.train.precision)

    def photometric_forward(self, batch: FrameBatch) -> tuple[DepthFormerOutput, LossWeights]:
        """The model's outputs for ``batch`` (on the device) in float32 and the objective's weights
        at this step, warm-ups applied: what :meth:`train_step` takes the loss of (paper §3.4)."""
        weights = self.weights
        if self.step < self.cfg.loss.automask_warmup_steps:
            weights = replace(weights, automask=False)
        with self._autocast():
            output = self.net(batch)
        if self._logs_step(self.step + 1):
            T_match = output.T_ctx_tgt[:, batch.context_index(self.model.matching_offset)]
            self._step_stats["matching_parallax_px"] = matching_parallax(
                output.teacher_depths[0], batch.K, T_match, tuple(output.confidence.shape[-2:])
            )
            if batch.T_ctx_tgt_gt is not None and self.model.pose_source == "network":
                T_true = batch.T_ctx_tgt_gt.to(output.T_ctx_tgt.device)
                self._step_stats.update(motion_statistics(output.T_ctx_tgt, T_true))
        # The loss runs in float32 outside autocast (its warps and SSIM statistics need it).
        return output.float32(), weights

    def _photometric_terms(self, batch: FrameBatch) -> LossTerms:
        """The self-supervised objective of one batch."""
        output, weights = self.photometric_forward(batch)
        return compute_objective(output, batch, weights)

    def _supervised_matching_terms(self, batch: FrameBatch) -> SupervisedMatchingTerms:
        """The matcher's depth-supervised loss with the true pose (``losses.supervised``)."""
        if batch.depth_gt is None or batch.T_ctx_tgt_gt is None:
            raise InputError(
                "train.objective=matching_supervised: the data carries no true depth and poses "
                f"(data.dataset={self.cfg.data.dataset}; synthetic data has both)"
            )
        T_true = batch.T_ctx_tgt_gt[:, batch.context_index(self.model.matching_offset)].to(batch.K.dtype)
        with self._autocast():
            matched, _, _ = self.model.matching_depths(batch, T_true)
        # A camera that did not move (the synthetic static stretches) gives a volume without depth.
        excluded = batch.matching_augmented.to(T_true.device) | still_camera(T_true)
        loss = self.cfg.loss
        return supervised_matching_loss(
            matched.float32(), batch.depth_gt, excluded, loss.high_response, loss.context, loss.matching_volume
        )

    def _frozen(self) -> bool:
        """Pose network and teacher are frozen for the last ``freeze_last_epochs`` epochs."""
        return self.epoch >= self.cfg.train.epochs - self.cfg.train.freeze_last_epochs

    def _freeze(self) -> list[torch.nn.Parameter]:
        """Freeze what this step must not train; returns the parameters whose gradients are dropped.

        Frozen are the pose network and the teacher in the last ``freeze_last_epochs`` epochs,
        and the matching module under ``train.freeze_matcher``. A frozen network runs in eval
        mode, so its BatchNorm layers use and keep their running statistics instead of the
        batch's, and its parameters take no gradient, so Adam (which skips parameters without
        one) never moves them. In one process they stop requiring grad (no backward through
        them at all); DistributedDataParallel does not allow that change mid-run, so there the
        gradients are dropped after the backward pass instead. Called every step: ``run`` and
        ``validate`` put the whole model back in train mode. During ``train.pose_warmup_steps``
        the teacher and the depth network are held by their dropped gradients alone: they stay
        in train mode (BatchNorm follows the batches) and train as usual afterwards.
        """
        modules = [self.model.pose_net, self.model.teacher] if self._frozen() else []
        if self.cfg.train.freeze_matcher:
            modules += [getattr(self.model, name) for name in MATCHER_MODULES]
        for module in modules:
            module.eval()
            if not self.dist.enabled:
                module.requires_grad_(False)
        if self.step < self.cfg.train.pose_warmup_steps:
            modules += [self.model.teacher, self.model.depth_net]
        return [p for module in modules for p in module.parameters()]

    def _any_rank_stopping(self, signalled: bool, out_of_time: bool) -> tuple[bool, bool]:
        """A stop signal or an exhausted budget seen by one rank stops all of them after the same step."""
        if not self.dist.enabled:
            return signalled, out_of_time
        flags = torch.tensor([float(signalled), float(out_of_time)], device=self.device)
        dist.all_reduce(flags, op=dist.ReduceOp.MAX)
        return bool(flags[0].item()), bool(flags[1].item())

    def run(self) -> TrainResult:
        """Train until ``total_steps``, a stop signal or the ``train.max_minutes`` budget;
        always ends with a checkpoint."""
        main = self.dist.is_main
        if main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            dump_config(self.cfg, self.run_dir / "config.yaml")
        run_log = RunLogger(self.run_dir) if main else None
        self.net.train()
        logs: dict[str, float] = {}
        # Into a file (a redirected log) one progress line a minute, not one per step.
        bar = tqdm(
            total=self.total_steps, initial=self.step, desc="train", dynamic_ncols=True, disable=not main,
            mininterval=0.1 if sys.stderr.isatty() else PROGRESS_INTERVAL_FILE_S,
        )
        start, start_step = time.perf_counter(), self.step
        deadline = _Deadline(self.cfg.train.max_minutes)
        stopped = signalled = out_of_time = False
        with _StopFlag() as flag:
            while self.step < self.total_steps and not stopped:
                for i, batch in enumerate(self._loader(self.epoch, self.epoch_batch), start=self.epoch_batch):
                    # the loop, not train_step, applies the coarse steps: benchmarks time train_step
                    logs = self.train_step(self.step_batch(batch.to(self.device, non_blocking=True)))
                    self.step += 1
                    self.epoch_batch = i + 1
                    self._log(logs, run_log, bar, start, start_step)
                    if self.step % self.cfg.train.checkpoint_every == 0:
                        self.save()
                    if self.cfg.train.val_every and self.step % self.cfg.train.val_every == 0:
                        self.validate(run_log)
                    signalled, out_of_time = self._any_rank_stopping(flag.stop, deadline.step_done())
                    stopped = signalled or out_of_time
                    if self.step >= self.total_steps or stopped or self.epoch_batch >= self.steps_per_epoch:
                        break
                if self.epoch_batch >= self.steps_per_epoch:
                    self.epoch, self.epoch_batch = self.epoch + 1, 0
                    self.scheduler.step()
        bar.close()
        if run_log is not None:
            run_log.close()
        # The budget ended the run only if it stopped it short (and no signal did first).
        out_of_time = out_of_time and not signalled and self.step < self.total_steps
        if out_of_time:
            logger.warning("train.max_minutes=%g reached: stopping at step %d of %d",
                           deadline.minutes, self.step, self.total_steps)
        path = self.save()
        return TrainResult(self.step, path, signalled, logs, out_of_time=out_of_time)

    def _log(self, logs: dict[str, float], run_log: RunLogger | None, bar: tqdm, start: float, start_step: int) -> None:
        """Progress bar and ``metrics.jsonl`` (rank 0; losses are rank 0's own batch)."""
        if run_log is None:
            return
        images = (self.step - start_step) * self.cfg.train.batch_size * self.dist.world_size
        rate = images / max(time.perf_counter() - start, 1e-9)
        peak = torch.cuda.max_memory_allocated(self.device) / 2**30 if self.device.type == "cuda" else 0.0
        bar.update(1)
        bar.set_postfix(loss=f"{logs['total']:.4f}", img_s=f"{rate:.1f}", **({"mem_GiB": f"{peak:.2f}"} if peak else {}))
        if self._logs_step(self.step):
            record = {"epoch": self.epoch, "lr": self.optimizer.param_groups[0]["lr"],
                      "samples_per_s": rate, "peak_mem_gib": peak, "world_size": self.dist.world_size, **logs}
            run_log.write(self.step, record)

    def validate(self, run_log: RunLogger | None) -> dict[str, float]:
        """Evaluate every output on the validation split (rank 0; needs ground-truth depth)."""
        if run_log is None:
            barrier(self.dist)
            return {}
        # cfg.eval holds the KITTI protocol; other datasets validate with their own preset.
        protocol = self.cfg.eval if self.cfg.data.dataset == "kitti" else eval_preset(self.cfg.data.dataset)
        if self._val_loader is None:
            val_set = build_dataset(self.cfg.data, "val", self.cfg.train.seed)
            self._val_loader = DataLoader(val_set, batch_size=self.cfg.train.batch_size, collate_fn=collate_frames)
        result = evaluate_model(self.model, self._val_loader, protocol, self.device)
        self.net.train()
        record = {f"{name}/{k}": v for name, m in result.metrics.items() for k, v in m.as_dict().items()}
        run_log.write(self.step, record, prefix="val")
        logger.info("validation at step %d: decoded abs_rel %.4f", self.step, result.metrics["decoded_s0"].abs_rel)
        barrier(self.dist)
        return record


def train(
    cfg: Config, run_dir: str | Path, device: str | None = None, resume: str | Path | None = None,
    dataset: Dataset | None = None,
) -> TrainResult:
    """Train DepthFormer; ``resume="last"`` continues from the run dir's latest checkpoint."""
    trainer = Trainer(cfg, run_dir, resolve_device(device), dataset)
    try:
        if resume is not None:
            trainer.resume(trainer.checkpoint_path() if str(resume) == "last" else resume)
        result = trainer.run()
    finally:
        shutdown(trainer.dist)
    ending = "finished"
    if result.interrupted or result.out_of_time:
        ending = "interrupted" if result.interrupted else "stopped by train.max_minutes"
    logger.info("training %s at step %d; checkpoint %s", ending, result.step, result.checkpoint)
    return result

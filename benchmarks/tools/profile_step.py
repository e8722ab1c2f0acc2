"""Where one training step's time and memory go, per module, for the reference and fused paths.

Runs :meth:`Trainer.train_step` of the configured model on random frames (as
``benchmarks/bench_train_step.py``) with every region below instrumented, and reports per region:

* ``forward_ms``: its forward, timed in place (the device synchronised at its start and end);
* ``backward_ms``: the autograd nodes its forward created, each timed as it runs in the backward
  (a node belongs to the innermost region whose forward created it: autograd numbers its nodes
  in creation order, and each region records the numbers it spans); a checkpointed region's
  recomputation runs inside the node whose saved tensors it rebuilds and counts there, and its
  forward, run again, is also ``recompute_forward_ms`` (a recomputation stops once it has rebuilt
  what the backward needs, so the last region of a chunk may show none);
* ``share``: (forward + backward) / the instrumented step's time (regions nest: a parent
  includes its children);
* per step, ``backward_total_ms``: from the objective's end to the optimiser's start (the whole
  backward, clipping included), and ``backward_nodes_timed``: how many autograd nodes the hooks
  timed. Where no node was timed (seen on CUDA) the per-region backward times are unknown, not 0:
  ``backward_attributed`` is false and the table prints ``-``;
* ``saved_mib``: what autograd keeps of its forward for the backward (tensors saved by the
  region's own operators, each storage counted once, parameters left out): the activations it
  holds at the peak of the step, which sits at the end of the forward.

Regions: the matching features, the transformer with each layer's cross-attention and candidate
self-attention, the context adjustment, the depth network, the teacher, the pose network, the
objective with its photometric reprojection terms (one per call, named by the depth's
resolution: D̂_H, D̂_C, the multi-frame scales, the teacher's scales, in the objective's order;
paper §3.4) and the cost volume's photometric term, and the optimiser. On CUDA, the step's peak
(``max_memory_allocated`` above what was allocated before it), what is allocated when the
forward ends, and the time of the same step without instrumentation (``step_ms``, median) are
recorded too; on the CPU, time and saved tensors only.

    python -m benchmarks.tools.profile_step --config configs/kitti.yaml \\
        --variants torch_fp32 triton_fp32 triton_bf16_tf32 --out profile.json
    python -m benchmarks.tools.profile_step --tiny --device cpu --variants torch_fp32   # CPU smoke
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from benchmarks.bench_reference import _free, median_ms, random_frames
from benchmarks.bench_train_step import REFERENCE, config_shape, record_header, run_variants, variant_overrides
from depthformer.config import Config
from depthformer.losses import objective as objective_module
from depthformer.training import trainer as trainer_module
from depthformer.training.trainer import Trainer

REPO = Path(__file__).resolve().parents[2]
MIB = 2**20
DEFAULT_VARIANTS = ("torch_fp32", "triton_fp32", "triton_bf16_tf32")
OTHER = "other"  # autograd nodes outside every region: glue between the networks, the sum of the loss


@dataclass
class RegionStats:
    """What one region cost in one profiled step (times in ms, memory in MiB)."""

    calls: int = 0
    forward_ms: float = 0.0
    backward_ms: float = 0.0
    recompute_forward_ms: float = 0.0
    saved_bytes: int = 0
    share: float = 0.0
    saved_by_dtype: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        record = asdict(self)
        saved, by_dtype = record.pop("saved_bytes"), record.pop("saved_by_dtype")
        record.update({k: round(v, 3) for k, v in record.items() if isinstance(v, float)})
        record["saved_mib"] = round(saved / MIB, 1)
        record["saved_mib_by_dtype"] = {dtype: round(n / MIB, 1) for dtype, n in sorted(by_dtype.items())}
        return record


def model_regions(trainer: Trainer) -> list[tuple[str, torch.nn.Module]]:
    """The model's modules that are profiled, by name."""
    model = trainer.model
    regions = [("matching", model.matching), ("transformer", model.transformer)]
    for index, layer in enumerate(model.transformer.cross):
        regions.append((f"transformer.layer{index}.cross_attention", layer))
    for index, layer in enumerate(model.transformer.candidate_refine):
        regions.append((f"transformer.layer{index}.candidate_self_attention", layer))
    for index, layer in enumerate(model.transformer.target_refine):
        regions.append((f"transformer.layer{index}.target_refinement", layer))
    regions += [
        ("context_adjustment", model.context_adjustment), ("depth_net", model.depth_net),
        ("teacher", model.teacher), ("pose_net", model.pose_net),
    ]  # fmt: skip
    return regions


class StepProfiler:
    """Hooks that time and measure the regions of one training step (see the module docstring)."""

    def __init__(self, device: torch.device) -> None:
        self.device = device
        self.stats: dict[str, RegionStats] = {}
        self.stack: list[tuple[str, float, int]] = []  # (name, start time, first node number)
        self.spans: list[tuple[int, int, int, str]] = []  # (depth, first, end, name) of node numbers
        self.owned: dict[tuple[str, int], str] = {}  # storage → the region that saved it first
        self.parameters: set[tuple[str, int]] = set()
        self.in_backward = False
        self._node_start: dict[int, float] = {}
        self.nodes_timed = 0
        self._objective_end: float | None = None
        self.backward_total_ms: float | None = None
        self._probe = torch.zeros(1, requires_grad=True)

    # ---------------------------------------------------------------- forward

    def _now(self) -> float:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def _next_node(self) -> int:
        """The number autograd gives the next node it creates (a throw-away node's, plus one)."""
        return (self._probe * 1.0).grad_fn._sequence_nr() + 1

    def enter(self, name: str) -> None:
        self.stack.append((name, self._now(), self._next_node()))

    def exit(self, name: str) -> None:
        top, start, first = self.stack.pop()
        while top != name and self.in_backward:
            # A recomputation stops once it has rebuilt what the backward needs (checkpoint's early
            # stop), inside a region whose exit then never comes: drop it.
            top, start, first = self.stack.pop()
        assert top == name, (top, name)
        elapsed = 1e3 * (self._now() - start)
        stats = self.stats.setdefault(name, RegionStats())
        if self.in_backward:  # a checkpointed region recomputed in the backward
            stats.recompute_forward_ms += elapsed
            return
        stats.calls += 1
        stats.forward_ms += elapsed
        self.spans.append((len(self.stack), first, self._next_node() - 1, name))

    @contextlib.contextmanager
    def region(self, name: str) -> Iterator[None]:
        self.enter(name)
        try:
            yield
        finally:
            self.exit(name)

    def _pack(self, tensor: torch.Tensor) -> torch.Tensor:
        key = (str(tensor.device), tensor.untyped_storage().data_ptr())
        if key not in self.parameters and key not in self.owned:
            name = self.stack[-1][0] if self.stack else OTHER
            self.owned[key] = name
            stats, size = self.stats.setdefault(name, RegionStats()), tensor.untyped_storage().nbytes()
            stats.saved_bytes += size
            dtype = str(tensor.dtype).removeprefix("torch.")
            stats.saved_by_dtype[dtype] = stats.saved_by_dtype.get(dtype, 0) + size
        return tensor

    # ---------------------------------------------------------------- backward

    def hook_graph(self, loss: torch.Tensor) -> None:
        """Time every autograd node of ``loss``'s graph, attributed to the region that made it."""
        if loss.grad_fn is None:
            return
        owner = self._owners()
        seen: set[int] = set()
        todo = [loss.grad_fn]
        while todo:
            node = todo.pop()
            if node is None or id(node) in seen:
                continue
            seen.add(id(node))
            name = owner(node._sequence_nr())
            node.register_prehook(functools.partial(self._node_begin, id(node)))
            node.register_hook(functools.partial(self._node_end, id(node), name))
            todo.extend(next_node for next_node, _ in node.next_functions)

    def _owners(self) -> Callable[[int], str]:
        """Node number → the innermost region whose forward made it."""
        if not self.spans:
            return lambda number: OTHER
        low = min(first for _, first, _, _ in self.spans)
        high = max(end for _, _, end, _ in self.spans)
        names = [OTHER]
        painted = np.zeros(high - low + 1, dtype=np.int64)  # index into names, 0 = other
        for _, first, end, name in sorted(self.spans):  # outer regions first, inner ones over them
            names.append(name)
            painted[first - low : end - low + 1] = len(names) - 1
        return lambda number: names[painted[number - low]] if low <= number <= high else OTHER

    def _node_begin(self, key: int, grad_outputs) -> None:
        self._node_start[key] = self._now()

    def _node_end(self, key: int, name: str, grad_inputs, grad_outputs) -> None:
        start = self._node_start.pop(key, None)
        if start is not None:
            self.stats.setdefault(name, RegionStats()).backward_ms += 1e3 * (self._now() - start)
            self.nodes_timed += 1

    # ---------------------------------------------------------------- wiring

    @contextlib.contextmanager
    def installed(self, trainer: Trainer) -> Iterator[None]:
        """Hooks on the model's regions, the objective's terms and the optimiser, for one step."""
        params = trainer.model.parameters()
        self.parameters = {(str(p.device), p.untyped_storage().data_ptr()) for p in params}
        handles = []
        for name, module in model_regions(trainer):
            handles.append(module.register_forward_pre_hook(lambda m, a, name=name: self.enter(name)))
            handles.append(module.register_forward_hook(lambda m, a, o, name=name: self.exit(name)))
        calls = {"photometric": 0}
        reprojection = objective_module.reprojection_losses
        volume_term = objective_module._volume_photometric_term
        objective = trainer_module.compute_objective

        def profiled_reprojection(target, contexts, depth, *args, **kwargs):
            name = f"loss.photometric.{calls['photometric']}:{depth.shape[-2]}x{depth.shape[-1]}"
            calls["photometric"] += 1
            with self.region(name):
                return reprojection(target, contexts, depth, *args, **kwargs)

        def profiled_volume(*args, **kwargs):
            with self.region("loss.volume_photometric"):
                return volume_term(*args, **kwargs)

        def profiled_objective(*args, **kwargs):
            with self.region("loss"):
                terms = objective(*args, **kwargs)
            self.in_backward = True  # the forward ends with the objective
            self.hook_graph(terms.total)
            self._objective_end = self._now()
            return terms

        step = trainer.optimizer.step

        def profiled_step(*args, **kwargs):
            self.in_backward = False
            if self._objective_end is not None:
                self.backward_total_ms = 1e3 * (self._now() - self._objective_end)
            with self.region("optimiser"):
                return step(*args, **kwargs)

        patches = [
            (objective_module, "reprojection_losses", profiled_reprojection),
            (objective_module, "_volume_photometric_term", profiled_volume),
            (trainer_module, "compute_objective", profiled_objective),
            (trainer.optimizer, "step", profiled_step),
        ]
        saved = [(owner, attr, getattr(owner, attr)) for owner, attr, _ in patches]
        try:
            for owner, attr, replacement in patches:
                setattr(owner, attr, replacement)
            with torch.autograd.graph.saved_tensors_hooks(self._pack, lambda tensor: tensor):
                yield
        finally:
            for owner, attr, original in saved:
                setattr(owner, attr, original)
            for handle in handles:
                handle.remove()


def profile_variant(cfg: Config, device: torch.device, reps: int, warmup: int, seed: int) -> dict:
    """One variant: the uninstrumented step's median, then one instrumented step's regions."""
    shape = config_shape(cfg)
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(cfg, run_dir, device, dataset=[None] * cfg.train.batch_size)
        batch = random_frames(shape, device, seed)
        for _ in range(warmup):  # Adam's state, cuDNN's choices, the compiled graphs
            trainer.train_step(batch)
        step_ms, timing = median_ms(lambda: trainer.train_step(batch), device, reps, 0)
        profiler = StepProfiler(device)
        _free(device)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
            base = torch.cuda.memory_allocated(device)
            torch.cuda.reset_peak_memory_stats(device)
        forward_end = {}

        def note_forward_end(*_):
            if device.type == "cuda" and not forward_end:
                forward_end["bytes"] = torch.cuda.memory_allocated(device) - base

        started = profiler._now()
        with profiler.installed(trainer):
            handle = trainer.model.register_forward_hook(note_forward_end)
            trainer.train_step(batch)
            handle.remove()
        profiled_ms = 1e3 * (profiler._now() - started)
        peak = torch.cuda.max_memory_allocated(device) - base if device.type == "cuda" else None
        parameters = sum(p.numel() * p.element_size() for p in trainer.model.parameters())
        optimiser_state = sum(
            v.numel() * v.element_size() for s in trainer.optimizer.state.values() for v in s.values()
            if isinstance(v, torch.Tensor)
        )  # fmt: skip
        chunk = trainer.model.transformer.last_chunk_pixels
    for stats in profiler.stats.values():
        stats.share = round((stats.forward_ms + stats.backward_ms) / profiled_ms, 4)
    return {
        "step_ms": round(step_ms, 2),
        "timing": timing,
        "profiled_step_ms": round(profiled_ms, 2),
        "peak_mib": None if peak is None else round(peak / MIB, 1),
        "forward_end_mib": round(forward_end["bytes"] / MIB, 1) if forward_end else None,
        "saved_mib_total": round(sum(s.saved_bytes for s in profiler.stats.values()) / MIB, 1),
        "parameters_mib": round(parameters / MIB, 1),
        "optimiser_state_mib": round(optimiser_state / MIB, 1),
        "chunk_pixels": chunk,
        "backward_total_ms": None if profiler.backward_total_ms is None else round(profiler.backward_total_ms, 2),
        "backward_nodes_timed": profiler.nodes_timed,
        "backward_attributed": profiler.nodes_timed > 0,
        "regions": {name: stats.as_dict() for name, stats in profiler.stats.items()},
    }


def print_table(record: dict) -> None:
    """Per variant, the regions by share of the step."""
    for variant, run in record["runs"].items():
        if "regions" not in run:
            print(f"{variant}: {run.get('error')}")
            continue
        peak = "-" if run["peak_mib"] is None else f"{run['peak_mib']:.0f}"
        print(f"\n{variant}: step {run['step_ms']:.1f} ms (instrumented {run['profiled_step_ms']:.1f}), "
              f"peak {peak} MiB, saved {run['saved_mib_total']:.0f} MiB, chunk {run['chunk_pixels']}")
        attributed = run["backward_attributed"]
        print(f"  backward {run['backward_total_ms']:.1f} ms in all" + ("" if attributed else
              "; no autograd node was timed, so the per-region backward is unknown"))
        print(f"  {'region':<46}{'fwd ms':>9}{'bwd ms':>9}{'share':>7}{'saved MiB':>11}")
        for name, r in sorted(run["regions"].items(), key=lambda item: -item[1]["share"]):
            backward = f"{r['backward_ms']:>9.1f}" if attributed else f"{'-':>9}"
            print(f"  {name:<46}{r['forward_ms']:>9.1f}{backward}{r['share']:>7.1%}{r['saved_mib']:>11.1f}")


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=REPO / "configs" / "kitti.yaml")
    parser.add_argument("--tiny", action="store_true", help="configs/tiny.yaml (a CPU smoke test)")
    parser.add_argument("--set", dest="overrides", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--variants", nargs="+", default=list(DEFAULT_VARIANTS),
                        help="as benchmarks/bench_train_step.py's")
    parser.add_argument("--device", default=None, help="cuda or cpu (default: cuda if available)")
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--commit", default=None)
    parser.add_argument("--out", type=Path, default=Path("profile_step.json"))
    parser.add_argument("--quiet", action="store_true", help="no table")
    args = parser.parse_args(argv)
    for name in args.variants:
        try:
            variant_overrides(name)
        except ValueError as error:
            parser.error(str(error))
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    config_path = REPO / "configs" / "tiny.yaml" if args.tiny else args.config
    record = {
        **record_header("profile_step", device, args.commit, config_path, args.overrides),
        "reference": REFERENCE,
        "method": "one instrumented Trainer.train_step on random frames after the warm-up; forward timed "
        "per region with the device synchronised, backward per autograd node; saved: tensors autograd "
        "keeps for the backward, by the region that saved them",
        "runs": {},
    }
    def measure(cfg: Config) -> dict:
        return profile_variant(cfg, device, args.reps, args.warmup, args.seed)

    run_variants(record, config_path, args.overrides, args.variants, measure, device, args.out)
    if not args.quiet:
        print_table(record)
    return record


if __name__ == "__main__":
    main()

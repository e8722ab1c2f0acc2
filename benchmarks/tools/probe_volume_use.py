"""How much the multi-frame depth network uses its cost volume.

Evaluates a checkpoint's decoded depth on the synthetic test split five times, changing only
the masked cost volume the depth network receives: as computed, all zero (every column
masked), uniform (``1/D`` in every bin), another test frame's volume (the batch rolled by one;
the frames are batched in a fixed random order, so that frame is seldom a neighbour in time,
whose volume would be nearly the same) and the frame's own volume mirrored left to right
(the same values, each at another pixel). If the decoded depth is the same under all five, the
network ignores the volume and is a second single-frame network; if it changes under zero and
uniform but not under the last two, it uses the volume's presence or its statistics, not what
it says about each pixel. It also splits the fusion conv (``layer1`` features ⊕ volume →
64 channels) into the part fed by the features and the part fed by the volume, and prints the
standard deviation of each part's output over the test frames: the volume's share of what
reaches ``layer2``.

    python -m benchmarks.tools.probe_volume_use RUN_DIR/checkpoints/last.pt [--set key=value ...]
        [--out probe.json] [--device cuda]
"""

from __future__ import annotations

import argparse
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from benchmarks.tools.probe_common import add_probe_arguments, probe_inputs
from depthformer.evaluation.evaluate import evaluate_model
from depthformer.viz.files import write_json

VolumeEdit = Callable[[torch.Tensor], torch.Tensor]

EDITS: dict[str, VolumeEdit | None] = {
    "as_computed": None,
    "zero": torch.zeros_like,
    "uniform": lambda v: torch.full_like(v, 1.0 / v.shape[1]),
    "other_frame": lambda v: v.roll(1, dims=0),
    "mirrored": lambda v: v.flip(-1),
}
ORDER_SEED = 0  # the fixed random order of the test frames (other_frame pairs them in a batch)


def _fusion_shares(model, loader, device) -> dict[str, float]:
    """Std over the test frames of the fusion conv's output from the features and from the volume."""
    conv = model.depth_net.fusion[0]
    num_feat = conv.in_channels - model.depth_net.num_bins
    parts: dict[str, list[torch.Tensor]] = {"features": [], "volume": []}

    def hook(_module, args):
        x = args[0]
        w_feat, w_vol = conv.weight[:, :num_feat], conv.weight[:, num_feat:]
        parts["features"].append(F.conv2d(x[:, :num_feat], w_feat, padding=1).flatten())
        parts["volume"].append(F.conv2d(x[:, num_feat:], w_vol, padding=1).flatten())

    handle = conv.register_forward_pre_hook(hook)
    try:
        with torch.no_grad():
            for batch, _ in loader:
                model(batch.to(device))
    finally:
        handle.remove()
    return {k: float(torch.cat(v).std()) for k, v in parts.items()}


def volume_use(model, loader: DataLoader, protocol, device: torch.device) -> dict:
    """The decoded depth under each of :data:`EDITS`, the teacher and ``D̂_C`` beside it, and the
    fusion conv's output std from the features and from the volume.

    Args:
        model: a :class:`~depthformer.models.depthformer.DepthFormer` on ``device``.
        loader: test batches (``collate_evaluation``); they are re-batched out of time order
            here (:func:`shuffled_loader`), because ``other_frame`` rolls within a batch.
        protocol: the evaluation preset (caps, median scaling).
        device: where the model runs.

    Returns:
        ``{"decoded": {edit: {abs_rel, a1}}, "teacher": {abs_rel, a1}, "context": {abs_rel},
        "fusion_output_std": {features, volume}}``.
    """
    model.eval()
    loader = shuffled_loader(loader)
    report: dict = {"decoded": {}}
    for name, edit in EDITS.items():
        handle = None
        if edit is not None:
            handle = model.depth_net.register_forward_pre_hook(lambda _m, a, e=edit: (a[0], e(a[1])))
        try:
            result = evaluate_model(model, loader, protocol, device)
        finally:
            if handle is not None:
                handle.remove()
        decoded = result.metrics["decoded_s0"]
        report["decoded"][name] = {"abs_rel": decoded.abs_rel, "a1": decoded.a1}
        if name == "as_computed":
            teacher = result.metrics["teacher"]
            report["teacher"] = {"abs_rel": teacher.abs_rel, "a1": teacher.a1}
            report["context"] = {"abs_rel": result.metrics["context"].abs_rel}
    report["fusion_output_std"] = _fusion_shares(model, loader, device)
    return report


def shuffled_loader(loader: DataLoader, seed: int = ORDER_SEED) -> DataLoader:
    """``loader``'s frames in a fixed random order (the same for every edit and every run)."""
    order = torch.randperm(len(loader.dataset), generator=torch.Generator().manual_seed(seed)).tolist()
    return DataLoader(loader.dataset, batch_size=loader.batch_size, sampler=order, collate_fn=loader.collate_fn)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_probe_arguments(parser, "frames per batch (other_frame rolls within it)")
    args = parser.parse_args(argv)
    inputs = probe_inputs(args)
    loaded, model, loader, protocol, device = inputs.loaded, inputs.model, inputs.loader, inputs.protocol, inputs.device
    if model.depth_net.fusion is None:
        raise SystemExit("probe_volume_use: the checkpoint's depth network takes no cost volume")

    report = {"checkpoint": str(args.checkpoint), "step": loaded.step, "frames": inputs.frames,
              **volume_use(model, loader, protocol, device)}  # fmt: skip

    print(f"step {report['step']}, {report['frames']} frames; teacher AbsRel {report['teacher']['abs_rel']:.3f}")
    for name, m in report["decoded"].items():
        print(f"  decoded, volume {name:12s} AbsRel {m['abs_rel']:.3f}  d<1.25 {m['a1']:.3f}")
    shares = report["fusion_output_std"]
    print(f"  fusion conv output std: from features {shares['features']:.4f}, from volume {shares['volume']:.4f}")
    if args.out:
        write_json(args.out, report)
    return report


if __name__ == "__main__":
    main()

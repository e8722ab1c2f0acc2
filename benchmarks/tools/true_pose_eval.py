"""Every output of a checkpoint on the synthetic test split, with its own pose and with the true one.

Separates the two halves of the multi-frame problem: with the **true** relative pose
in place of the pose network's (scaled to the run's own depth scale, so the bins mean what
they did in training), ``D̂_H``, SAD and SSIM arg-min show how well the matcher can match, and
the decoded depth what the depth network makes of a volume built from exact geometry. The
teacher does not see the pose; it is the same in both rows.

The pose network's scale is unknown to a self-supervised run: the true translation is
multiplied by ``|t̂| / |t|`` of the run's own prediction for that frame pair (``--scale
predicted``, default), or left metric (``--scale metric``, for a matcher trained with
``train.objective=matching_supervised``, which saw metric poses).

With ``--by-parallax`` it also splits the true-pose row by how far each pixel moves between the
frames, which is what matching can see: the true parallax on the matching grid (quarter
resolution), i.e. the distance between where the pixel lands with its true depth and where a
point at infinite depth would land (the part of the motion that depends on depth). Per band of
that parallax it reports the mean absolute relative error of every output over the band's
pixels (each image median-scaled over all its pixels, as the protocol does).

    python -m benchmarks.tools.true_pose_eval RUN_DIR/checkpoints/last.pt [--scale predicted|metric]
        [--split-motion] [--turn-deg DEG [--turn-axis x|y|z]] [--by-parallax] [--set key=value ...] [--out record.json] [--device cuda]
"""

from __future__ import annotations

import argparse
import itertools
import math
from typing import Self

import numpy as np
import torch

from benchmarks.tools.probe_common import add_probe_arguments, probe_inputs
from depthformer.evaluation.evaluate import evaluate_model, predict_all_outputs
from depthformer.evaluation.metrics import evaluation_mask, protocol_pixels
from depthformer.geometry.camera import resize_intrinsics
from depthformer.geometry.projection import infinity_parallax
from depthformer.geometry.transforms import euler_to_matrix
from depthformer.losses.supervised import STILL_TRANSLATION, still_camera
from depthformer.viz.files import write_json

SCALES = ("predicted", "metric")
# What of the true motion replaces the network's: all of it, its rotation alone (the network's
# translation kept) or its translation alone (direction, at the length of --scale; the network's
# rotation kept). The two halves say which part of the pose's error costs the depth (--split-motion).
PARTS = ("motion", "rotation", "translation")
TURN_AXES = ("x", "y", "z")  # the camera's: pitch, yaw, roll (--turn-axis)
# Bands of true parallax on the matching grid, in grid pixels (lower edges; the last is open).
PARALLAX_BANDS = (0.0, 0.5, 1.0, 2.0, 4.0)
GRID = 4  # the matching grid is a quarter of the input


class TruePose:
    """Makes ``model.predict_poses`` return the batch's true poses (``T_ctx_tgt_gt``) while on.

    With ``scale="predicted"`` each true translation is rescaled to the length of the
    network's own prediction for that pair; a pair whose camera did not move (true translation
    under ``STILL_TRANSLATION`` metres) stays still.
    """

    def __init__(
        self, model, scale: str = "predicted", part: str = "motion", turn_deg: float = 0.0, turn_axis: str = "y"
    ) -> None:
        if scale not in SCALES:
            raise ValueError(f"scale: expected one of {SCALES}, got {scale!r}")
        if part not in PARTS:
            raise ValueError(f"part: expected one of {PARTS}, got {part!r}")
        self.model, self.scale, self.part = model, scale, part
        if turn_axis not in TURN_AXES:
            raise ValueError(f"turn_axis: expected one of {TURN_AXES}, got {turn_axis!r}")
        # A rotation error put on the true rotation (--turn-deg), about the camera's x (pitch),
        # y (yaw) or z (roll) axis.
        self.turn = [0.0, 0.0, 0.0]
        self.turn[TURN_AXES.index(turn_axis)] = math.radians(turn_deg)
        self._batch = None
        self._own = model.predict_poses
        self._hook = model.register_forward_pre_hook(self._remember)

    def _remember(self, _module, args):
        self._batch = args[0]

    def predict_poses(self, target, contexts, offsets):
        T_true = self._batch.T_ctx_tgt_gt
        if T_true is None:
            raise SystemExit("true_pose_eval: the test batches carry no true poses (synthetic data only)")
        T_true = T_true.to(target.device, target.dtype).clone()
        predicted = self._own(target, contexts, offsets) if self.scale == "predicted" or self.part != "motion" else None
        if self.scale == "predicted":
            length = predicted[..., :3, 3].norm(dim=-1, keepdim=True)
            true_length = T_true[..., :3, 3].norm(dim=-1, keepdim=True)
            moved = ~still_camera(T_true)[..., None]
            T_true[..., :3, 3] *= length / true_length.clamp_min(STILL_TRANSLATION) * moved
        if any(self.turn):
            turn = euler_to_matrix(torch.tensor(self.turn, dtype=torch.float64)).to(T_true)
            T_true[..., :3, :3] = turn @ T_true[..., :3, :3]
        if self.part == "rotation":
            T_true[..., :3, 3] = predicted[..., :3, 3]
        elif self.part == "translation":
            T_true[..., :3, :3] = predicted[..., :3, :3]
        return T_true

    def __enter__(self) -> Self:
        self.model.predict_poses = self.predict_poses
        return self

    def __exit__(self, *exc) -> None:
        del self.model.predict_poses  # the instance attribute; the method shows through again
        self._hook.remove()


def grid_parallax(depth: torch.Tensor, K: torch.Tensor, T_ctx_tgt: torch.Tensor) -> torch.Tensor:
    """Depth-dependent image motion of every pixel, in matching-grid pixels.

    Args:
        depth: (H, W) true z-depth in metres (any value where invalid).
        K: (3, 3) intrinsics at H×W.
        T_ctx_tgt: (4, 4) true target → context transform.

    Returns:
        (H, W) distance between the pixel's projection into the context with its depth and with
        infinite depth, divided by :data:`GRID`; inf where the point falls behind the context camera.
    """
    in_front, parallax = infinity_parallax(depth[None, None].to(K.dtype), K[None], T_ctx_tgt[None])
    parallax = parallax[0, 0] / GRID
    return torch.where(in_front[0, 0], parallax, torch.full_like(parallax, float("inf")))


@torch.no_grad()
def by_parallax(model, loader, protocol, device: torch.device) -> dict:
    """Mean AbsRel of every output per band of true grid parallax (module docstring).

    Returns:
        ``{"bands": [[lo, hi], ...], "pixels": [...], "abs_rel": {output: [...]}, "a1": ...,
        "over_2x": ...}`` (grid px; the last band's ``hi`` is None: open): per band the mean
        AbsRel, the share within δ < 1.25 and the share off by more than ×2, after the
        protocol's median scaling (per image, over all its pixels).
    """
    edges = [*PARALLAX_BANDS, float("inf")]
    sums: dict[str, np.ndarray] = {}  # AbsRel
    within: dict[str, np.ndarray] = {}  # δ < 1.25
    gross: dict[str, np.ndarray] = {}  # off by more than a factor of 2
    counts = np.zeros(len(PARALLAX_BANDS))
    model.eval()
    for batch, maps in loader:
        depths = predict_all_outputs(model, batch.to(device))
        m = batch.context_index(model.matching_offset)
        for i, gt in enumerate(maps):
            gt_t = torch.as_tensor(gt, dtype=torch.float64)
            mask = evaluation_mask(gt, protocol.min_depth, protocol.max_depth, protocol.garg_crop)
            if not mask.any():
                continue
            K = resize_intrinsics(batch.K[i : i + 1].double(), tuple(batch.target.shape[-2:]), gt.shape)[0]
            parallax = grid_parallax(gt_t, K, batch.T_ctx_tgt_gt[i, m].double()).numpy()
            band = np.digitize(parallax[mask], edges[1:-1])
            counts += np.bincount(band, minlength=len(PARALLAX_BANDS))
            for name, depth in depths.items():
                _mask, g, pred, _scale = protocol_pixels(gt, depth[i, 0].float().cpu(), protocol.min_depth,
                                                         protocol.max_depth, protocol.garg_crop, protocol.median_scaling)
                ratio = np.maximum(pred / g, g / pred)
                for totals, values in ((sums, np.abs(pred - g) / g), (within, ratio < 1.25), (gross, ratio > 2.0)):
                    totals.setdefault(name, np.zeros(len(PARALLAX_BANDS)))
                    totals[name] += np.bincount(band, weights=values.astype(np.float64), minlength=len(PARALLAX_BANDS))
    def per_band(totals: dict[str, np.ndarray]) -> dict[str, list[float]]:
        return {name: (total / np.maximum(counts, 1)).tolist() for name, total in totals.items()}

    return {
        "bands": [[lo, hi if hi < float("inf") else None] for lo, hi in itertools.pairwise(edges)],
        "pixels": counts.astype(int).tolist(),
        "abs_rel": per_band(sums),
        "a1": per_band(within),
        "over_2x": per_band(gross),
    }


FLOOR_MARGIN = 1.5  # a raw depth within this factor of the depth network's floor counts as at it


@torch.no_grad()
def floor_share(model, loader, device: torch.device, min_depth: float) -> dict:
    """How much of every output's raw depth (before median scaling) sits at the depth floor.

    A self-supervised run picks its own scale; one whose scale is far below the scene's
    (median-scaling factors of 20–60) may press the nearest surfaces against the depth
    network's ``min_depth``, where no gradient moves them and the bins cannot reach.

    Returns:
        name → ``{"at_floor": share of pixels with depth ≤ FLOOR_MARGIN · min_depth,
        "p01": 1st percentile, "median": median}`` of the raw depth in metres over all pixels.
    """
    model.eval()
    values: dict[str, list[np.ndarray]] = {}
    for batch, _maps in loader:
        for name, depth in predict_all_outputs(model, batch.to(device)).items():
            values.setdefault(name, []).append(depth.float().flatten().cpu().numpy())
    out = {}
    for name, chunks in values.items():
        depth = np.concatenate(chunks)
        out[name] = {"at_floor": float(np.mean(depth <= FLOOR_MARGIN * min_depth)),
                     "p01": float(np.percentile(depth, 1)), "median": float(np.median(depth))}
    return out


def _summary(result) -> dict:
    """AbsRel, δ<1.25 and the mean median-scaling factor (truth / prediction) per output: a
    factor far from 1 for a run with metric motion means its depth is stuck off the scene's scale."""
    scales = result.as_dict()["median_scale_mean"]
    return {name: {"abs_rel": m.abs_rel, "a1": m.a1, "median_scale": scales.get(name)}
            for name, m in result.metrics.items()}


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_probe_arguments(parser)
    parser.add_argument("--scale", choices=SCALES, default="predicted",
                        help="the true translation's length: the pose network's own (default) or metric")
    parser.add_argument("--turn-deg", type=float, default=0.0,
                        help="turn the true rotation by this angle (degrees) in the true-motion rows: how "
                             "the outputs degrade with a rotation error like a pose network's")
    parser.add_argument("--turn-axis", choices=TURN_AXES, default="y",
                        help="the camera axis of --turn-deg: x pitch, y yaw (default), z roll")
    parser.add_argument("--split-motion", action="store_true",
                        help="also the true rotation alone and the true translation alone (PARTS)")
    parser.add_argument("--by-parallax", action="store_true",
                        help="also split the true-pose row by bands of true parallax on the grid")
    args = parser.parse_args(argv)
    inputs = probe_inputs(args)
    loaded, model, loader, protocol, device = inputs.loaded, inputs.model, inputs.loader, inputs.protocol, inputs.device
    own = _summary(evaluate_model(model, loader, protocol, device))
    min_depth = loaded.config.model.min_depth
    floor = floor_share(model, loader, device, min_depth)
    with TruePose(model, args.scale, turn_deg=args.turn_deg, turn_axis=args.turn_axis):
        true = _summary(evaluate_model(model, loader, protocol, device))
        bands = by_parallax(model, loader, protocol, device) if args.by_parallax else None
    halves = {}
    for part in PARTS[1:] if args.split_motion else ():
        with TruePose(model, args.scale, part, args.turn_deg, args.turn_axis):
            halves[part] = _summary(evaluate_model(model, loader, protocol, device))
    report = {"benchmark": "true_pose_eval", "checkpoint": str(args.checkpoint), "step": loaded.step,
              "frames": inputs.frames, "true_pose_scale": args.scale, "true_pose_turn_deg": args.turn_deg,
              "true_pose_turn_axis": args.turn_axis,
              "own_pose": own, "true_pose": true,
              "depth_floor": {"min_depth": min_depth, "margin": FLOOR_MARGIN, "own_pose": floor}}
    if halves:
        report["true_rotation_only"], report["true_translation_only"] = halves["rotation"], halves["translation"]
    if bands is not None:
        report["true_pose_by_parallax"] = bands

    turned = f", turned {args.turn_deg:g} deg about the camera's {args.turn_axis}" if args.turn_deg else ""
    print(f"step {loaded.step}, {inputs.frames} frames, true pose scaled: {args.scale}{turned}")
    extra = "".join(f"{f'true {part[:3]}.':>12s}" for part in halves)
    print(f"{'output':16s}{'own pose':>12s}{'true pose':>12s}{extra}{'scale':>10s}   (AbsRel; median-scaling factor)")
    for name in own:
        scale = own[name]["median_scale"]
        print(f"{name:16s}{own[name]['abs_rel']:12.3f}{true[name]['abs_rel']:12.3f}"
              + "".join(f"{half[name]['abs_rel']:12.3f}" for half in halves.values())
              + (f"{scale:10.3g}" if scale is not None else f"{'-':>10s}"))
    print(f"raw depth, own pose (floor {min_depth:g} m): share <= {FLOOR_MARGIN:g}x floor, 1st percentile, median")
    for name, f in floor.items():
        print(f"{name:16s}{f['at_floor']:12.3f}{f['p01']:12.3g}{f['median']:12.3g}")
    if bands is not None:
        heads = "".join(f"{f'{lo:g}-{hi:g} px' if hi else f'>={lo:g} px':>12s}" for lo, hi in bands["bands"])
        print(f"true pose, AbsRel by grid parallax\n{'output':16s}{heads}\n{'pixels':16s}"
              + "".join(f"{n:12d}" for n in bands["pixels"]))
        for name, values in bands["abs_rel"].items():
            print(f"{name:16s}" + "".join(f"{x:12.3f}" for x in values))
    if args.out:
        write_json(args.out, report)
    return report


if __name__ == "__main__":
    main()

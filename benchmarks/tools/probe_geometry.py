"""Did the self-supervised geometry learn? (synthetic data, which has the truth)

A cost volume can only find depth along epipolar lines drawn with the predicted pose, and the
photometric objective only teaches depth where predicted depth and pose explain the motion
between frames. This probe asks the objective itself how much of that motion a checkpoint
explains: on the synthetic test frames it warps the context frames into the target with

* ``truth``: the true depth and pose;
* ``rotation_only``: the true rotation, no translation (depth at infinity) — what is left for
  depth to explain is the parallax of the translation;
* ``teacher`` / ``decoded``: the checkpoint's single-frame and multi-frame depth with its
  predicted poses,

and reports the mean photometric error of each (the paper's photometric error ``L_p``, §3.4, minimum over the contexts,
no auto-masking, over the pixels some context sees), the share of the parallax explained,
``(rotation_only − teacher) / (rotation_only − truth)`` (1: as good as the truth; ≤ 0: no better
than a camera that only turns), and the predicted motion against the true one for samples whose
camera moved: the cosine of the translation directions, the median ratio of their lengths and
the median angle of the relative rotation ``R_predᵀ R_true`` (degrees).

With ``--by-parallax`` it asks the same question per band of true parallax on the matching grid
(:func:`true_pose_eval.grid_parallax`): the mean error of every warp over the pixels with true
depth that every warp sees, the context-adjusted depth ``D̂_C`` warped as well, and how often
the truth's error is below the teacher's and the decoded depth's. Where the objective prefers
a wrong depth to the truth, no network trained on it alone can learn the truth there.

    python -m benchmarks.tools.probe_geometry RUN_DIR/checkpoints/last.pt [--by-parallax] [--set key=value ...] [--out probe.json] [--device cuda]
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from benchmarks.tools.true_pose_eval import PARALLAX_BANDS, grid_parallax
from depthformer.data.batch import FrameBatch, collate_frames
from depthformer.evaluation.evaluate import evaluation_dataset
from depthformer.evaluation.loading import load_model
from depthformer.losses.photometric import reprojection_losses
from depthformer.training.diagnostics import motion_agreement, motion_errors
from depthformer.viz.files import write_json

FAR_M = 1e4  # the rotation-only warp's depth
WARPS = ("truth", "rotation_only", "teacher", "decoded")


def _warp_errors(batch: FrameBatch, teacher: torch.Tensor, decoded: torch.Tensor, T_pred: torch.Tensor):
    """Per warp of :data:`WARPS`, the (sum, count) of the photometric error over seen pixels."""
    gt = batch.depth_gt
    truth = torch.where(gt > 0, gt, torch.full_like(gt, FAR_M))  # unknown (sky): far
    warps = {
        "truth": (truth, batch.T_ctx_tgt_gt),
        "rotation_only": (torch.full_like(gt, FAR_M), batch.T_ctx_tgt_gt),
        "teacher": (teacher, T_pred),
        "decoded": (decoded, T_pred),
    }
    sums = {}
    for name, (depth, T) in warps.items():
        r = reprojection_losses(batch.target_photo, batch.contexts_photo, depth, batch.K, T, automask=False)
        sums[name] = ((r.loss * r.mask).sum(), r.mask.sum())
    return sums


def _tail(values: torch.Tensor) -> dict | None:
    """The 90th percentile and the maximum of per-pair errors (degrees): a median can hide the
    few pairs whose volume a large error ruins, and the depth's mean error counts those frames."""
    if not values.numel():
        return None
    return {"p90": round(float(values.quantile(0.9)), 3), "max": round(float(values.max()), 3)}


def _frame_abs_rel(depth: torch.Tensor, gt: torch.Tensor) -> list[float]:
    """Per frame, the AbsRel of (B, 1, h, w) ``depth`` against (B, 1, H, W) true depth after the
    protocol's per-image median scaling, over the pixels with truth in (1 mm, 80 m); NaN for a frame
    without any."""
    if depth.shape[-2:] != gt.shape[-2:]:
        depth = F.interpolate(depth, size=gt.shape[-2:], mode="bilinear", align_corners=False)
    out = []
    for pred, true in zip(depth[:, 0].double(), gt[:, 0].double()):
        mask = (true > 1e-3) & (true < 80.0)
        if not mask.any():
            out.append(float("nan"))
            continue
        p, t = pred[mask], true[mask]
        p = (p * t.median() / p.median().clamp_min(1e-12)).clamp(1e-3, 80.0)
        out.append(float(((p - t).abs() / t).mean()))
    return out


def _spearman(x: list[float], y: list[float]) -> float | None:
    """Rank correlation of the finite pairs (None for fewer than 3)."""
    pairs = [(a, b) for a, b in zip(x, y) if a == a and b == b]  # NaN != NaN
    if len(pairs) < 3:
        return None
    ranks = [torch.tensor(v, dtype=torch.float64).argsort().argsort().double() for v in zip(*pairs)]
    a, b = (r - r.mean() for r in ranks)
    denominator = float(a.norm() * b.norm())
    return round(float((a * b).sum()) / denominator, 3) if denominator else None


def frames_report(frames: dict[str, list[float]]) -> dict:
    """Per frame of the matching context: the rotation and direction errors and the decoded and
    teacher AbsRel, with the rank correlation of the rotation error and the decoded depth's excess
    over its teacher, and the decoded AbsRel of the tenth of frames with the largest rotation
    errors against the rest: whether a few bad poses carry the mean."""
    rotation, decoded, teacher = frames["rotation_error_deg"], frames["decoded_abs_rel"], frames["teacher_abs_rel"]
    excess = [d - t for d, t in zip(decoded, teacher)]
    order = sorted(range(len(rotation)), key=lambda i: -rotation[i] if rotation[i] == rotation[i] else 0.0)
    top = order[: max(1, len(order) // 10)]
    rest = [i for i in order if i not in top]

    def mean(indices: list[int]) -> float | None:
        values = [decoded[i] for i in indices if decoded[i] == decoded[i]]
        return round(sum(values) / len(values), 4) if values else None

    return {
        **{k: [round(v, 4) for v in values] for k, values in frames.items()},
        "spearman_rotation_vs_decoded_excess": _spearman(rotation, excess),
        "decoded_abs_rel_worst_rotation_tenth": mean(top),
        "decoded_abs_rel_other_frames": mean(rest),
    }


def pose_agreement(model, loader, device: torch.device, source: str) -> dict:
    """The predicted camera motion against a true one (``T_ctx_tgt_gt``, e.g. KITTI's OXTS)
    over ``loader``'s batches, for data without dense true depth: direction cosine (mean),
    length ratio and rotation error (medians) over the moving pairs."""
    parts: list[list[torch.Tensor]] = [[], [], [], []]
    model.eval()
    with torch.no_grad():
        for batch in loader:
            if batch.T_ctx_tgt_gt is None:
                raise ValueError("pose_agreement: the frames carry no true camera motion (T_ctx_tgt_gt)")
            batch = batch.to(device)
            for part, values in zip(parts, motion_agreement(model(batch).T_ctx_tgt.float(), batch.T_ctx_tgt_gt.float())):
                part.append(values.cpu())
    cosine, ratio, angle, direction = (torch.cat(p) for p in parts)
    n = int(cosine.numel())
    return {
        "pose_source": source,
        "translation_cosine_mean": round(float(cosine.mean()), 3) if n else None,
        "translation_ratio_median": round(float(ratio.median()), 5) if n else None,
        "rotation_error_deg_median": round(float(angle.median()), 3) if n else None,
        "translation_direction_error_deg_median": round(float(direction.median()), 3) if n else None,
        "rotation_error_deg_tail": _tail(angle),
        "translation_direction_error_deg_tail": _tail(direction),
        "moving_pairs": n,
    }


def geometry_fit(model, loader, device: torch.device) -> dict:
    """The probe over ``loader``'s batches (:class:`FrameBatch` with ``depth_gt`` and
    ``T_ctx_tgt_gt``); returns the JSON-ready report described in the module docstring."""
    totals = {name: [0.0, 0.0] for name in WARPS}
    cosines, ratios, angles, directions = [], [], [], []
    frames: dict[str, list[float]] = {k: [] for k in ("rotation_error_deg", "direction_error_deg",
                                                       "decoded_abs_rel", "teacher_abs_rel")}  # fmt: skip
    model.eval()
    with torch.no_grad():
        for batch in loader:
            if batch.depth_gt is None or batch.T_ctx_tgt_gt is None:
                raise ValueError(
                    "probe_geometry: the test frames carry no true depth and poses (synthetic data only)"
                )
            batch = batch.to(device)
            out = model(batch)
            T_pred = out.T_ctx_tgt.float()
            for name, (s, n) in _warp_errors(
                batch, out.teacher_depths[0].float(), out.depths[0].float(), T_pred
            ).items():
                totals[name][0] += float(s)
                totals[name][1] += float(n)
            m = batch.context_index(model.matching_offset)  # the frames' own errors, for the volume's context
            _, _, rotation, direction, _ = motion_errors(T_pred[:, m], batch.T_ctx_tgt_gt[:, m].float())
            frames["rotation_error_deg"] += rotation.tolist()
            frames["direction_error_deg"] += direction.tolist()
            frames["decoded_abs_rel"] += _frame_abs_rel(out.depths[0].float(), batch.depth_gt.float())
            frames["teacher_abs_rel"] += _frame_abs_rel(out.teacher_depths[0].float(), batch.depth_gt.float())
            cosine, ratio, angle, direction = motion_agreement(T_pred, batch.T_ctx_tgt_gt.float())
            cosines.append(cosine)
            ratios.append(ratio)
            angles.append(angle)
            directions.append(direction)
    error = {name: s / max(n, 1.0) for name, (s, n) in totals.items()}
    parallax = error["rotation_only"] - error["truth"]

    def explained(name: str) -> float:
        return (error["rotation_only"] - error[name]) / parallax if parallax > 0 else float("nan")

    cosine, ratio, angle, direction = (torch.cat(v) for v in (cosines, ratios, angles, directions))
    return {
        "photometric_error": {k: round(v, 5) for k, v in error.items()},
        "parallax_explained": {
            "teacher": round(explained("teacher"), 3),
            "decoded": round(explained("decoded"), 3),
        },
        "translation_cosine_mean": round(float(cosine.mean()), 3) if cosine.numel() else None,
        "translation_ratio_median": round(float(ratio.median()), 5) if ratio.numel() else None,
        "rotation_error_deg_median": round(float(angle.median()), 3) if angle.numel() else None,
        "translation_direction_error_deg_median": round(float(direction.median()), 3) if direction.numel() else None,
        "rotation_error_deg_tail": _tail(angle),
        "translation_direction_error_deg_tail": _tail(direction),
        "moving_pairs": int(cosine.numel()),
        "frames": frames_report(frames),
    }


BAND_WARPS = ("truth", "teacher", "decoded", "context")


def photometric_by_parallax(model, loader, device: torch.device) -> dict:
    """The photometric error of each warp of :data:`BAND_WARPS` per band of true grid parallax.

    Each warp is ``L_p`` (minimum over the batch's contexts — the evaluation split has ``t−1``
    alone, the matching context whose parallax makes the bands — no auto-masking) of that depth with the
    model's own poses, except ``truth`` (true depth and poses); ``context`` is ``D̂_C``. The
    pixels counted have true depth and are seen by every warp.

    Returns:
        ``{"bands": [[lo, hi], ...], "pixels": [...], "error": {warp: [...]},
        "truth_below": {"teacher": [...], "decoded": [...]}}``, the last the share of the band's
        pixels where the truth's error is the smaller (the last band's ``hi`` is None: open).
    """
    edges = [*PARALLAX_BANDS, float("inf")]
    n_bands = len(PARALLAX_BANDS)
    errors = {name: torch.zeros(n_bands, dtype=torch.float64) for name in BAND_WARPS}
    below = {name: torch.zeros(n_bands, dtype=torch.float64) for name in ("teacher", "decoded")}
    counts = torch.zeros(n_bands, dtype=torch.float64)
    model.eval()
    with torch.no_grad():
        for batch in loader:
            if batch.depth_gt is None or batch.T_ctx_tgt_gt is None:
                raise ValueError("probe_geometry: the test frames carry no true depth and poses (synthetic data only)")
            batch = batch.to(device)
            out = model(batch)
            T_pred, gt = out.T_ctx_tgt.float(), batch.depth_gt
            warps = {
                "truth": (torch.where(gt > 0, gt, torch.full_like(gt, FAR_M)), batch.T_ctx_tgt_gt),
                "teacher": (out.teacher_depths[0].float(), T_pred),
                "decoded": (out.depths[0].float(), T_pred),
                "context": (out.context_depth.float(), T_pred),
            }
            per_pixel, seen = {}, gt > 0
            for name, (depth, T) in warps.items():
                r = reprojection_losses(batch.target_photo, batch.contexts_photo, depth, batch.K, T, automask=False)
                per_pixel[name], seen = r.loss, seen & r.mask
            m = batch.context_index(model.matching_offset)
            for i in range(gt.shape[0]):
                parallax = grid_parallax(gt[i, 0].double().cpu(), batch.K[i].double().cpu(),
                                         batch.T_ctx_tgt_gt[i, m].double().cpu())  # fmt: skip
                band = torch.bucketize(parallax, torch.tensor(edges[1:-1], dtype=torch.float64), right=True)
                keep = seen[i, 0].cpu()
                band = band[keep]
                counts += torch.bincount(band, minlength=n_bands).double()
                err = {name: e[i, 0].cpu()[keep].double() for name, e in per_pixel.items()}
                for name in BAND_WARPS:
                    errors[name] += torch.bincount(band, weights=err[name], minlength=n_bands)
                for name in below:
                    below[name] += torch.bincount(band, weights=(err["truth"] < err[name]).double(), minlength=n_bands)
    share = counts.clamp_min(1.0)
    return {
        "bands": [[lo, hi if hi < float("inf") else None] for lo, hi in itertools.pairwise(edges)],
        "pixels": counts.long().tolist(),
        "error": {name: [round(float(v), 5) for v in total / share] for name, total in errors.items()},
        "truth_below": {name: [round(float(v), 4) for v in total / share] for name, total in below.items()},
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--out", type=Path, default=None, help="JSON record")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override of the checkpoint's, e.g. data.synthetic.val_seeds=[0] (training frames)")
    parser.add_argument("--by-parallax", action="store_true",
                        help="also the error of every warp per band of true grid parallax")
    args = parser.parse_args(argv)
    device = torch.device(args.device)
    loaded = load_model(args.checkpoint, device, None, args.overrides)
    dataset = evaluation_dataset(loaded.config, "synthetic", None)
    loader = DataLoader(dataset, batch_size=args.batch_size, collate_fn=collate_frames)  # keeps depth_gt
    report = {"benchmark": "probe_geometry", "checkpoint": str(args.checkpoint), "step": loaded.step,
              **geometry_fit(loaded.model, loader, device)}  # fmt: skip
    e, x = report["photometric_error"], report["parallax_explained"]
    print(f"step {loaded.step}: photometric error truth {e['truth']:.4f}, rotation only {e['rotation_only']:.4f}, "
          f"teacher {e['teacher']:.4f}, decoded {e['decoded']:.4f}; parallax explained teacher {x['teacher']:.2f}, "
          f"decoded {x['decoded']:.2f}; translation cos {report['translation_cosine_mean']}, "
          f"length ratio {report['translation_ratio_median']}, "
          f"rotation error {report['rotation_error_deg_median']} deg (p90/max {report['rotation_error_deg_tail']}), "
          f"translation direction error {report['translation_direction_error_deg_median']} deg "
          f"(p90/max {report['translation_direction_error_deg_tail']})")  # fmt: skip
    f = report["frames"]
    print(f"per frame: rank correlation of the rotation error and decoded-minus-teacher AbsRel "
          f"{f['spearman_rotation_vs_decoded_excess']}; decoded AbsRel of the tenth with the largest rotation "
          f"errors {f['decoded_abs_rel_worst_rotation_tenth']}, of the others {f['decoded_abs_rel_other_frames']}")
    if args.by_parallax:
        bands = report["photometric_by_parallax"] = photometric_by_parallax(loaded.model, loader, device)
        heads = "".join(f"{lo:>5g}-{'' if hi is None else f'{hi:g}':<4s}" for lo, hi in bands["bands"])
        print(f"photometric error by grid parallax\n{'warp':16s}{heads}\n{'pixels':16s}"
              + "".join(f"{n:>10d}" for n in bands["pixels"]))  # fmt: skip
        for name, values in [*bands["error"].items(), *((f"truth < {k}", v) for k, v in bands["truth_below"].items())]:
            print(f"{name:16s}" + "".join(f"{v:10.4f}" for v in values))
    if args.out is not None:
        write_json(args.out, report)
    return report


if __name__ == "__main__":
    main()

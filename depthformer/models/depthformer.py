"""DepthFormer assembled: matching, epipolar transformer, decoding, depth, teacher and pose.

See docs/design.md: model.

Read top to bottom, one forward pass is:

1. poses ``T_ctx_tgt`` for every context frame from the pose network (§2.7), or the batch's
   known camera motion with ``pose_source="dataset"``;
2. matching features of the target and of the matching context ``t−1`` (§2.1), at H/4×W/4;
3. the epipolar transformer's cross-attention cost volume over the depth bins, with the
   detached predicted pose (§2.2);
4. high-response depth ``D̂_H`` and confidence; columns masked for the decoder (§2.3, ``volume_mask``);
5. context adjustment ``D̂_H → D̂_C`` (§2.4);
6. the multi-frame depth network fed the masked cost volume (§2.5), and the single-frame
   teacher (§2.6);
7. optionally, the no-grad SAD and SSIM arg-min depths of the same features (Table 2).
"""

from __future__ import annotations

import torch
import torch.nn as nn

from depthformer.data.batch import FrameBatch
from depthformer.errors import InputError
from depthformer.geometry import depth_bins, invert_se3, pose_vector_to_matrix, scale_intrinsics
from depthformer.geometry.bins import spaced_bins
from depthformer.models.attention import EpipolarTransformer
from depthformer.models.decoding import VOLUME_MASKS, ContextAdjustment, high_response_depth, mask_cost_volume
from depthformer.models.depth_net import DepthNet
from depthformer.models.matching import MatchingFeatureNet
from depthformer.models.outputs import CostVolumeOutput, DepthFormerOutput, MatchingOutput
from depthformer.models.plane_sweep import sad_argmin_depth, ssim_argmin_depth
from depthformer.models.pose_net import PoseNet
from depthformer.ops import EpipolarSource

POSE_SOURCES = ("network", "dataset")


class DepthFormer(nn.Module):
    """The whole model; ``model(batch) -> DepthFormerOutput``.

    Args:
        matching: feature network shared by target and context.
        transformer: epipolar cross-attention stack.
        context_adjustment: ``D̂_H → D̂_C`` refinement.
        depth_net: multi-frame depth network (``num_bins`` = D).
        teacher: single-frame depth network (``num_bins`` = 0).
        pose_net: pose network.
        num_bins, min_depth, max_depth, bin_spacing: the depth candidates (docs/design.md: geometry).
        high_response_radius: window half-width ``s`` of ``D̂_H``.
        confidence_threshold: ``λ_min``.
        volume_mask: which cost-volume columns the depth network sees
            (:func:`~depthformer.models.decoding.mask_cost_volume`).
        pose_rotation: ``"euler"`` or ``"axis_angle"``, how the pose vector is read.
        matching_offset: the context frame used for the cost volume (``-1``).
        adaptive_bins: track the teacher's depth range with an EMA (ManyDepth), else fixed.
        adaptive_momentum: EMA momentum of the adaptive range.
        pose_source: ``"network"`` (the pose network) or ``"dataset"`` (every batch's
            ``T_ctx_tgt_gt``; the pose network is then not run).
    """

    def __init__(
        self,
        matching: MatchingFeatureNet,
        transformer: EpipolarTransformer,
        context_adjustment: ContextAdjustment,
        depth_net: DepthNet,
        teacher: DepthNet,
        pose_net: PoseNet,
        num_bins: int = 128,
        min_depth: float = 0.1,
        max_depth: float = 100.0,
        bin_spacing: str = "sid",
        high_response_radius: int = 1,
        confidence_threshold: float = 0.1,
        volume_mask: str = "confidence",
        pose_rotation: str = "euler",
        matching_offset: int = -1,
        adaptive_bins: bool = False,
        adaptive_momentum: float = 0.99,
        pose_source: str = "network",
    ) -> None:
        super().__init__()
        if depth_net.num_bins != num_bins or teacher.num_bins != 0:
            raise ValueError(f"depth_net must take {num_bins} bins and the teacher none")
        if volume_mask not in VOLUME_MASKS:
            raise ValueError(f"volume_mask: expected one of {VOLUME_MASKS}, got {volume_mask!r}")
        if pose_source not in POSE_SOURCES:
            raise ValueError(f"pose_source: expected one of {POSE_SOURCES}, got {pose_source!r}")
        self.matching, self.transformer = matching, transformer
        self.context_adjustment, self.depth_net, self.teacher, self.pose_net = (
            context_adjustment, depth_net, teacher, pose_net
        )
        self.num_bins, self.bin_spacing = num_bins, bin_spacing
        self.high_response_radius, self.confidence_threshold = high_response_radius, confidence_threshold
        self.volume_mask = volume_mask
        self.pose_rotation, self.matching_offset, self.pose_source = pose_rotation, matching_offset, pose_source
        self.adaptive_bins, self.adaptive_momentum = adaptive_bins, adaptive_momentum
        # The bin range lives in buffers so an adaptive range is saved with the weights.
        self.register_buffer("bin_range", torch.tensor([min_depth, max_depth], dtype=torch.float32))
        # The bins themselves are cached (recomputed only when an adaptive range moves), so the
        # forward pass never reads the range back to the host.
        self.register_buffer("bins", depth_bins(num_bins, min_depth, max_depth, bin_spacing))

    # ------------------------------------------------------------------ pieces

    def predict_poses(self, target: torch.Tensor, contexts: torch.Tensor, offsets: tuple[int, ...]) -> torch.Tensor:
        """Target → context transforms from the pose network (docs/design.md: model).

        A previous frame (offset < 0) is fed as ``(I_ctx, I_tgt)`` and the result inverted, a
        later one as ``(I_tgt, I_ctx)`` (ManyDepth), so the network always sees time forwards.

        Args:
            target: (B, 3, H, W) network input of frame t.
            contexts: (B, N, 3, H, W) context frames, ordered as ``offsets``.

        Returns:
            (B, N, 4, 4) ``T_ctx_tgt``.
        """
        poses = []
        for n, offset in enumerate(offsets):
            if offset < 0:
                T = invert_se3(pose_vector_to_matrix(self.pose_net(contexts[:, n], target), self.pose_rotation))
            else:
                T = pose_vector_to_matrix(self.pose_net(target, contexts[:, n]), self.pose_rotation)
            poses.append(T)
        return torch.stack(poses, dim=1)

    def poses(self, batch: FrameBatch) -> torch.Tensor:
        """(B, N, 4, 4) ``T_ctx_tgt`` of every context: :meth:`predict_poses`, or the batch's own.

        Raises:
            InputError: ``pose_source="dataset"`` and the batch carries no ``T_ctx_tgt_gt``
                (e.g. ``predict`` on a frame folder with such a checkpoint).
        """
        if self.pose_source == "network":
            return self.predict_poses(batch.target, batch.contexts, batch.context_offsets)
        if batch.T_ctx_tgt_gt is None:
            raise InputError(
                "model.pose_source=dataset: the batch carries no camera motion (T_ctx_tgt_gt); synthetic "
                "and DDAD frames have it, KITTI needs data.load_poses=true, a frame folder has none"
            )
        return batch.T_ctx_tgt_gt.to(batch.target.device, batch.K.dtype)

    def depth_bins(self, batch_size: int) -> torch.Tensor:
        """(B, D) depth candidates in metres from the current range."""
        return self.bins.expand(batch_size, -1).clone()  # a copy: the buffer may move later

    @torch.no_grad()
    def update_bin_range(self, teacher_depth: torch.Tensor) -> None:
        """EMA of the teacher's depth range (ManyDepth's adaptive bins); no-op when off."""
        if not self.adaptive_bins:
            return
        m = self.adaptive_momentum
        observed = torch.stack([teacher_depth.min(), teacher_depth.max()]).float()
        self.bin_range.mul_(m).add_((1 - m) * observed)
        # On the device (no .tolist(): that would sync the stream every training step), in float64
        # like depth_bins; in place, so DistributedDataParallel's buffer broadcast keeps seeing
        # the same tensor. The range stays inside the decoder's (0, ∞): no check needed.
        lo, hi = self.bin_range.double().reshape(2, 1)
        self.bins.copy_(spaced_bins(lo, hi, self.num_bins, self.bin_spacing))

    def match(
        self, batch: FrameBatch, T_match: torch.Tensor, backend: str | None = None
    ) -> tuple[torch.Tensor, EpipolarSource, CostVolumeOutput]:
        """Matching features and the epipolar cost volume of target and matching context (§2.1–2.2).

        Args:
            batch: as :meth:`forward`; its ``matching_offset`` context is matched (the target
                itself with the identity pose for samples flagged ``matching_augmented``).
            T_match: (B, 4, 4) ``T_ctx_tgt`` of the matching context: the detached predicted
                pose in :meth:`forward`, the true one for depth-supervised matcher pre-training.
            backend: epipolar attention backend (None: the transformer's default).

        Returns:
            ``f_tgt`` (B, C, h, w) target features, the :class:`EpipolarSource` (context
            features, intrinsics at h×w, pose, bins (B, D) in metres) and the transformer's cost.
        """
        target, B = batch.target, batch.batch_size
        H, W = target.shape[-2:]
        augmented = batch.matching_augmented.to(target.device)
        context = batch.contexts[:, batch.context_index(self.matching_offset)]
        ctx_image = torch.where(augmented[:, None, None, None], target, context)
        features = self.matching(torch.cat([target, ctx_image]))  # (2B, C, h, w)
        f_tgt, f_ctx = features[:B], features[B:]
        h, w = f_tgt.shape[-2:]
        eye = torch.eye(4, dtype=T_match.dtype, device=target.device).expand(B, 4, 4)
        T_match = torch.where(augmented[:, None, None], eye, T_match)
        source = EpipolarSource(
            context=f_ctx, K=scale_intrinsics(batch.K, w / W, h / H), T_ctx_tgt=T_match, depth_bins=self.depth_bins(B)
        )
        return f_tgt, source, self.transformer(f_tgt, source, backend=backend)

    def matching_depths(
        self, batch: FrameBatch, T_match: torch.Tensor, backend: str | None = None
    ) -> tuple[MatchingOutput, torch.Tensor, EpipolarSource]:
        """The matcher's depths from :meth:`match`: ``D̂_H`` and confidence (§2.3), ``D̂_C`` (§2.4).

        Args and the source: as :meth:`match`. Returns the :class:`MatchingOutput`, the target
        features (B, C, h, w) and the :class:`EpipolarSource`.
        """
        f_tgt, source, cost = self.match(batch, T_match, backend)
        depth_hr, confidence = high_response_depth(cost.attention, source.depth_bins, self.high_response_radius)
        depth_ctx = self.context_adjustment(depth_hr, batch.target)
        return MatchingOutput(depth_hr, depth_ctx, confidence, cost, source.depth_bins), f_tgt, source

    # ------------------------------------------------------------------ forward

    def forward(
        self, batch: FrameBatch, backend: str | None = None, compute_baselines: bool = False
    ) -> DepthFormerOutput:
        """Every output of the model (docs/design.md: model) for a batch.

        Args:
            batch: target (B, 3, H, W), contexts (B, N, 3, H, W) including ``matching_offset``,
                K (B, 3, 3) at H×W; H and W multiples of 32. Samples flagged
                ``matching_augmented`` match the target against itself with the identity pose.
            backend: epipolar attention backend (None: the transformer's default).
            compute_baselines: also compute the SAD and SSIM arg-min depths (no gradient).
        """
        target = batch.target
        T_ctx_tgt = self.poses(batch)  # (B, N, 4, 4)

        T_match = T_ctx_tgt[:, batch.context_index(self.matching_offset)].detach()
        matched, f_tgt, source = self.matching_depths(batch, T_match, backend)
        masked_volume, _ = mask_cost_volume(
            matched.cost_volume.attention, matched.confidence, matched.cost_volume.valid, self.volume_mask,
            self.confidence_threshold,
        )
        depths = self.depth_net(target, masked_volume)
        teacher_depths = self.teacher(target)
        if self.training:
            self.update_bin_range(teacher_depths[0])

        sad = ssim = None
        if compute_baselines:
            with torch.no_grad():
                sad = sad_argmin_depth(f_tgt.detach(), _detached(source))
                ssim = ssim_argmin_depth(f_tgt.detach(), _detached(source))
        return DepthFormerOutput(
            depths=depths,
            teacher_depths=teacher_depths,
            high_response_depth=matched.high_response_depth,
            context_depth=matched.context_depth,
            confidence=matched.confidence,
            cost_volume=matched.cost_volume,
            depth_bins=matched.depth_bins,
            T_ctx_tgt=T_ctx_tgt,
            matching_offset=self.matching_offset,
            sad_depth=sad,
            ssim_depth=ssim,
        )


def _detached(source: EpipolarSource) -> EpipolarSource:
    return EpipolarSource(
        context=source.context.detach(), K=source.K, T_ctx_tgt=source.T_ctx_tgt, depth_bins=source.depth_bins
    )

"""The one place where configuration becomes constructor arguments."""

from __future__ import annotations

import logging
from pathlib import Path

from depthformer.config import ModelConfig
from depthformer.errors import InputError
from depthformer.models.attention import EpipolarTransformer
from depthformer.models.decoding import ContextAdjustment
from depthformer.models.depth_net import DepthNet
from depthformer.models.depthformer import DepthFormer
from depthformer.models.matching import MatchingFeatureNet
from depthformer.models.pose_net import PoseNet
from depthformer.models.resnet import load_pretrained

logger = logging.getLogger(__name__)


def build_model(cfg: ModelConfig, pretrained: str | Path | None = None) -> DepthFormer:
    """Build DepthFormer from its config.

    Args:
        cfg: the model section of the config.
        pretrained: a torchvision-format ResNet state_dict file loaded into the depth, teacher
            and pose ResNets (overrides ``cfg.pretrained``); nothing is ever downloaded.

    Raises:
        InputError: the pretrained file is missing or not a ResNet state_dict of that depth.
    """
    model = DepthFormer(
        matching=MatchingFeatureNet(
            out_channels=cfg.matching_channels, recompute_full_resolution=cfg.memory_budget_gb is not None
        ),
        transformer=EpipolarTransformer(
            channels=cfg.matching_channels,
            heads=cfg.attention_heads,
            layers=cfg.attention_layers,
            self_attention=cfg.self_attention,
            candidate_heads=cfg.attention_heads,
            memory_budget_gb=cfg.memory_budget_gb,
            backend=cfg.attention_backend,
        ),
        context_adjustment=ContextAdjustment(num_blocks=cfg.context_blocks, channels=cfg.context_channels),
        depth_net=DepthNet(
            cfg.num_bins, cfg.min_depth, cfg.max_depth, cfg.resnet_layers, cfg.num_scales,
            initial_depth=cfg.initial_depth, volume_scale=cfg.volume_scale,
        ),
        teacher=DepthNet(
            0, cfg.min_depth, cfg.max_depth, cfg.resnet_layers, cfg.num_scales, initial_depth=cfg.initial_depth
        ),
        pose_net=PoseNet(cfg.resnet_layers, cfg.pose_translation_scale),
        num_bins=cfg.num_bins,
        min_depth=cfg.min_depth,
        max_depth=cfg.max_depth,
        bin_spacing=cfg.bin_spacing,
        high_response_radius=cfg.high_response_radius,
        confidence_threshold=cfg.confidence_threshold,
        volume_mask=cfg.volume_mask,
        pose_rotation=cfg.pose_rotation,
        adaptive_bins=cfg.adaptive_bins,
        adaptive_momentum=cfg.adaptive_bins_momentum,
        pose_source=cfg.pose_source,
    )
    path = pretrained if pretrained is not None else cfg.pretrained
    if path:
        path = Path(path)
        if not path.is_file():
            raise InputError(f"{path}: pretrained ResNet weights not found")
        try:
            for encoder in (model.depth_net.encoder, model.teacher.encoder, model.pose_net.encoder):
                load_pretrained(encoder, path)
        except ValueError as err:
            raise InputError(str(err)) from None
        logger.info("loaded pretrained ResNet-%d weights from %s", cfg.resnet_layers, path)
    return model


def count_parameters(model: DepthFormer) -> dict[str, int]:
    """Parameter count of each network and the total (frozen parameters included, buffers not)."""
    parts = {
        "matching": model.matching,
        "transformer": model.transformer,
        "context_adjustment": model.context_adjustment,
        "depth_net": model.depth_net,
        "teacher": model.teacher,
        "pose_net": model.pose_net,
    }
    counts = {name: sum(p.numel() for p in m.parameters()) for name, m in parts.items()}
    counts["total"] = sum(counts.values())
    return counts

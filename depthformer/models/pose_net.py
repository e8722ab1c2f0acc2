"""Pose network (paper supp., the Monodepth2/ManyDepth pose net).

A ResNet on two RGB images stacked along channels (6 input channels; pretrained RGB ``conv1``
weights are duplicated and halved by :func:`depthformer.models.resnet.load_pretrained`), then
``1×1 conv 512→256, ReLU, 3×3 conv 256→256, ReLU, 3×3 conv 256→256, ReLU, 1×1 conv 256→6``,
a global average pool and a ×0.01 scale, which keeps the initial motion small.

Sense of the output, as in ManyDepth: ``forward(image_a, image_b)`` predicts the relative
motion from ``a`` to ``b``. For a context frame *before* the target the caller feeds
``(I_ctx, I_tgt)`` and inverts the resulting transform to obtain ``T_ctx_tgt``; for a context
frame after the target it feeds ``(I_tgt, I_ctx)`` and uses the transform as is. Converting the
vector to a matrix (and the choice of Euler angles or axis-angle) is left to
:func:`depthformer.geometry.pose_vector_to_matrix`.
"""

from __future__ import annotations

import torch
from torch import nn

from depthformer.models.resnet import ResNetEncoder

POSE_SCALE = 0.01
POSE_CHANNELS = 256


class PoseNet(nn.Module):
    """Relative 6-DoF motion between two images.

    Args:
        num_layers: ResNet depth, 18 or 34.
        translation_scale: the scale of the translation outputs (the rotation keeps
            ``POSE_SCALE``); ×0.01 by default.
    """

    def __init__(self, num_layers: int = 18, translation_scale: float = POSE_SCALE) -> None:
        super().__init__()
        if translation_scale <= 0:
            raise ValueError(f"translation_scale: expected > 0, got {translation_scale}")
        scale = torch.tensor([translation_scale] * 3 + [POSE_SCALE] * 3)
        self.register_buffer("output_scale", scale, persistent=False)
        self.encoder = ResNetEncoder(num_layers=num_layers, in_channels=6)
        deepest = self.encoder.num_ch_enc[-1]
        self.decoder = nn.Sequential(
            nn.Conv2d(deepest, POSE_CHANNELS, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(POSE_CHANNELS, POSE_CHANNELS, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(POSE_CHANNELS, POSE_CHANNELS, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(POSE_CHANNELS, 6, 1),
        )

    def forward(self, image_a: torch.Tensor, image_b: torch.Tensor) -> torch.Tensor:
        """Predict the motion from ``image_a`` to ``image_b``.

        Args:
            image_a: (B, 3, H, W) first image in [0, 1] (``I_ctx`` for a previous context frame).
            image_b: (B, 3, H, W) second image in [0, 1] (``I_tgt`` for a previous context frame).

        Returns:
            (B, 6) pose vector: translation ``(tx, ty, tz)`` in metres, then a rotation
            3-vector in radians (Euler angles or axis-angle, as the caller interprets it).
        """
        if image_a.dim() != 4 or image_a.shape[1] != 3:
            raise ValueError(f"image_a: expected shape (B, 3, H, W), got {tuple(image_a.shape)}")
        if image_b.shape != image_a.shape:
            raise ValueError(
                f"image_b: expected the shape of image_a {tuple(image_a.shape)}, got {tuple(image_b.shape)}"
            )
        deepest = self.encoder(torch.cat([image_a, image_b], dim=1))[-1]  # (B, 512, H/32, W/32)
        out = self.decoder(deepest)  # (B, 6, H/32, W/32)
        return self.output_scale.to(out.dtype) * out.mean(dim=(2, 3))  # (B, 6)

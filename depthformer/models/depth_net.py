"""Multi-frame depth network and single-frame teacher (paper §3.3.3).

Encoder: a ResNet-18/34 of the target image. For the multi-frame network (``num_bins > 0``)
the ``layer1`` output (64 ch at H/4) is concatenated with the masked cost volume
(``num_bins`` ch at H/4) and fused by a 3×3 conv + batch norm + ReLU back to 64 ch before
``layer2 … layer4`` (as ManyDepth does; the decoder's H/4 skip is the un-fused ``layer1``
output, also as in ManyDepth). With ``num_bins == 0`` it is the single-frame teacher, the same
network without the cost volume.

The volume is head-averaged attention, a distribution over the ``D`` bins (``1/D`` per bin when
uniform). ``volume_scale="probability"`` concatenates it as it is beside the ``layer1`` features
(the paper); ``"bins"`` multiplies it by ``D`` first (1 per bin when uniform, a zeroed column
stays 0). The scale matters for learning, not for what the network can express: Adam moves the
fusion conv's weights by about the learning rate per step whatever their gradient, so the
volume's part of the fused features changes per step in proportion to the volume's own size.

Decoder (Monodepth2-style, supp. Table a): at each level a 3×3 conv, nearest ×2 upsampling,
concatenation with the encoder skip and a second 3×3 conv; every conv is reflection-padded and
followed by batch norm and ReLU (paper §3.3.3; Monodepth2 uses ELU without norm). Channels
256, 128, 64, 32, 32 from H/16 to H. Heads: 3×3 conv + sigmoid mapped linearly to inverse depth
in ``[1/max_depth, 1/min_depth]``, returned as depth.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from depthformer.models.resnet import ResNetEncoder

# Decoder channels at level i (resolution H / 2**i), i = 0 … 4.
DECODER_CHANNELS = (32, 32, 64, 128, 256)
# How the cost volume is scaled before the fusion conv (see the module docstring).
VOLUME_SCALES = ("probability", "bins")
# Smallest image side: the 1/32 features must be at least 2 pixels for the decoder's reflection padding.
MIN_SIZE = 64


def _conv_block(in_channels: int, out_channels: int) -> nn.Sequential:
    """Reflection-padded 3×3 conv + batch norm + ReLU."""
    return nn.Sequential(
        nn.ReflectionPad2d(1),
        nn.Conv2d(in_channels, out_channels, 3, bias=False),
        nn.BatchNorm2d(out_channels),
        nn.ReLU(inplace=True),
    )


def sigmoid_to_depth(sigmoid: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """Map a sigmoid output linearly to inverse depth in ``[1/max_depth, 1/min_depth]``.

    Args:
        sigmoid: (...) values in [0, 1].
        min_depth: nearest depth in metres (``sigmoid = 1``).
        max_depth: farthest depth in metres (``sigmoid = 0``).

    Returns:
        (...) z-depth in metres, in ``[min_depth, max_depth]``.
    """
    min_inv, max_inv = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (min_inv + (max_inv - min_inv) * sigmoid)


def depth_to_sigmoid(depth: float, min_depth: float, max_depth: float) -> float:
    """Inverse of :func:`sigmoid_to_depth`: the sigmoid value that maps to ``depth`` metres.

    Raises:
        ValueError: ``depth`` is not strictly inside ``(min_depth, max_depth)``.
    """
    if not min_depth < depth < max_depth:
        raise ValueError(f"depth: expected {min_depth} < depth < {max_depth}, got {depth}")
    return (1.0 / depth - 1.0 / max_depth) / (1.0 / min_depth - 1.0 / max_depth)


class DepthDecoder(nn.Module):
    """Multi-scale depth decoder with skip connections (supp. Table a).

    Args:
        num_ch_enc: channels of the five encoder maps, finest (H/2) first.
        num_scales: output scales, 1 … 5; scale ``s`` has resolution H / 2**s.
        min_depth: nearest predictable depth in metres.
        max_depth: farthest predictable depth in metres.
    """

    def __init__(
        self,
        num_ch_enc: tuple[int, ...] = ResNetEncoder.num_ch_enc,
        num_scales: int = 4,
        min_depth: float = 0.1,
        max_depth: float = 100.0,
    ) -> None:
        super().__init__()
        if not 1 <= num_scales <= len(DECODER_CHANNELS):
            raise ValueError(f"num_scales: expected 1 … {len(DECODER_CHANNELS)}, got {num_scales}")
        self.num_scales = num_scales
        self.min_depth = min_depth
        self.max_depth = max_depth
        # Level i takes the level-(i+1) output (or the deepest encoder map), upsamples it to
        # H / 2**i and merges the encoder map of that resolution (none at full resolution).
        self.pre_upsample = nn.ModuleList()
        self.post_upsample = nn.ModuleList()
        deepest = len(DECODER_CHANNELS) - 1
        for level, channels in enumerate(DECODER_CHANNELS):
            in_channels = num_ch_enc[-1] if level == deepest else DECODER_CHANNELS[level + 1]
            skip_channels = num_ch_enc[level - 1] if level > 0 else 0
            self.pre_upsample.append(_conv_block(in_channels, channels))
            self.post_upsample.append(_conv_block(channels + skip_channels, channels))
        self.heads = nn.ModuleList(
            nn.Sequential(nn.ReflectionPad2d(1), nn.Conv2d(DECODER_CHANNELS[scale], 1, 3))
            for scale in range(num_scales)
        )

    def forward(self, features: list[torch.Tensor]) -> list[torch.Tensor]:
        """Decode encoder features into depth maps.

        Args:
            features: five maps ``[(B, c0, H/2, W/2), (B, c1, H/4, W/4), …, (B, c4, H/32, W/32)]``.

        Returns:
            ``num_scales`` z-depth maps in metres, finest first:
            ``[(B, 1, H, W), (B, 1, H/2, W/2), …]``, values in ``[min_depth, max_depth]``.
        """
        depths: dict[int, torch.Tensor] = {}
        x = features[-1]
        for level in reversed(range(len(DECODER_CHANNELS))):
            x = self.pre_upsample[level](x)
            x = F.interpolate(x, scale_factor=2.0, mode="nearest")
            if level > 0:
                x = torch.cat([x, features[level - 1]], dim=1)
            x = self.post_upsample[level](x)  # (B, DECODER_CHANNELS[level], H / 2**level, W / 2**level)
            if level < self.num_scales:
                sigmoid = torch.sigmoid(self.heads[level](x))
                depths[level] = sigmoid_to_depth(sigmoid, self.min_depth, self.max_depth)
        return [depths[scale] for scale in range(self.num_scales)]


class DepthNet(nn.Module):
    """ResNet depth network, multi-frame (cost-volume input) or single-frame teacher.

    Args:
        num_bins: depth bins ``D`` of the cost volume fused after ``layer1``; 0 makes the
            single-frame teacher, which takes no cost volume.
        min_depth: nearest predictable depth in metres.
        max_depth: farthest predictable depth in metres.
        num_layers: ResNet depth, 18 or 34.
        num_scales: output scales (1 … 5), finest first.
        initial_depth: metres: the heads' biases are set so that the untrained network's
            depth is centred there (None: PyTorch's initialisation, about 0.2 m at the default
            0.1–100 m range). A run with the true metric motion (``model.pose_source=dataset``)
            needs its depth near the scene's scale from the start: at 0.2 m and a few metres
            of motion every warp leaves the image.
        volume_scale: ``"probability"`` (the volume as given) or ``"bins"`` (× ``num_bins``).
    """

    def __init__(
        self,
        num_bins: int = 0,
        min_depth: float = 0.1,
        max_depth: float = 100.0,
        num_layers: int = 18,
        num_scales: int = 4,
        initial_depth: float | None = None,
        volume_scale: str = "probability",
    ) -> None:
        super().__init__()
        if num_bins < 0:
            raise ValueError(f"num_bins: expected >= 0, got {num_bins}")
        if volume_scale not in VOLUME_SCALES:
            raise ValueError(f"volume_scale: expected one of {VOLUME_SCALES}, got {volume_scale!r}")
        if not 0.0 < min_depth < max_depth:
            raise ValueError(
                f"min_depth, max_depth: expected 0 < min_depth < max_depth, got {min_depth}, {max_depth}"
            )
        self.num_bins = num_bins
        self.volume_scale = volume_scale
        self.encoder = ResNetEncoder(num_layers=num_layers, in_channels=3)
        layer1_channels = self.encoder.num_ch_enc[1]
        self.fusion: nn.Sequential | None = None
        if num_bins > 0:
            self.fusion = nn.Sequential(
                nn.Conv2d(layer1_channels + num_bins, layer1_channels, 3, padding=1, bias=False),
                nn.BatchNorm2d(layer1_channels),
                nn.ReLU(inplace=True),
            )
        self.decoder = DepthDecoder(self.encoder.num_ch_enc, num_scales, min_depth, max_depth)
        if initial_depth is not None:
            try:
                s = depth_to_sigmoid(initial_depth, min_depth, max_depth)
            except ValueError as error:
                raise ValueError(f"initial_depth: {error}") from None
            with torch.no_grad():
                for head in self.decoder.heads:
                    head[1].bias.fill_(math.log(s / (1.0 - s)))  # the logit: the heads' pre-sigmoid centre

    def _check_inputs(self, image: torch.Tensor, cost_volume: torch.Tensor | None) -> None:
        if (image.dim() != 4 or image.shape[1] != 3 or image.shape[2] % 32 or image.shape[3] % 32
                or min(image.shape[2:]) < MIN_SIZE):
            raise ValueError(
                f"image: expected shape (B, 3, H, W) with H, W multiples of 32 and at least {MIN_SIZE} "
                f"(the decoder's reflection padding at 1/32), got {tuple(image.shape)}"
            )
        if self.num_bins == 0:
            if cost_volume is not None:
                raise ValueError("cost_volume: this is a single-frame DepthNet (num_bins=0); pass None")
            return
        batch, _, height, width = image.shape
        expected = (batch, self.num_bins, height // 4, width // 4)
        if cost_volume is None:
            raise ValueError(f"cost_volume: required by a multi-frame DepthNet, expected shape {expected}")
        if tuple(cost_volume.shape) != expected:
            raise ValueError(f"cost_volume: expected shape {expected}, got {tuple(cost_volume.shape)}")

    def encode(self, image: torch.Tensor, cost_volume: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Encoder features, fusing the cost volume after ``layer1`` for a multi-frame net.

        Args:
            image: (B, 3, H, W) target image in [0, 1].
            cost_volume: (B, num_bins, H/4, W/4) masked cost volume, or None for the teacher.

        Returns:
            ``[(B, 64, H/2, W/2), (B, 64, H/4, W/4), (B, 128, H/8, W/8), (B, 256, H/16, W/16),
            (B, 512, H/32, W/32)]``; the H/4 map is the un-fused ``layer1`` output.
        """
        self._check_inputs(image, cost_volume)
        encoder = self.encoder
        features = [encoder.stem(image)]
        features.append(encoder.layer1(encoder.maxpool(features[-1])))
        x = features[-1]
        if self.fusion is not None:
            if self.volume_scale == "bins":
                cost_volume = cost_volume * self.num_bins
            x = self.fusion(torch.cat([x, cost_volume], dim=1))  # (B, 64, H/4, W/4)
        features.append(encoder.layer2(x))
        features.append(encoder.layer3(features[-1]))
        features.append(encoder.layer4(features[-1]))
        return features

    def forward(self, image: torch.Tensor, cost_volume: torch.Tensor | None = None) -> list[torch.Tensor]:
        """Predict multi-scale depth of the target image.

        Args:
            image: (B, 3, H, W) target image in [0, 1]; H and W multiples of 32.
            cost_volume: (B, num_bins, H/4, W/4) masked cost volume (required iff
                ``num_bins > 0``, must be None for the teacher).

        Returns:
            ``num_scales`` z-depth maps in metres (target camera), finest first:
            ``[(B, 1, H, W), (B, 1, H/2, W/2), (B, 1, H/4, W/4), (B, 1, H/8, W/8)]`` for the
            default 4 scales, values in ``[min_depth, max_depth]``.
        """
        return self.decoder(self.encode(image, cost_volume))

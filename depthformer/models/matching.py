"""Matching feature network ``F`` (paper supp., "Cross-attention network").

The PSMNet/STTR-style feature extractor whose output tokens the epipolar transformer matches.
One network with shared weights is applied to the target and to the context image separately.
Read top to bottom, :meth:`MatchingFeatureNet.forward` is:

    image (3, H, W)
      stem: three 3×3 convs 16, 16, 32 ch (first stride 2)           → (32, H/2, W/2)
      residual block (stride 2)                                       → (64, H/4, W/4)    skip
      residual block (stride 2)                                       → (128, H/8, W/8)   skip
      spatial-pyramid pooling of the H/8 map (pool 16, 8, 4, 2), 1×1 conv to 32 ch each,
        resized to H/16 and concatenated                              → (128, H/16, W/16)
      dense block (bottleneck)                                        → (16, H/16, W/16)
      ×2 transposed conv, concat H/8 skip, dense block                → (16, H/8, W/8)
      ×2 transposed conv, concat H/4 skip, dense block                → (16, H/4, W/4)
      ×4 (two transposed convs), concat image, two 3×3 convs          → (C, H, W)
      bilinear downsample                                             → (C, H/4, W/4)

Choices where the paper is silent (STTR's layout unless noted):

* Group normalisation everywhere instead of batch norm, so that training works at batch 1
  (paper supp., "Cross-attention network"). Groups have at least 4 channels (at most 8
  groups); the pooled pyramid branches use one group (a layer norm over channels), because a
  pooled map may be 1×1.
* The pyramid pools adaptively to ``max(1, (H/8) // k) × max(1, (W/8) // k)`` cells for pool
  size ``k``. That equals ``k×k`` average pooling when ``k`` divides the H/8 map and still
  works for small inputs such as 64×192, where a 16×16 pool would not fit.
* Transposed convs are 4×4 with stride 2 and padding 1, giving exact doublings (STTR uses
  3×3 kernels and centre-crops).
* The image concatenated at full resolution is the normalised image ``(x − 0.45)/0.225``.

Memory: the full-resolution tail (the ×4 upsampling, the image concatenation and the two 3×3
convs at ``C`` channels, then the downsampling) holds most of what the network saves for its
backward: about 400 MiB an image at 640×192 with ``C = 128`` in fp32, where the rest of the
network holds a few tens. With ``recompute_full_resolution`` the tail runs under
``torch.utils.checkpoint`` when gradients are on: only its small inputs are kept and it runs
again in the backward. The outputs and gradients are the same (every norm here is a group norm,
with no running statistics to update twice).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from depthformer.models.resnet import IMAGE_MEAN, IMAGE_STD

STEM_CHANNELS = (16, 16, 32)
SKIP_CHANNELS = (64, 128)  # at H/4 and H/8
POOL_SIZES = (16, 8, 4, 2)  # pyramid pools, in cells of the H/8 map
POOL_BRANCH_CHANNELS = 32
DENSE_LAYERS = 4
GROWTH_RATE = 4
DENSE_BOTTLENECK_FACTOR = 4  # 1×1 conv width inside a dense layer, in units of the growth rate


def _group_norm(channels: int) -> nn.GroupNorm:
    """Group norm with at most 8 groups of at least 4 channels (batch-size independent)."""
    return nn.GroupNorm(math.gcd(channels, min(8, max(1, channels // 4))), channels)


def _conv_norm_relu(in_channels: int, out_channels: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
        _group_norm(out_channels),
        nn.ReLU(inplace=True),
    )


class ResidualBlock(nn.Module):
    """Stride-2 residual block of two 3×3 convs with a 1×1 projection shortcut.

    Args:
        in_channels: channels of the input.
        out_channels: channels of the output.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv1 = _conv_norm_relu(in_channels, out_channels, stride=2)
        self.conv2 = nn.Sequential(
            nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False), _group_norm(out_channels)
        )
        self.shortcut = nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 1, stride=2, bias=False), _group_norm(out_channels)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_channels, H, W) → (B, out_channels, H/2, W/2)."""
        return F.relu(self.conv2(self.conv1(x)) + self.shortcut(x))


class DenseBlock(nn.Module):
    """DenseNet block: each layer sees the input and every earlier layer's new features.

    A layer is ``norm → ReLU → 1×1 conv → norm → ReLU → 3×3 conv`` adding ``growth_rate``
    channels. Only the new features are returned (as in STTR's tokenizer), so the block's
    width does not grow with the skip connections it is fed.

    Args:
        in_channels: channels of the input.
        num_layers: dense layers.
        growth_rate: channels added per layer.
    """

    def __init__(
        self, in_channels: int, num_layers: int = DENSE_LAYERS, growth_rate: int = GROWTH_RATE
    ) -> None:
        super().__init__()
        width = DENSE_BOTTLENECK_FACTOR * growth_rate
        self.layers = nn.ModuleList()
        for index in range(num_layers):
            channels = in_channels + index * growth_rate
            self.layers.append(
                nn.Sequential(
                    _group_norm(channels),
                    nn.ReLU(inplace=True),
                    nn.Conv2d(channels, width, 1, bias=False),
                    _group_norm(width),
                    nn.ReLU(inplace=True),
                    nn.Conv2d(width, growth_rate, 3, padding=1, bias=False),
                )
            )
        self.out_channels = num_layers * growth_rate

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, in_channels, h, w) → (B, num_layers·growth_rate, h, w) new features only."""
        new_features: list[torch.Tensor] = []
        for layer in self.layers:
            new_features.append(layer(torch.cat([x, *new_features], dim=1)))
        return torch.cat(new_features, dim=1)


def _upsample2(in_channels: int, out_channels: int) -> nn.ConvTranspose2d:
    """Transposed conv that exactly doubles height and width."""
    return nn.ConvTranspose2d(in_channels, out_channels, kernel_size=4, stride=2, padding=1)


class MatchingFeatureNet(nn.Module):
    """Per-image matching features at a quarter of the input resolution (paper supp.).

    Args:
        out_channels: feature channels ``C`` of the output (128 in the paper: 8 heads × 16).
        recompute_full_resolution: run the full-resolution tail under activation checkpointing
            when gradients are on (module docstring: memory); the results are unchanged.
    """

    def __init__(self, out_channels: int = 128, recompute_full_resolution: bool = False) -> None:
        super().__init__()
        self.out_channels = out_channels
        self.recompute_full_resolution = recompute_full_resolution
        c1, c2, c3 = STEM_CHANNELS
        skip4, skip8 = SKIP_CHANNELS
        # Encoder.
        self.stem = nn.Sequential(
            _conv_norm_relu(3, c1, stride=2), _conv_norm_relu(c1, c2), _conv_norm_relu(c2, c3)
        )
        self.res4 = ResidualBlock(c3, skip4)  # H/4
        self.res8 = ResidualBlock(skip4, skip8)  # H/8
        self.pyramid = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(skip8, POOL_BRANCH_CHANNELS, 1, bias=False),
                nn.GroupNorm(1, POOL_BRANCH_CHANNELS),  # a pooled map may be 1×1: norm over channels
                nn.ReLU(inplace=True),
            )
            for _ in POOL_SIZES
        )
        # Hourglass decoder.
        self.bottleneck = DenseBlock(POOL_BRANCH_CHANNELS * len(POOL_SIZES))  # H/16
        width = self.bottleneck.out_channels
        self.up8 = _upsample2(width, width)
        self.dense8 = DenseBlock(width + skip8)
        self.up4 = _upsample2(self.dense8.out_channels, width)
        self.dense4 = DenseBlock(width + skip4)
        self.up1 = nn.Sequential(
            _upsample2(self.dense4.out_channels, out_channels),
            _group_norm(out_channels),
            nn.ReLU(inplace=True),
            _upsample2(out_channels, out_channels),
        )
        self.head = nn.Sequential(
            _conv_norm_relu(out_channels + 3, out_channels), _conv_norm_relu(out_channels, out_channels)
        )

    def spatial_pyramid(self, x8: torch.Tensor) -> torch.Tensor:
        """Pool the H/8 map at four sizes, project each to 32 ch, resize to H/16 and concatenate.

        Args:
            x8: (B, 128, H/8, W/8) features.

        Returns:
            (B, 128, H/16, W/16) pyramid features (4 branches × 32 ch).
        """
        h8, w8 = x8.shape[-2:]
        size16 = (h8 // 2, w8 // 2)
        branches = []
        for pool_size, branch in zip(POOL_SIZES, self.pyramid):
            cells = (max(1, h8 // pool_size), max(1, w8 // pool_size))
            pooled = branch(F.adaptive_avg_pool2d(x8, cells))  # (B, 32, cells)
            branches.append(F.interpolate(pooled, size=size16, mode="bilinear", align_corners=False))
        return torch.cat(branches, dim=1)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Matching features of one image.

        Args:
            image: (B, 3, H, W) RGB in [0, 1]; H and W multiples of 32.

        Returns:
            (B, out_channels, H/4, W/4) features.
        """
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"image: expected shape (B, 3, H, W), got {tuple(image.shape)}")
        height, width = image.shape[-2:]
        if height % 32 or width % 32:
            raise ValueError(
                f"image: H and W must be multiples of 32, got shape {tuple(image.shape)}"
            )
        x = (image - IMAGE_MEAN) / IMAGE_STD
        x4 = self.res4(self.stem(x))  # (B, 64, H/4, W/4)
        x8 = self.res8(x4)  # (B, 128, H/8, W/8)
        y = self.bottleneck(self.spatial_pyramid(x8))  # (B, 16, H/16, W/16)
        y = self.dense8(torch.cat([self.up8(y), x8], dim=1))  # (B, 16, H/8, W/8)
        y = self.dense4(torch.cat([self.up4(y), x4], dim=1))  # (B, 16, H/4, W/4)
        if self.recompute_full_resolution and torch.is_grad_enabled():
            return checkpoint(self.full_resolution, y, x, use_reentrant=False)
        return self.full_resolution(y, x)

    def full_resolution(self, y4: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
        """The tail: ×4 upsampling, the image concatenated, two 3×3 convs, bilinear downsampling.

        Args:
            y4: (B, 16, H/4, W/4) decoder features.
            image: (B, 3, H, W) the normalised image.

        Returns:
            (B, out_channels, H/4, W/4) features.
        """
        height, width = image.shape[-2:]
        y = self.head(torch.cat([self.up1(y4), image], dim=1))  # (B, C, H, W)
        return F.interpolate(y, size=(height // 4, width // 4), mode="bilinear", align_corners=False)

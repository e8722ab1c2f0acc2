"""ResNet-18/34 trunk shared by the depth and pose networks (docs/design.md: model).

Written from scratch (torchvision is not a dependency) with torchvision's exact module names —
``conv1, bn1, relu, maxpool, layer1.0.conv1, …, layer2.0.downsample.0, …`` — so that a locally
stored torchvision ``resnet18``/``resnet34`` state_dict loads into :class:`ResNetEncoder` with
:func:`load_pretrained`; ``fc.*`` is dropped because the encoder has no classifier. Nothing is
ever downloaded.

The stages are exposed (:meth:`ResNetEncoder.stem`, ``maxpool``, ``layer1`` … ``layer4``) so
that the multi-frame depth network can insert its cost-volume fusion after ``layer1``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

# Mean and std applied to images in [0, 1] before the first conv (Monodepth2 / ManyDepth).
IMAGE_MEAN = 0.45
IMAGE_STD = 0.225

# Blocks per stage of the BasicBlock ResNets; deeper (Bottleneck) ResNets are not supported.
_BLOCKS_PER_STAGE: dict[int, tuple[int, int, int, int]] = {18: (2, 2, 2, 2), 34: (3, 4, 6, 3)}


class BasicBlock(nn.Module):
    """Two 3×3 convs with a residual connection (torchvision's ``BasicBlock`` layout).

    Args:
        in_channels: channels of the input.
        out_channels: channels of the output.
        stride: stride of the first conv (2 halves the resolution).
    """

    def __init__(self, in_channels: int, out_channels: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm2d(out_channels)
        self.downsample: nn.Sequential | None = None
        if stride != 1 or in_channels != out_channels:
            self.downsample = nn.Sequential(
                nn.Conv2d(in_channels, out_channels, 1, stride=stride, bias=False),
                nn.BatchNorm2d(out_channels),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the block.

        Args:
            x: (B, in_channels, H, W) features.

        Returns:
            (B, out_channels, H / stride, W / stride) features.
        """
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


def _make_stage(in_channels: int, out_channels: int, num_blocks: int, stride: int) -> nn.Sequential:
    blocks = [BasicBlock(in_channels, out_channels, stride)]
    blocks += [BasicBlock(out_channels, out_channels) for _ in range(num_blocks - 1)]
    return nn.Sequential(*blocks)


class ResNetEncoder(nn.Module):
    """ResNet-18/34 feature pyramid for images in [0, 1] (no classifier head).

    Args:
        num_layers: 18 or 34.
        in_channels: input channels; 3 for one RGB image, 6 for two stacked (pose network).

    Attributes:
        num_ch_enc: channels of the five feature maps returned by :meth:`forward`.
    """

    num_ch_enc: tuple[int, int, int, int, int] = (64, 64, 128, 256, 512)

    def __init__(self, num_layers: int = 18, in_channels: int = 3) -> None:
        super().__init__()
        if num_layers not in _BLOCKS_PER_STAGE:
            raise ValueError(f"num_layers: expected one of {sorted(_BLOCKS_PER_STAGE)}, got {num_layers}")
        if in_channels < 1:
            raise ValueError(f"in_channels: expected a positive channel count, got {in_channels}")
        self.num_layers = num_layers
        self.in_channels = in_channels
        blocks = _BLOCKS_PER_STAGE[num_layers]
        self.conv1 = nn.Conv2d(in_channels, 64, 7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        self.layer1 = _make_stage(64, 64, blocks[0], stride=1)
        self.layer2 = _make_stage(64, 128, blocks[1], stride=2)
        self.layer3 = _make_stage(128, 256, blocks[2], stride=2)
        self.layer4 = _make_stage(256, 512, blocks[3], stride=2)
        self._init_weights()

    def _init_weights(self) -> None:
        # torchvision's initialisation, so an un-pretrained trunk trains like torchvision's.
        for module in self.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)

    def stem(self, image: torch.Tensor) -> torch.Tensor:
        """Normalise the image and apply ``conv1 → bn1 → relu`` (no max-pool).

        Args:
            image: (B, in_channels, H, W) image(s) in [0, 1].

        Returns:
            (B, 64, H/2, W/2) features.
        """
        if image.dim() != 4 or image.shape[1] != self.in_channels:
            raise ValueError(
                f"image: expected shape (B, {self.in_channels}, H, W), got {tuple(image.shape)}"
            )
        x = (image - IMAGE_MEAN) / IMAGE_STD
        return self.relu(self.bn1(self.conv1(x)))

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """Five feature maps, finest first.

        Args:
            image: (B, in_channels, H, W) image(s) in [0, 1]; H and W multiples of 32 give
                exact halvings.

        Returns:
            ``[(B, 64, H/2, W/2), (B, 64, H/4, W/4), (B, 128, H/8, W/8), (B, 256, H/16, W/16),
            (B, 512, H/32, W/32)]``: the stem output, then ``layer1`` (after the max-pool)
            to ``layer4``.
        """
        features = [self.stem(image)]
        features.append(self.layer1(self.maxpool(features[-1])))
        features.append(self.layer2(features[-1]))
        features.append(self.layer3(features[-1]))
        features.append(self.layer4(features[-1]))
        return features


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    """Read a torchvision-format state_dict, unwrapping ``{"state_dict": …}`` / ``{"model": …}``."""
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch raises many types (pickle, zip, OS errors)
        raise ValueError(f"{path}: not a torch state_dict file ({type(error).__name__}: {error})") from error
    for key in ("state_dict", "model"):
        if isinstance(obj, Mapping) and isinstance(obj.get(key), Mapping):
            obj = obj[key]
            break
    if not isinstance(obj, Mapping) or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()
    ):
        raise ValueError(f"{path}: not a torch state_dict file (expected a mapping of names to tensors)")
    return dict(obj)


def _adapt_first_conv(weight: torch.Tensor, in_channels: int) -> torch.Tensor:
    """Repeat an RGB ``conv1`` weight ``k = in_channels / 3`` times along the input axis, ÷ k.

    Dividing by ``k`` keeps the response to ``k`` identical stacked images equal to the
    response of the original conv to one image.
    """
    repeats = in_channels // 3
    return weight.repeat(1, repeats, 1, 1) / repeats  # (64, 3k, 7, 7)


def load_pretrained(encoder: ResNetEncoder, path: str | Path) -> None:
    """Load a torchvision ResNet state_dict file into ``encoder`` (in place, strict).

    ``fc.*`` entries are dropped. For ``encoder.in_channels = 3k`` (e.g. 6 for the pose
    network) an RGB ``conv1.weight`` is repeated ``k`` times along its input axis and divided
    by ``k``; a ``conv1.weight`` that already has ``in_channels`` inputs is copied as is.

    Args:
        encoder: the encoder to fill.
        path: a file written by ``torch.save(state_dict)``; a dict holding it under a
            ``"state_dict"`` or ``"model"`` key is accepted too.

    Raises:
        ValueError: the file is unreadable or not a ResNet state_dict of ``encoder``'s depth;
            the message names the file and the first missing, unexpected or mismatched key.
    """
    path = Path(path)
    state = {k: v for k, v in _read_state_dict(path).items() if not k.startswith("fc.")}
    expected = encoder.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    what = f"not a ResNet-{encoder.num_layers} state_dict"
    if missing:
        raise ValueError(f"{path}: {what}: missing key {missing[0]!r} ({len(missing)} missing)")
    if unexpected:
        raise ValueError(f"{path}: {what}: unexpected key {unexpected[0]!r} ({len(unexpected)} unexpected)")

    conv1 = state["conv1.weight"]
    wanted = expected["conv1.weight"].shape
    if conv1.shape != wanted and conv1.dim() == 4 and conv1.shape[1] == 3 and wanted[1] % 3 == 0:
        state["conv1.weight"] = _adapt_first_conv(conv1, wanted[1])
    for key, tensor in expected.items():
        if state[key].shape != tensor.shape:
            raise ValueError(
                f"{path}: {what}: key {key!r} has shape {tuple(state[key].shape)}, "
                f"expected {tuple(tensor.shape)}"
            )
    encoder.load_state_dict(state, strict=True)

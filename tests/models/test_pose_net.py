"""Pose network: output shape, input checks, gradients, batch independence, pretrained conv1."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from depthformer.models.pose_net import PoseNet
from depthformer.models.resnet import ResNetEncoder, load_pretrained


@pytest.fixture(scope="module")
def net() -> PoseNet:
    torch.manual_seed(0)
    return PoseNet()


def test_output_shape_small(net: PoseNet) -> None:
    a, b = torch.rand(2, 3, 64, 192), torch.rand(2, 3, 64, 192)
    assert net.train()(a, b).shape == (2, 6)


def test_output_shape_full_size(net: PoseNet) -> None:
    with torch.no_grad():
        pose = net.eval()(torch.rand(1, 3, 192, 640), torch.rand(1, 3, 192, 640))
    assert pose.shape == (1, 6)
    assert torch.isfinite(pose).all()


def test_output_is_scaled_small_at_init(net: PoseNet) -> None:
    # ×0.01 after the pool: an untrained net predicts centimetre / centiradian motion.
    with torch.no_grad():
        pose = net.eval()(torch.rand(2, 3, 64, 192), torch.rand(2, 3, 64, 192))
    assert 0 < pose.abs().max() < 0.1


def test_translation_scale_scales_the_translation_only() -> None:
    a, b = torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)
    torch.manual_seed(0)
    default = PoseNet().eval()
    torch.manual_seed(0)
    scaled = PoseNet(translation_scale=1.0).eval()  # same weights (same seed), 100× the translation
    with torch.no_grad():
        p0, p1 = default(a, b), scaled(a, b)
    torch.testing.assert_close(p1[:, :3], 100.0 * p0[:, :3], rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(p1[:, 3:], p0[:, 3:])
    with pytest.raises(ValueError, match="translation_scale"):
        PoseNet(translation_scale=0.0)


def test_input_order_matters(net: PoseNet) -> None:
    a, b = torch.rand(1, 3, 64, 192), torch.rand(1, 3, 64, 192)
    with torch.no_grad():
        forward, backward = net.eval()(a, b), net(b, a)
    assert (forward - backward).abs().max() > 1e-6


def test_every_parameter_gets_a_finite_gradient(net: PoseNet) -> None:
    torch.manual_seed(1)
    net.train().zero_grad()
    pose = net(torch.rand(2, 3, 64, 192), torch.rand(2, 3, 64, 192))
    (pose * torch.randn_like(pose)).sum().backward()
    for name, param in net.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name


def test_batch_of_one_matches_batch_of_three_in_eval(net: PoseNet) -> None:
    torch.manual_seed(2)
    for bn in net.modules():
        if isinstance(bn, torch.nn.BatchNorm2d):
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.5, 2.0)
    a, b = torch.rand(3, 3, 64, 192), torch.rand(3, 3, 64, 192)
    with torch.no_grad():
        batched = net.eval()(a, b)
        single = net(a[0:1], b[0:1])
    torch.testing.assert_close(batched[0:1], single, atol=1e-5, rtol=1e-5)


def test_mismatched_inputs_raise(net: PoseNet) -> None:
    with pytest.raises(ValueError, match="image_b"):
        net(torch.rand(1, 3, 64, 192), torch.rand(1, 3, 64, 160))
    with pytest.raises(ValueError, match="image_a"):
        net(torch.rand(1, 6, 64, 192), torch.rand(1, 6, 64, 192))


def test_pretrained_rgb_weights_load_duplicated_and_halved(tmp_path: Path) -> None:
    torch.manual_seed(3)
    source = ResNetEncoder()
    state = dict(source.state_dict(), **{"fc.weight": torch.randn(1000, 512), "fc.bias": torch.randn(1000)})
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    net = PoseNet()
    load_pretrained(net.encoder, path)
    w = source.conv1.weight
    torch.testing.assert_close(net.encoder.conv1.weight, torch.cat([w, w], dim=1) / 2, rtol=0, atol=0)
    layer = "layer3.0.downsample.0.weight"
    torch.testing.assert_close(net.encoder.state_dict()[layer], source.state_dict()[layer])

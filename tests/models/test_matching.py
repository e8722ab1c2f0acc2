"""Matching feature network: shapes, input checks, gradients, batch independence."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from depthformer.models.matching import MatchingFeatureNet
from depthformer.testing import saved_tensor_bytes


@pytest.fixture(scope="module")
def net() -> MatchingFeatureNet:
    torch.manual_seed(0)
    return MatchingFeatureNet()


def test_output_shape_small(net: MatchingFeatureNet) -> None:
    out = net.train()(torch.rand(2, 3, 64, 192))
    assert out.shape == (2, 128, 16, 48)


def test_output_shape_full_size(net: MatchingFeatureNet) -> None:
    with torch.no_grad():
        out = net.eval()(torch.rand(1, 3, 192, 640))
    assert out.shape == (1, 128, 48, 160)
    assert torch.isfinite(out).all()


def test_output_channels_follow_argument() -> None:
    with torch.no_grad():
        out = MatchingFeatureNet(out_channels=32).eval()(torch.rand(1, 3, 32, 64))
    assert out.shape == (1, 32, 8, 16)


@pytest.mark.parametrize("shape", [(1, 3, 48, 192), (1, 3, 64, 200), (1, 1, 64, 192), (3, 64, 192)])
def test_bad_input_shape_raises(net: MatchingFeatureNet, shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=r"image: .*" + ", ".join(str(s) for s in shape)):
        net(torch.rand(shape))


def test_no_batch_norm(net: MatchingFeatureNet) -> None:
    assert not any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in net.modules())


def test_every_parameter_gets_a_finite_gradient(net: MatchingFeatureNet) -> None:
    torch.manual_seed(1)
    net.train().zero_grad()
    out = net(torch.rand(2, 3, 64, 192))
    (out * torch.randn_like(out)).sum().backward()
    for name, param in net.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name


def test_trains_at_batch_one(net: MatchingFeatureNet) -> None:
    net.train().zero_grad()
    image = torch.rand(1, 3, 64, 64, requires_grad=True)
    net(image).square().mean().backward()
    assert torch.isfinite(image.grad).all() and image.grad.abs().sum() > 0


def test_per_sample_outputs_independent_of_batch_and_mode(net: MatchingFeatureNet) -> None:
    torch.manual_seed(2)
    images = torch.rand(3, 3, 64, 192)
    with torch.no_grad():
        batched = net.eval()(images)
        single = net(images[2:3])
        in_train_mode = net.train()(images[2:3])
    torch.testing.assert_close(batched[2:3], single, atol=1e-5, rtol=1e-5)
    # Group norm has no batch statistics: train and eval mode compute the same function.
    torch.testing.assert_close(in_train_mode, single, atol=1e-5, rtol=1e-5)


def test_features_depend_on_the_image(net: MatchingFeatureNet) -> None:
    images = torch.rand(2, 3, 64, 192)
    with torch.no_grad():
        out = net.eval()(images)
    assert (out[0] - out[1]).abs().max() > 1e-3


def test_recomputed_tail_gives_the_same_features_and_gradients_for_less_memory() -> None:
    torch.manual_seed(0)
    plain = MatchingFeatureNet(out_channels=32)
    recomputed = MatchingFeatureNet(out_channels=32, recompute_full_resolution=True)
    recomputed.load_state_dict(plain.state_dict())
    image = torch.rand(2, 3, 64, 192)
    results = []
    for net in (plain, recomputed):
        net.train().zero_grad()
        with saved_tensor_bytes(exclude=net.parameters()) as saved:
            features = net(image)
        (features * torch.linspace(-1, 1, features.numel()).view_as(features)).sum().backward()
        results.append((features.detach(), saved["bytes"], [p.grad.clone() for p in net.parameters()]))
    (out_a, saved_a, grads_a), (out_b, saved_b, grads_b) = results
    torch.testing.assert_close(out_b, out_a, rtol=0, atol=0)
    for grad_a, grad_b in zip(grads_a, grads_b):
        torch.testing.assert_close(grad_b, grad_a, rtol=1e-5, atol=1e-7)
    # The tail's full-resolution activations are most of what the plain network saves.
    assert saved_b < 0.5 * saved_a, (saved_a, saved_b)


def test_recomputed_tail_is_plain_without_gradients() -> None:
    net = MatchingFeatureNet(out_channels=16, recompute_full_resolution=True).eval()
    with torch.no_grad():
        features = net(torch.rand(1, 3, 64, 192))
    assert features.grad_fn is None and features.shape == (1, 16, 16, 48)

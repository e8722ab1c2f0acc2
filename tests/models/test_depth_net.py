"""Depth network (multi-frame and teacher): shapes, depth range, cost-volume checks, gradients."""

from __future__ import annotations

import pytest
import torch

from depthformer.models.depth_net import DepthNet

NUM_BINS = 16


def _randomise_batch_norm_stats(module: torch.nn.Module) -> None:
    for bn in module.modules():
        if isinstance(bn, torch.nn.BatchNorm2d):
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.5, 2.0)


@pytest.fixture(scope="module")
def multi_frame() -> DepthNet:
    torch.manual_seed(0)
    return DepthNet(num_bins=NUM_BINS)


@pytest.fixture(scope="module")
def teacher() -> DepthNet:
    torch.manual_seed(0)
    return DepthNet()


def test_output_shapes_small(multi_frame: DepthNet, teacher: DepthNet) -> None:
    image = torch.rand(2, 3, 64, 192)
    expected = [(2, 1, 64, 192), (2, 1, 32, 96), (2, 1, 16, 48), (2, 1, 8, 24)]
    depths = multi_frame.train()(image, torch.rand(2, NUM_BINS, 16, 48))
    assert [tuple(d.shape) for d in depths] == expected
    assert [tuple(d.shape) for d in teacher.train()(image)] == expected


def test_output_shapes_full_size() -> None:
    net = DepthNet(num_bins=128).eval()
    with torch.no_grad():
        depths = net(torch.rand(1, 3, 192, 640), torch.rand(1, 128, 48, 160))
    assert [tuple(d.shape[-2:]) for d in depths] == [(192, 640), (96, 320), (48, 160), (24, 80)]


def test_num_scales_sets_the_number_of_outputs() -> None:
    depths = DepthNet(num_scales=2).eval()(torch.rand(1, 3, 64, 64))
    assert [tuple(d.shape) for d in depths] == [(1, 1, 64, 64), (1, 1, 32, 32)]


def test_depths_lie_in_range() -> None:
    net = DepthNet(num_bins=4, min_depth=0.5, max_depth=40.0).eval()
    image, cost_volume = torch.rand(1, 3, 64, 64), torch.rand(1, 4, 16, 16)
    with torch.no_grad():
        for d in net(image, cost_volume):
            assert d.min() >= 0.5 * (1 - 1e-6) and d.max() <= 40.0 * (1 + 1e-6)
        # Saturating the sigmoid reaches the two ends exactly: +bias → nearest, −bias → farthest.
        for bias, expected in [(1e4, 0.5), (-1e4, 40.0)]:
            for head in net.decoder.heads:
                head[1].bias.fill_(bias)
            for d in net(image, cost_volume):
                torch.testing.assert_close(d, torch.full_like(d, expected), rtol=1e-5, atol=0)


def test_every_parameter_gets_a_finite_gradient(multi_frame: DepthNet) -> None:
    torch.manual_seed(1)
    multi_frame.train().zero_grad()
    cost_volume = torch.rand(2, NUM_BINS, 16, 48, requires_grad=True)
    depths = multi_frame(torch.rand(2, 3, 64, 192), cost_volume)
    sum((d * torch.randn_like(d)).sum() for d in depths).backward()
    for name, param in multi_frame.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name
    assert cost_volume.grad.abs().sum() > 0


def test_trains_at_batch_one(teacher: DepthNet) -> None:
    teacher.train().zero_grad()
    depths = teacher(torch.rand(1, 3, 64, 64))
    sum(d.mean() for d in depths).backward()
    assert all(torch.isfinite(p.grad).all() for p in teacher.parameters())


def test_cost_volume_changes_the_prediction(multi_frame: DepthNet) -> None:
    image = torch.rand(1, 3, 64, 192)
    zeros, noise = torch.zeros(1, NUM_BINS, 16, 48), torch.rand(1, NUM_BINS, 16, 48)
    with torch.no_grad():
        features_a = multi_frame.eval().encode(image, zeros)
        features_b = multi_frame.encode(image, noise)
        depth_a, depth_b = multi_frame(image, zeros)[0], multi_frame(image, noise)[0]
    # The fusion happens after layer1: the H/4 skip is untouched, the H/8 map is not.
    torch.testing.assert_close(features_a[1], features_b[1], rtol=0, atol=0)
    assert (features_a[2] - features_b[2]).abs().max() > 1e-2 * features_a[2].abs().max()
    # An untrained decoder predicts ≈0.2 m everywhere, so the change in depth is small but real.
    assert (depth_a - depth_b).abs().max() > 1e-6


def test_batch_of_one_matches_batch_of_three_in_eval(multi_frame: DepthNet) -> None:
    torch.manual_seed(2)
    _randomise_batch_norm_stats(multi_frame)
    images, cost_volumes = torch.rand(3, 3, 64, 192), torch.rand(3, NUM_BINS, 16, 48)
    with torch.no_grad():
        batched = multi_frame.eval()(images, cost_volumes)
        single = multi_frame(images[1:2], cost_volumes[1:2])
    for b, s in zip(batched, single):
        torch.testing.assert_close(b[1:2], s, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(
    "shape",
    [(2, NUM_BINS + 1, 16, 48), (2, NUM_BINS, 32, 96), (1, NUM_BINS, 16, 48), (2, NUM_BINS, 16)],
)
def test_bad_cost_volume_shape_raises(multi_frame: DepthNet, shape: tuple[int, ...]) -> None:
    with pytest.raises(ValueError, match=r"cost_volume: expected shape \(2, 16, 16, 48\)"):
        multi_frame(torch.rand(2, 3, 64, 192), torch.rand(shape))


def test_missing_cost_volume_raises(multi_frame: DepthNet) -> None:
    with pytest.raises(ValueError, match="cost_volume: required"):
        multi_frame(torch.rand(1, 3, 64, 192))


def test_cost_volume_given_to_teacher_raises(teacher: DepthNet) -> None:
    with pytest.raises(ValueError, match="cost_volume: .*single-frame"):
        teacher(torch.rand(1, 3, 64, 192), torch.rand(1, NUM_BINS, 16, 48))


def test_bad_image_shape_raises(teacher: DepthNet) -> None:
    with pytest.raises(ValueError, match=r"image: .*\(1, 3, 64, 200\)"):
        teacher(torch.rand(1, 3, 64, 200))


def test_invalid_constructor_arguments_raise() -> None:
    with pytest.raises(ValueError, match="min_depth"):
        DepthNet(min_depth=10.0, max_depth=1.0)
    with pytest.raises(ValueError, match="num_scales"):
        DepthNet(num_scales=0)
    with pytest.raises(ValueError, match="num_bins"):
        DepthNet(num_bins=-1)
    with pytest.raises(ValueError, match="volume_scale"):
        DepthNet(num_bins=4, volume_scale="max")


def test_bins_volume_scale_feeds_the_volume_times_d(multi_frame: DepthNet) -> None:
    """``volume_scale="bins"`` is the unscaled network fed ``D`` × the volume."""
    scaled = DepthNet(num_bins=NUM_BINS, volume_scale="bins")
    scaled.load_state_dict(multi_frame.state_dict())
    image = torch.rand(1, 3, 64, 192)
    volume = torch.softmax(torch.randn(1, NUM_BINS, 16, 48), dim=1)
    with torch.no_grad():
        got = scaled.eval().encode(image, volume)
        want = multi_frame.eval().encode(image, volume * NUM_BINS)
        plain = multi_frame.encode(image, volume)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w)
    assert (got[2] - plain[2]).abs().max() > 1e-2 * plain[2].abs().max()




def test_initial_depth_centres_the_untrained_output():
    """``initial_depth``: the untrained network's median depth sits at it (the heads' biases),
    where PyTorch's initialisation gives about 0.2 m over 0.1–100 m; out of range is an error."""
    torch.manual_seed(0)
    image = torch.rand(1, 3, 64, 96)
    plain = DepthNet(0).eval()
    torch.manual_seed(0)
    centred = DepthNet(0, initial_depth=15.0).eval()
    with torch.no_grad():
        plain_median = plain(image)[0].median().item()
        medians = [d.median().item() for d in centred(image)]
    assert plain_median < 1.0
    assert all(7.5 < m < 30.0 for m in medians), medians
    with pytest.raises(ValueError, match="initial_depth"):
        DepthNet(0, initial_depth=200.0)


def test_depth_to_sigmoid_inverts_sigmoid_to_depth():
    from depthformer.models.depth_net import depth_to_sigmoid, sigmoid_to_depth

    for depth in (0.15, 1.0, 15.0, 99.0):
        s = depth_to_sigmoid(depth, 0.1, 100.0)
        assert 0.0 < s < 1.0
        assert sigmoid_to_depth(torch.tensor(s, dtype=torch.float64), 0.1, 100.0).item() == pytest.approx(depth)
    with pytest.raises(ValueError, match="depth"):
        depth_to_sigmoid(0.1, 0.1, 100.0)


def test_the_config_key_reaches_the_multi_frame_network_only() -> None:
    from depthformer.config import load_config
    from depthformer.models.factory import build_model

    model = build_model(load_config(None, ["model.volume_scale=bins", "model.num_bins=4"]).model)
    assert model.depth_net.volume_scale == "bins" and model.teacher.volume_scale == "probability"

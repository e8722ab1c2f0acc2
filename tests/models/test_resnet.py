"""ResNet trunk: torchvision layout, pretrained loading, shapes, gradients, batch independence."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from depthformer.models.resnet import ResNetEncoder, load_pretrained

# Names and shapes from torchvision's resnet18 state_dict, written out by hand (torchvision
# itself is not a dependency), so the layout is checked against torchvision, not round-tripped.
TORCHVISION_RESNET18_KEYS = {
    "conv1.weight": (64, 3, 7, 7),
    "bn1.weight": (64,),
    "bn1.running_mean": (64,),
    "bn1.num_batches_tracked": (),
    "layer1.0.conv1.weight": (64, 64, 3, 3),
    "layer1.0.bn1.bias": (64,),
    "layer1.1.conv2.weight": (64, 64, 3, 3),
    "layer2.0.conv1.weight": (128, 64, 3, 3),
    "layer2.0.downsample.0.weight": (128, 64, 1, 1),
    "layer2.0.downsample.1.running_var": (128,),
    "layer3.0.downsample.0.weight": (256, 128, 1, 1),
    "layer3.1.bn2.weight": (256,),
    "layer4.0.downsample.1.weight": (512,),
    "layer4.1.conv2.weight": (512, 512, 3, 3),
    "layer4.1.bn2.running_var": (512,),
}
# torchvision's resnet18 state_dict has 122 entries, resnet34 has 218; both include fc.weight/bias.
TORCHVISION_NUM_KEYS = {18: 122, 34: 218}


def _save_torchvision_like(encoder: ResNetEncoder, path: Path, wrap: str | None = None) -> Path:
    state = dict(encoder.state_dict())
    state["fc.weight"] = torch.randn(1000, 512)
    state["fc.bias"] = torch.randn(1000)
    torch.save(state if wrap is None else {wrap: state, "epoch": torch.tensor(3)}, path)
    return path


def _randomise_batch_norm_stats(module: torch.nn.Module) -> None:
    for bn in module.modules():
        if isinstance(bn, torch.nn.BatchNorm2d):
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.5, 2.0)


def test_state_dict_has_torchvision_names_and_shapes() -> None:
    state = ResNetEncoder(18).state_dict()
    for key, shape in TORCHVISION_RESNET18_KEYS.items():
        assert key in state, key
        assert tuple(state[key].shape) == shape, key
    assert len(state) == TORCHVISION_NUM_KEYS[18] - 2  # everything but fc.weight, fc.bias
    assert not any(key.startswith("fc.") for key in state)


def test_resnet34_key_count_and_block_names() -> None:
    state = ResNetEncoder(34).state_dict()
    assert len(state) == TORCHVISION_NUM_KEYS[34] - 2
    assert tuple(state["layer3.5.conv2.weight"].shape) == (256, 256, 3, 3)
    assert "layer3.6.conv1.weight" not in state


@pytest.mark.parametrize("num_layers", [18, 34])
def test_feature_shapes(num_layers: int) -> None:
    encoder = ResNetEncoder(num_layers)
    features = encoder(torch.rand(2, 3, 64, 192))
    expected = [(2, 64, 32, 96), (2, 64, 16, 48), (2, 128, 8, 24), (2, 256, 4, 12), (2, 512, 2, 6)]
    assert [tuple(f.shape) for f in features] == expected
    assert [f.shape[1] for f in features] == list(encoder.num_ch_enc)


def test_feature_shapes_full_size() -> None:
    encoder = ResNetEncoder().eval()
    with torch.no_grad():
        features = encoder(torch.rand(1, 3, 192, 640))
    assert [tuple(f.shape[-2:]) for f in features] == [(96, 320), (48, 160), (24, 80), (12, 40), (6, 20)]


def test_stem_normalises_input() -> None:
    encoder = ResNetEncoder().eval()
    image = torch.rand(1, 3, 64, 64)
    manual = encoder.relu(encoder.bn1(encoder.conv1((image - 0.45) / 0.225)))
    torch.testing.assert_close(encoder.stem(image), manual)


def test_every_parameter_gets_a_finite_gradient() -> None:
    torch.manual_seed(0)
    encoder = ResNetEncoder().train()
    features = encoder(torch.rand(2, 3, 64, 192))
    loss = sum((f * torch.randn_like(f)).sum() for f in features)
    loss.backward()
    for name, param in encoder.named_parameters():
        assert param.grad is not None, name
        assert torch.isfinite(param.grad).all(), name
        assert param.grad.abs().sum() > 0, name


def test_batch_of_one_matches_batch_of_three_in_eval() -> None:
    torch.manual_seed(0)
    encoder = ResNetEncoder().eval()
    _randomise_batch_norm_stats(encoder)
    images = torch.rand(3, 3, 64, 192)
    with torch.no_grad():
        batched = encoder(images)
        single = encoder(images[1:2])
    for b, s in zip(batched, single):
        torch.testing.assert_close(b[1:2], s, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("wrap", [None, "state_dict", "model"])
def test_load_pretrained_copies_weights(tmp_path: Path, wrap: str | None) -> None:
    torch.manual_seed(0)
    source = ResNetEncoder()
    _randomise_batch_norm_stats(source)
    path = _save_torchvision_like(source, tmp_path / "resnet18.pth", wrap)
    target = ResNetEncoder()
    assert not torch.equal(target.layer3[1].conv2.weight, source.layer3[1].conv2.weight)
    load_pretrained(target, path)
    torch.testing.assert_close(target.layer3[1].conv2.weight, source.layer3[1].conv2.weight, rtol=0, atol=0)
    buffer = "layer2.0.downsample.1.running_var"
    torch.testing.assert_close(target.state_dict()[buffer], source.state_dict()[buffer])
    torch.testing.assert_close(target.conv1.weight, source.conv1.weight)


def test_load_pretrained_six_channels_duplicates_and_halves(tmp_path: Path) -> None:
    torch.manual_seed(0)
    source = ResNetEncoder().eval()
    _randomise_batch_norm_stats(source)
    path = _save_torchvision_like(source, tmp_path / "resnet18.pth")
    pose_encoder = ResNetEncoder(in_channels=6)
    load_pretrained(pose_encoder, path)
    expected = torch.cat([source.conv1.weight, source.conv1.weight], dim=1) / 2
    torch.testing.assert_close(pose_encoder.conv1.weight, expected, rtol=0, atol=0)
    torch.testing.assert_close(pose_encoder.layer4[1].bn2.weight, source.layer4[1].bn2.weight)
    # Two copies of one image through the 6-channel net reproduce the RGB net.
    image = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        rgb = source(image)[-1]
        stacked = pose_encoder.eval()(torch.cat([image, image], dim=1))[-1]
    torch.testing.assert_close(stacked, rgb, atol=1e-4, rtol=1e-4)


def test_load_pretrained_rejects_unreadable_file(tmp_path: Path) -> None:
    path = tmp_path / "garbage.pth"
    path.write_bytes(b"this is not a checkpoint")
    with pytest.raises(ValueError, match="not a torch state_dict file") as info:
        load_pretrained(ResNetEncoder(), path)
    assert str(path) in str(info.value)


def test_load_pretrained_rejects_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "absent.pth"
    with pytest.raises(ValueError, match="not a torch state_dict file") as info:
        load_pretrained(ResNetEncoder(), path)
    assert str(path) in str(info.value)


def test_load_pretrained_rejects_non_tensor_mapping(tmp_path: Path) -> None:
    path = tmp_path / "dict.pth"
    torch.save({"conv1.weight": [1, 2, 3]}, path)
    with pytest.raises(ValueError, match="not a torch state_dict file") as info:
        load_pretrained(ResNetEncoder(), path)
    assert str(path) in str(info.value)


def test_load_pretrained_rejects_other_depth(tmp_path: Path) -> None:
    path = _save_torchvision_like(ResNetEncoder(34), tmp_path / "resnet34.pth")
    with pytest.raises(ValueError, match="unexpected key 'layer1.2") as info:
        load_pretrained(ResNetEncoder(18), path)
    assert str(path) in str(info.value)
    with pytest.raises(ValueError, match="missing key 'layer1.2"):
        load_pretrained(ResNetEncoder(34), _save_torchvision_like(ResNetEncoder(18), tmp_path / "r18.pth"))


def test_load_pretrained_rejects_shape_mismatch(tmp_path: Path) -> None:
    state = dict(ResNetEncoder().state_dict())
    state["layer2.0.conv1.weight"] = torch.zeros(128, 64, 5, 5)
    path = tmp_path / "bad_shape.pth"
    torch.save(state, path)
    with pytest.raises(ValueError, match=r"'layer2.0.conv1.weight' has shape \(128, 64, 5, 5\)") as info:
        load_pretrained(ResNetEncoder(), path)
    assert str(path) in str(info.value)


def test_load_pretrained_rejects_incompatible_first_conv(tmp_path: Path) -> None:
    path = _save_torchvision_like(ResNetEncoder(), tmp_path / "resnet18.pth")
    with pytest.raises(ValueError, match="'conv1.weight' has shape"):
        load_pretrained(ResNetEncoder(in_channels=4), path)

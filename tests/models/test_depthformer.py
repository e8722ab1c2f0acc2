"""The assembled DepthFormer (docs/design.md: model): shapes, gradient paths, batching, state, weights.

Most checks run the tiny config (``configs/tiny.yaml``: 64×192, C=16, D=16, L=2) on synthetic
frames. The default-config shape test runs the paper's architecture at 640×192 (C=128, D=128,
8 heads, candidate self-attention) with ``L=2`` instead of 6: the layer count changes no output
shape, ``L=2`` already runs every kind of layer (a cross layer on the context view, a candidate
self-attention, a cross layer on the candidate volume), and the reference's six layers cost
about 40 s on two CPU cores. A structural check pins the real default to six layers.
"""

from __future__ import annotations

import dataclasses
import io
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from depthformer import testing
from depthformer.config import ModelConfig
from depthformer.data.batch import FrameBatch, collate_frames
from depthformer.data.factory import build_dataset
from depthformer.errors import InputError
from depthformer.geometry import invert_se3, pose_vector_to_matrix, scale_intrinsics
from depthformer.losses.objective import compute_objective
from depthformer.models.depthformer import DepthFormer
from depthformer.models.factory import build_model, count_parameters
from depthformer.models.outputs import DepthFormerOutput
from depthformer.models.pose_net import POSE_SCALE
from depthformer.models.resnet import ResNetEncoder
from depthformer.ops import EpipolarSource

TINY_DATA = [
    "model.attention_backend=torch",  # the reference path, whatever "auto" would pick
    "data.synthetic.val_seeds=[0]",
    "data.synthetic.frames_per_sequence=5",  # 3 samples with contexts (-1, +1)
    "data.synthetic.num_boxes=2",
]


def tiny_config(*overrides: str):
    return testing.tiny_config(*TINY_DATA, *overrides)


def tiny_model(seed: int = 0, *overrides: str) -> DepthFormer:
    return testing.tiny_model(seed, *TINY_DATA, *overrides)


def randomise_batch_norm_stats(model: torch.nn.Module, seed: int) -> None:
    """Non-trivial running statistics, so eval-mode outputs depend on them."""
    g = torch.Generator().manual_seed(seed)
    for bn in model.modules():
        if isinstance(bn, torch.nn.BatchNorm2d):
            bn.running_mean.copy_(torch.rand(bn.running_mean.shape, generator=g) - 0.5)
            bn.running_var.copy_(torch.rand(bn.running_var.shape, generator=g) + 0.5)


def peak_the_cost_volume(model: DepthFormer, factor: float = 30.0) -> None:
    """Make the untrained cost volume peaked, so float noise cannot flip its arg-max (``D̂_H``).

    An untrained pose net predicts nearly the identity: every candidate of a pixel samples
    almost the same point and the attention is nearly uniform, full of near-ties. A forward
    drive of 1 m (``T_ctx_tgt`` translation (0, 0, +1) for the previous frame, as in the
    synthetic scenes) stretches the epipolar lines, and scaled queries sharpen the softmax.
    """
    with torch.no_grad():
        model.pose_net.decoder[-1].bias[2] -= 1.0 / POSE_SCALE  # pose_net(I_ctx, I_tgt): z −1 m
        model.transformer.cross[-1].q.weight.mul_(factor)
        model.transformer.cross[-1].q.bias.mul_(factor)


@pytest.fixture(scope="module")
def samples():
    """Three un-augmented synthetic samples (64×192), consecutive targets of one drive."""
    dataset = build_dataset(tiny_config().data, "val")
    assert len(dataset) == 3
    return [dataset[i] for i in range(3)]


@pytest.fixture(scope="module")
def batch3(samples) -> FrameBatch:
    """The three samples with per-sample differences: the third has a zoomed camera."""
    third = replace(samples[2], K=scale_intrinsics(samples[2].K, 1.1, 1.05))
    return collate_frames([samples[0], samples[1], third])


def select(batch: FrameBatch, index: slice) -> FrameBatch:
    """The samples ``index`` of a batch."""
    values = {}
    for f in dataclasses.fields(batch):
        value = getattr(batch, f.name)
        if isinstance(value, torch.Tensor):
            values[f.name] = value[index]
    values["names"] = batch.names[index]
    return replace(batch, **values)


def output_tensors(out: DepthFormerOutput) -> dict[str, torch.Tensor]:
    """Every tensor of an output, by name."""
    tensors = {f"depths/{i}": d for i, d in enumerate(out.depths)}
    tensors.update({f"teacher_depths/{i}": d for i, d in enumerate(out.teacher_depths)})
    for name in ("high_response_depth", "context_depth", "confidence", "depth_bins", "T_ctx_tgt",
                 "sad_depth", "ssim_depth"):
        if getattr(out, name) is not None:
            tensors[name] = getattr(out, name)
    for name in ("attention", "logits", "valid", "tokens"):
        tensors[f"cost_volume.{name}"] = getattr(out.cost_volume, name)
    return tensors


def expected_shapes(B: int, N: int, H: int, W: int, D: int, C: int) -> dict[str, tuple[int, ...]]:
    h, w = H // 4, W // 4
    shapes = {f"depths/{i}": (B, 1, H >> i, W >> i) for i in range(4)}
    shapes.update({f"teacher_depths/{i}": (B, 1, H >> i, W >> i) for i in range(4)})
    shapes.update({
        "high_response_depth": (B, 1, h, w),
        "context_depth": (B, 1, h, w),
        "confidence": (B, 1, h, w),
        "depth_bins": (B, D),
        "T_ctx_tgt": (B, N, 4, 4),
        "cost_volume.attention": (B, D, h, w),
        "cost_volume.logits": (B, D, h, w),
        "cost_volume.valid": (B, D, h, w),
        "cost_volume.tokens": (B, C, h, w),
    })
    return shapes


def random_batch(B: int, H: int, W: int, seed: int = 0) -> FrameBatch:
    """Random images, KITTI-like intrinsics, contexts (-1, +1)."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[0.58 * W, 0.0, 0.5 * W - 0.5], [0.0, 1.92 * H, 0.5 * H - 0.5], [0.0, 0.0, 1.0]])
    target, contexts = torch.rand(B, 3, H, W, generator=g), torch.rand(B, 2, 3, H, W, generator=g)
    return FrameBatch(
        target=target, contexts=contexts, target_photo=target, contexts_photo=contexts,
        K=K.expand(B, 3, 3).clone(), context_offsets=(-1, 1),
        matching_augmented=torch.zeros(B, dtype=torch.bool),
    )


# --------------------------------------------------------------------------- shapes


def test_tiny_config_output_shapes(batch3: FrameBatch) -> None:
    cfg = tiny_config().model
    model = tiny_model().eval()
    with torch.no_grad():
        out = model(batch3, compute_baselines=True)
    expected = expected_shapes(3, 2, 64, 192, cfg.num_bins, cfg.matching_channels)
    expected.update({"sad_depth": (3, 1, 16, 48), "ssim_depth": (3, 1, 16, 48)})
    assert {k: tuple(v.shape) for k, v in output_tensors(out).items()} == expected
    assert out.matching_offset == -1
    assert out.cost_volume.valid.dtype == torch.bool
    for name, tensor in output_tensors(out).items():
        assert torch.isfinite(tensor.float()).all(), name


def test_default_config_output_shapes() -> None:
    """The paper's sizes at 640×192 (L=2 instead of 6: see the module docstring)."""
    cfg = replace(ModelConfig(), attention_layers=2, attention_backend="torch")
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    with torch.no_grad():
        out = model(random_batch(1, 192, 640))
    shapes = {k: tuple(v.shape) for k, v in output_tensors(out).items()}
    assert shapes == expected_shapes(1, 2, 192, 640, 128, 128)
    assert torch.isfinite(out.depths[0]).all() and torch.isfinite(out.cost_volume.attention).all()
    # Forward motion (the pose net's initial output is near identity) leaves some bins valid.
    assert out.cost_volume.valid.any()


def test_default_config_architecture() -> None:
    """The real default: 6 cross layers of 8 heads, 5 candidate self-attentions, D = C = 128."""
    model = build_model(ModelConfig())
    transformer = model.transformer
    assert len(transformer.cross) == 6 and len(transformer.candidate_refine) == 5
    assert len(transformer.target_refine) == 0
    assert all(layer.heads == 8 and layer.channels == 128 for layer in transformer.cross)
    assert all(layer.heads == 8 for layer in transformer.candidate_refine)
    assert model.num_bins == 128 and model.depth_net.num_bins == 128 and model.teacher.num_bins == 0
    # The L=2 model of the shape test is the default with layers 2…5 removed, nothing else.
    short = build_model(replace(ModelConfig(), attention_layers=2)).state_dict()
    full = model.state_dict()
    assert all(full[k].shape == v.shape for k, v in short.items())
    extra = {k.split(".")[1] + "." + k.split(".")[2] for k in set(full) - set(short)}
    assert extra == {"cross.2", "cross.3", "cross.4", "cross.5",
                     "candidate_refine.1", "candidate_refine.2", "candidate_refine.3", "candidate_refine.4"}
    counts = count_parameters(model)
    assert counts["total"] == sum(p.numel() for p in model.parameters())
    assert counts["total"] == sum(v for k, v in counts.items() if k != "total")


# --------------------------------------------------------------------------- gradients


@pytest.mark.parametrize("mode", ["candidates", "target", "none"])
def test_every_parameter_gets_a_gradient_from_the_objective(samples, mode: str) -> None:
    """Finite gradients everywhere; non-zero except for the last cross layer's value/output.

    Exception: the last cross-attention layer's ``v`` and ``out`` projections feed only the
    refined target tokens after the last layer (``cost_volume.tokens``), which nothing
    downstream uses — the cost volume is that layer's softmax, a function of q and k alone
    (paper §3.2 "output"). They get no gradient (None).
    """
    model = tiny_model(0, f"model.self_attention={mode}").train()
    batch = collate_frames(samples[:2])
    terms = compute_objective(model(batch), batch, generator=torch.Generator().manual_seed(0))
    assert torch.isfinite(terms.total)
    terms.total.backward()
    last = "transformer.cross.1."  # tiny config: L = 2
    unused = {f"{last}v.weight", f"{last}v.bias", f"{last}out.weight", f"{last}out.bias"}
    missing, zero = [], []
    for name, p in model.named_parameters():
        if name in unused:
            assert p.grad is None or not p.grad.any(), name
            continue
        if p.grad is None:
            missing.append(name)
            continue
        assert torch.isfinite(p.grad).all(), name
        if not p.grad.any():
            zero.append(name)
    assert not missing, f"no gradient: {missing}"
    assert not zero, f"zero gradient: {zero}"


@pytest.mark.parametrize("volume_mask", ["confidence", "valid", "none", "all"])
def test_volume_mask_decides_whether_the_decoder_trains_the_matcher(samples, volume_mask: str) -> None:
    """From scratch no pixel reaches λ_min: the decoded depth then reaches the transformer only
    when the decoder's volume is not confidence-masked (``model.volume_mask``), never when it
    is all masked."""
    model = tiny_model(0, f"model.volume_mask={volume_mask}").train()
    model.confidence_threshold = 1.5  # no pixel confident (the tiny grid has single-candidate pixels)
    batch = collate_frames(samples[:2])
    out = model(batch)
    sum(d.mean() for d in out.depths).backward()
    reached = any(p.grad is not None and p.grad.any() for p in model.transformer.parameters())
    assert reached == (volume_mask not in ("confidence", "all"))


def test_matching_pose_is_detached_and_the_objective_trains_the_pose(samples) -> None:
    """No output but ``T_ctx_tgt`` reaches the pose network (the matching pose is detached)."""
    model = tiny_model().train()
    batch = collate_frames(samples[:2])
    out = model(batch)
    everything_but_pose = (
        out.high_response_depth.sum() + out.context_depth.sum() + out.confidence.sum()
        + out.cost_volume.attention.sum() + out.cost_volume.logits.sum() + out.cost_volume.tokens.sum()
        + sum(d.sum() for d in out.depths) + sum(d.sum() for d in out.teacher_depths)
    )
    everything_but_pose.backward(retain_graph=True)
    assert all(p.grad is None or not p.grad.any() for p in model.pose_net.parameters())
    # …while the same graph does reach the matcher (so the check above is not vacuous).
    assert any(p.grad is not None and p.grad.any() for p in model.matching.parameters())

    model.zero_grad(set_to_none=True)
    out.high_response_depth.mean().backward(retain_graph=True)
    assert all(p.grad is None for p in model.pose_net.parameters())
    assert any(p.grad is not None and p.grad.any() for p in model.matching.parameters())

    model.zero_grad(set_to_none=True)
    compute_objective(out, batch, generator=torch.Generator().manual_seed(0)).total.backward()
    grads = [p.grad for p in model.pose_net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert all(g.any() for g in grads)


def test_baselines_are_bins_of_the_right_shape_without_gradient(samples) -> None:
    model = tiny_model().train()
    batch = collate_frames(samples[:2])
    plain = model(batch)
    assert plain.sad_depth is None and plain.ssim_depth is None
    out = model(batch, compute_baselines=True)
    for depth in (out.sad_depth, out.ssim_depth):
        assert depth.shape == (2, 1, 16, 48)
        assert not depth.requires_grad and depth.grad_fn is None
        # Arg-min/arg-max depths are bin values.
        gap = (depth.reshape(2, -1, 1) - out.depth_bins[:, None, :]).abs().amin(-1)
        assert gap.max() <= 1e-6 * out.depth_bins.max()
    # The SAD/SSIM sweeps run on the same features and ignore invalid bins: a real scene gives
    # depths other than the fallback (the largest bin).
    assert (out.sad_depth < out.depth_bins[:, -1:, None, None]).any()


# --------------------------------------------------------------------------- state and batching


def test_state_dict_round_trip_gives_identical_outputs(batch3: FrameBatch) -> None:
    model = tiny_model(0, "model.adaptive_bins=true")
    randomise_batch_norm_stats(model, seed=1)
    model.train()
    with torch.no_grad():
        model(batch3)  # moves the adaptive bin range: the buffer must travel too
    assert not torch.equal(model.bin_range, torch.tensor([0.1, 100.0]))
    buffer = io.BytesIO()
    torch.save(model.state_dict(), buffer)
    buffer.seek(0)

    fresh = tiny_model(123, "model.adaptive_bins=true")
    fresh.load_state_dict(torch.load(buffer, weights_only=True))
    model.eval(), fresh.eval()
    with torch.no_grad():
        a = output_tensors(model(batch3, compute_baselines=True))
        b = output_tensors(fresh(batch3, compute_baselines=True))
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_batch_of_three_matches_samples_one_at_a_time(batch3: FrameBatch) -> None:
    """Eval mode: each sample of a batch gives the outputs it gives alone (poses, K, contexts differ)."""
    # One matching-augmented sample in the batch as well.
    batch = replace(batch3, matching_augmented=torch.tensor([False, True, False]))
    model = tiny_model()
    randomise_batch_norm_stats(model, seed=2)
    peak_the_cost_volume(model)
    model.eval()
    with torch.no_grad():
        together = output_tensors(model(batch, compute_baselines=True))
        alone = [
            output_tensors(model(select(batch, slice(i, i + 1)), compute_baselines=True)) for i in range(3)
        ]
    poses = together["T_ctx_tgt"]
    assert not torch.allclose(poses[0], poses[2], atol=1e-6), "samples should have different poses"
    # Confident pixels exist, so the depth net's cost-volume input is compared too.
    assert (together["confidence"][[0, 2]] >= 0.1).any()
    for name, tensor in together.items():
        for i in range(3):
            part, single = tensor[i : i + 1], alone[i][name]
            if tensor.dtype == torch.bool:
                assert torch.equal(part, single), (name, i)
            elif name in ("sad_depth", "ssim_depth"):
                # Arg-min over bins: a near-tie may flip with float noise at a rare pixel.
                assert (part != single).float().mean() <= 0.01, (name, i)
            else:
                # Float noise of batched vs single convolutions, relative to the output's scale
                # (D̂_C is un-normalised by a std of tens of metres).
                atol = 2e-5 * max(1.0, float(single.abs().max()))
                torch.testing.assert_close(part, single, rtol=1e-4, atol=atol, msg=f"{name}[{i}]")


# --------------------------------------------------------------------------- pretrained weights


@pytest.fixture(scope="module")
def torchvision_resnet18(tmp_path_factory) -> tuple[Path, dict[str, torch.Tensor]]:
    """A torchvision-format ResNet-18 state_dict file (with a classifier) of random weights."""
    torch.manual_seed(7)
    encoder = ResNetEncoder(18)
    state = {k: v.clone() for k, v in encoder.state_dict().items()}
    for k in state:
        if k.endswith("running_mean") or k.endswith("bias"):
            state[k] = torch.randn_like(state[k])  # distinguishable from a fresh init
    state["fc.weight"], state["fc.bias"] = torch.randn(1000, 512), torch.randn(1000)
    path = tmp_path_factory.mktemp("weights") / "resnet18.pth"
    torch.save(state, path)
    return path, state


def test_pretrained_loads_into_all_three_resnets(torchvision_resnet18) -> None:
    path, state = torchvision_resnet18
    cfg = tiny_config().model
    for model in (build_model(cfg, pretrained=path), build_model(replace(cfg, pretrained=str(path)))):
        for encoder in (model.depth_net.encoder, model.teacher.encoder):
            loaded = encoder.state_dict()
            assert all(torch.equal(loaded[k], v) for k, v in state.items() if not k.startswith("fc."))
        pose = model.pose_net.encoder.state_dict()
        conv1 = state["conv1.weight"]  # (64, 3, 7, 7)
        assert torch.equal(pose["conv1.weight"], torch.cat([conv1, conv1], dim=1) / 2)
        assert all(torch.equal(pose[k], v) for k, v in state.items() if not k.startswith(("fc.", "conv1.")))


def test_bad_pretrained_files_raise_input_error_naming_the_path(tmp_path: Path) -> None:
    cfg = tiny_config().model
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(bytes(range(256)) * 8)
    resnet34 = tmp_path / "resnet34.pth"
    torch.save(ResNetEncoder(34).state_dict(), resnet34)
    not_a_dict = tmp_path / "tensor.pth"
    torch.save(torch.zeros(3), not_a_dict)
    missing = tmp_path / "nowhere" / "resnet18.pth"
    for path in (garbage, resnet34, not_a_dict, missing):
        with pytest.raises(InputError, match=str(path).replace(".", r"\.")):
            build_model(cfg, pretrained=path)
    with pytest.raises(InputError, match="resnet34"):
        build_model(replace(cfg, pretrained=str(resnet34)))


# --------------------------------------------------------------------------- matching augmentation


def test_matching_augmented_sample_matches_the_target_with_the_identity_pose(batch3: FrameBatch) -> None:
    model = tiny_model()
    randomise_batch_norm_stats(model, seed=3)
    model.eval()
    batch = select(batch3, slice(0, 2))
    augmented = replace(batch, matching_augmented=torch.tensor([True, False]))
    with torch.no_grad():
        plain, out = model(batch), model(augmented)
        # The same cost volume from the transformer fed the target's features as context with
        # the identity pose and the scaled intrinsics.
        features = model.matching(batch.target[:1])  # (1, C, h, w)
        h, w = features.shape[-2:]
        K = scale_intrinsics(batch.K[:1], w / 192, h / 64)
        source = EpipolarSource(features, K, torch.eye(4)[None], out.depth_bins[:1])
        expected = model.transformer(features, source)
    torch.testing.assert_close(out.cost_volume.attention[:1], expected.attention, rtol=1e-4, atol=1e-6)
    # Identity pose: every candidate of a pixel is the pixel itself, so the attention is uniform.
    D = out.depth_bins.shape[1]
    assert out.cost_volume.valid[0].all()
    uniform = torch.full_like(out.cost_volume.attention[0], 1 / D)
    torch.testing.assert_close(out.cost_volume.attention[0], uniform)
    # The loss still gets the predicted poses; the other sample is untouched.
    torch.testing.assert_close(out.T_ctx_tgt, plain.T_ctx_tgt)
    for name, tensor in output_tensors(out).items():
        torch.testing.assert_close(tensor[1:], output_tensors(plain)[name][1:], msg=name)
    assert not torch.allclose(plain.cost_volume.attention[0], out.cost_volume.attention[0])


# --------------------------------------------------------------------------- poses


def test_predict_poses_inverts_previous_frames_only(batch3: FrameBatch) -> None:
    model = tiny_model()
    randomise_batch_norm_stats(model, seed=4)
    model.eval()
    target, contexts = batch3.target, batch3.contexts
    with torch.no_grad():
        poses = model.predict_poses(target, contexts, (-1, 1))
        backward = pose_vector_to_matrix(model.pose_net(contexts[:, 0], target), "euler")
        forward = pose_vector_to_matrix(model.pose_net(target, contexts[:, 1]), "euler")
        swapped = model.predict_poses(target, contexts.flip(1), (1, -1))
    assert poses.shape == (3, 2, 4, 4)
    assert torch.equal(poses[:, 0], invert_se3(backward))
    assert torch.equal(poses[:, 1], forward)
    # Offsets decide the direction, not positions: the same frames given as (+1, −1).
    assert torch.equal(swapped[:, 0], forward)
    assert torch.equal(swapped[:, 1], invert_se3(backward))
    # The forward pass uses exactly these poses.
    with torch.no_grad():
        torch.testing.assert_close(model(batch3).T_ctx_tgt, poses, rtol=0, atol=0)


def test_dataset_pose_source_warps_and_matches_with_the_batch_motion(batch3: FrameBatch) -> None:
    """``pose_source="dataset"``: the batch's own motion everywhere, the pose network never run."""
    assert batch3.T_ctx_tgt_gt is not None  # synthetic frames carry their camera motion
    model = tiny_model(0, "model.pose_source=dataset").eval()
    model.pose_net.forward = None  # would raise if called
    seen = []
    hook = model.transformer.register_forward_pre_hook(lambda _m, args: seen.append(args[1].T_ctx_tgt))
    with torch.no_grad():
        out = model(batch3)
    hook.remove()
    torch.testing.assert_close(out.T_ctx_tgt, batch3.T_ctx_tgt_gt, rtol=0, atol=0)
    torch.testing.assert_close(seen[0], batch3.T_ctx_tgt_gt[:, batch3.context_index(-1)], rtol=0, atol=0)
    # The same weights with the pose network give other poses, so the check above can fail.
    network = tiny_model(0).eval()
    with torch.no_grad():
        assert not torch.allclose(network(batch3).T_ctx_tgt, batch3.T_ctx_tgt_gt, atol=1e-3)
    with pytest.raises(ValueError, match="data.load_poses"):
        model(replace(batch3, T_ctx_tgt_gt=None))
    with pytest.raises(ValueError, match="pose_source"):
        tiny_model(0, "model.pose_source=odometry")


def test_axis_angle_option_reads_the_pose_vector_as_axis_angle(batch3: FrameBatch) -> None:
    model = tiny_model(0, "model.pose_rotation=axis_angle")
    randomise_batch_norm_stats(model, seed=5)
    model.eval()
    with torch.no_grad():
        poses = model.predict_poses(batch3.target, batch3.contexts, (-1, 1))
        vec = model.pose_net(batch3.target, batch3.contexts[:, 1])
    assert torch.equal(poses[:, 1], pose_vector_to_matrix(vec, "axis_angle"))


# --------------------------------------------------------------------------- adaptive bins


def test_adaptive_bins_follow_the_teacher_in_training_only(batch3: FrameBatch) -> None:
    model = tiny_model(0, "model.adaptive_bins=true", "model.adaptive_bins_momentum=0.9")
    start = model.bin_range.clone()
    model.train()
    with torch.no_grad():
        out = model(batch3)
    teacher = out.teacher_depths[0]
    expected = 0.9 * start + 0.1 * torch.stack([teacher.min(), teacher.max()])
    torch.testing.assert_close(model.bin_range, expected)
    # This forward used the range from before the update; the next one uses the new range.
    torch.testing.assert_close(out.depth_bins[:, [0, -1]], start.expand(3, 2))
    updated = model.bin_range.clone()
    with torch.no_grad():
        torch.testing.assert_close(model(batch3).depth_bins[0, [0, -1]], updated, rtol=1e-6, atol=0)
    assert not torch.equal(model.bin_range, updated)  # and moves it again

    model.eval()
    frozen = model.bin_range.clone()
    with torch.no_grad():
        model(batch3)
    assert torch.equal(model.bin_range, frozen)

    fixed = tiny_model().train()
    with torch.no_grad():
        fixed(batch3)
    assert torch.equal(fixed.bin_range, torch.tensor([0.1, 100.0]))

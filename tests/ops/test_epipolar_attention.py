"""Tests of the epipolar cross-attention op and its backend dispatcher (paper §3.2; docs/design.md: backends)."""

from __future__ import annotations

import importlib.util
import math
import os

import pytest
import torch

from depthformer import testing
from depthformer.ops import (
    AttentionParams,
    BackendUnavailableError,
    CandidateVolume,
    EpipolarSource,
    _dispatch,
    describe_backends,
    epipolar_coordinates,
    epipolar_cross_attention,
    epipolar_cross_attention_reference,
    epipolar_sample,
)

TOL = {
    "geometry": {"atol": 1e-9, "rtol": 0.0},  # float64 projection round trips
    "sample": {"atol": 1e-9, "rtol": 0.0},  # float64 bilinear taps at (nearly) integer pixels
    "naive": {"atol": 1e-10, "rtol": 1e-10},  # reference vs per-pixel loop, float64
    "sum": {"atol": 1e-12, "rtol": 0.0},  # attention sums, float64
}
F64 = torch.float64




def intrinsics(B: int, fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    K = torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=F64)
    return K.expand(B, 3, 3).clone()


def pose(B: int, R: torch.Tensor | None = None, t: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> torch.Tensor:
    T = torch.eye(4, dtype=F64).repeat(B, 1, 1)
    if R is not None:
        T[:, :3, :3] = R
    T[:, :3, 3] = torch.tensor(t, dtype=F64)
    return T


def random_params(C: int, heads: int, generator: torch.Generator) -> AttentionParams:
    return testing.random_params(C, heads, generator, dtype=F64)


# --- geometry of the candidates -------------------------------------------------------------


def test_identity_pose_candidates_equal_target_features():
    B, C, h, w, D = 2, 5, 5, 7, 6
    features = torch.randn(B, C, h, w, dtype=F64)
    bins = torch.linspace(0.5, 20.0, D, dtype=F64).expand(B, D)
    source = EpipolarSource(features, intrinsics(B, 6.0, 5.0, 3.0, 2.0), pose(B), bins)
    x, valid = epipolar_sample(source)
    assert x.shape == (B, h * w, D, C) and valid.shape == (B, h * w, D)
    assert bool(valid.all())
    expected = features.flatten(2).transpose(1, 2)[:, :, None, :].expand(B, h * w, D, C)  # (B, P, D, C)
    torch.testing.assert_close(x, expected, **TOL["sample"])
    # The principal point (u, v) = (3, 2): every candidate equal, and equal to the feature there.
    p = 2 * w + 3
    torch.testing.assert_close(x[:, p], features[:, :, 2, 3][:, None, :].expand(B, D, C), **TOL["sample"])


def test_principal_point_candidates_equal_under_forward_motion():
    # Pure forward translation keeps the principal point on its own ray: all candidates equal.
    B, C, h, w, D = 1, 3, 5, 7, 5
    features = torch.randn(B, C, h, w, dtype=F64)
    bins = torch.linspace(2.0, 30.0, D, dtype=F64).expand(B, D)
    source = EpipolarSource(features, intrinsics(B, 6.0, 5.0, 3.0, 2.0), pose(B, t=(0.0, 0.0, -1.0)), bins)
    x, valid = epipolar_sample(source)
    p = 2 * w + 3
    assert bool(valid[:, p].all())
    torch.testing.assert_close(x[:, p], features[:, :, 2, 3][:, None, :].expand(B, D, C), **TOL["sample"])
    # Its neighbour (u, v) = (4, 2) moves along its epipolar line, u' = 3 + d / (d − 1).
    assert bool(valid[:, p + 1].all())
    assert (x[:, p + 1, 0] - x[:, p + 1, -1]).abs().max() > 1e-3


def test_sideways_baseline_disparity():
    # Target point X maps to X' = X + t_ctx_tgt; with t = (−b, 0, 0), u' = fx (X − b)/Z + cx = u − fx·b/Z.
    B, h, w, D, fx, b = 2, 4, 9, 7, 8.0, 0.5
    bins = torch.linspace(1.0, 10.0, D, dtype=F64).expand(B, D)
    context = torch.arange(w, dtype=F64).view(1, 1, 1, w).expand(B, 2, h, w) * 0.3 + 1.0  # linear in u
    source = EpipolarSource(context.contiguous(), intrinsics(B, fx, fx, 4.0, 1.5), pose(B, t=(-b, 0.0, 0.0)), bins)
    uv, valid = epipolar_coordinates(source)
    v, u = torch.meshgrid(torch.arange(h, dtype=F64), torch.arange(w, dtype=F64), indexing="ij")
    u, v = u.reshape(1, -1, 1), v.reshape(1, -1, 1)  # (1, P, 1)
    expected_u = u - fx * b / bins[:, None, :]  # (B, P, D)
    torch.testing.assert_close(uv[..., 0], expected_u, **TOL["geometry"])
    torch.testing.assert_close(uv[..., 1], v.expand_as(expected_u), **TOL["geometry"])
    assert torch.equal(valid, (expected_u >= 0) & (expected_u <= w - 1))
    assert bool(valid.any()) and not bool(valid.all())
    # Bilinear sampling reproduces a map linear in u exactly inside the image.
    x, _ = epipolar_sample(source)
    torch.testing.assert_close(x[..., 0][valid], (expected_u * 0.3 + 1.0)[valid], **TOL["sample"])


def test_behind_camera_and_out_of_view_are_invalid():
    B, C, h, w, D = 1, 2, 4, 5, 6
    features = torch.randn(B, C, h, w, dtype=F64)
    K = intrinsics(B, 4.0, 4.0, 2.0, 1.5)
    bins = torch.linspace(1.0, 50.0, D, dtype=F64).expand(B, D)
    # 180° about the camera y axis: every point ends up behind the context camera.
    R = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=F64))
    _, valid = epipolar_coordinates(EpipolarSource(features, K, pose(B, R=R), bins))
    assert not bool(valid.any())
    # The context camera 100 m ahead: z' = d − 100 < 0 for every bin.
    source = EpipolarSource(features, K, pose(B, t=(0.0, 0.0, -100.0)), bins)
    _, valid = epipolar_coordinates(source)
    assert not bool(valid.any())
    x, _ = epipolar_sample(source)
    assert bool(torch.isfinite(x).all())  # invalid candidates are still computed
    # A huge sideways baseline: every projection leaves the image, though in front of the camera.
    _, valid = epipolar_coordinates(EpipolarSource(features, K, pose(B, t=(-1000.0, 0.0, 0.0)), bins))
    assert not bool(valid.any())
    # Sanity: the same cameras with identity pose are valid (away from the border, where
    # rounding of K⁻¹ then K may land a hair outside [0, w − 1]).
    _, valid = epipolar_coordinates(EpipolarSource(features, K, pose(B), bins))
    assert bool(valid.reshape(B, h, w, D)[:, 1:-1, 1:-1].all())


def test_sampling_gradients_reach_context_only():
    B, C, h, w, D = 1, 3, 4, 5, 4
    context = torch.randn(B, C, h, w, dtype=F64, requires_grad=True)
    K = intrinsics(B, 4.0, 4.0, 2.0, 1.5).requires_grad_()
    T = pose(B, t=(-0.3, 0.1, 0.2)).requires_grad_()
    bins = torch.linspace(1.0, 5.0, D, dtype=F64).expand(B, D).clone().requires_grad_()
    x, _ = epipolar_sample(EpipolarSource(context, K, T, bins))
    x.square().sum().backward()
    assert context.grad is not None and context.grad.abs().sum() > 0
    assert K.grad is None and T.grad is None and bins.grad is None
    assert torch.autograd.gradcheck(
        lambda c: epipolar_sample(EpipolarSource(c, K.detach(), T.detach(), bins.detach()))[0],
        (context.detach().requires_grad_(),),
    )


def test_source_validation_names_the_field():
    B, C, h, w = 2, 3, 4, 5
    good = {
        "context": torch.zeros(B, C, h, w),
        "K": torch.eye(3).expand(B, 3, 3),
        "T_ctx_tgt": torch.eye(4).expand(B, 4, 4),
        "depth_bins": torch.ones(B, 3),
    }
    EpipolarSource(**good)
    bad_values = [("K", torch.eye(3)), ("T_ctx_tgt", torch.eye(4).expand(B + 1, 4, 4)), ("depth_bins", torch.ones(3))]
    for field, bad in bad_values:
        with pytest.raises(ValueError, match=f"EpipolarSource.{field}"):
            EpipolarSource(**{**good, field: bad})
    with pytest.raises(ValueError, match="EpipolarSource.K.*floating"):
        EpipolarSource(**{**good, "K": torch.eye(3, dtype=torch.long).expand(B, 3, 3)})
    with pytest.raises(ValueError, match="CandidateVolume.valid"):
        CandidateVolume(torch.zeros(B, 6, 3, C), torch.ones(B, 6, 3))  # not bool
    with pytest.raises(ValueError, match="CandidateVolume.valid"):
        CandidateVolume(torch.zeros(B, 6, 3, C), torch.ones(B, 6, 4, dtype=torch.bool))


# --- the reference layer --------------------------------------------------------------------


def naive_layer(t: torch.Tensor, x: torch.Tensor, valid: torch.Tensor, p: AttentionParams):
    """Per-pixel, per-head loop written straight from paper §3.2."""
    B, P, C = t.shape
    D, H = x.shape[2], p.heads
    Ch = C // H

    def ln(z, g, b):
        mean = z.mean(-1, keepdim=True)
        var = ((z - mean) ** 2).mean(-1, keepdim=True)
        return (z - mean) / torch.sqrt(var + p.eps) * g + b

    t_out, attn, logits = t.clone(), torch.zeros(B, P, D, dtype=t.dtype), torch.zeros(B, P, D, dtype=t.dtype)
    for bi in range(B):
        for pi in range(P):
            q = p.w_q @ ln(t[bi, pi], p.ln_t_weight, p.ln_t_bias) + p.b_q
            heads_out = []
            for hi in range(H):
                sl = slice(hi * Ch, (hi + 1) * Ch)
                scores, values = {}, {}
                for i in range(D):
                    xn = ln(x[bi, pi, i], p.ln_x_weight, p.ln_x_bias)
                    k, v = p.w_k @ xn + p.b_k, p.w_v @ xn + p.b_v
                    s = float(q[sl] @ k[sl]) / math.sqrt(Ch)
                    if valid[bi, pi, i]:
                        scores[i], values[i] = s, v[sl]
                        logits[bi, pi, i] += s
                top = max(scores.values(), default=0.0)
                norm = sum(math.exp(s - top) for s in scores.values())
                mixed = torch.zeros(Ch, dtype=t.dtype)
                for i, s in scores.items():
                    a = math.exp(s - top) / norm
                    attn[bi, pi, i] += a / H
                    mixed = mixed + a * values[i]
                heads_out.append(mixed)
            if bool(valid[bi, pi].any()):
                t_out[bi, pi] = t[bi, pi] + p.w_o @ torch.cat(heads_out) + p.b_o
    return t_out, attn, logits


@pytest.fixture
def volume_case():
    g = torch.Generator().manual_seed(0)
    B, P, D, C, H = 2, 6, 5, 8, 2
    t = torch.randn(B, P, C, generator=g, dtype=F64)
    x = torch.randn(B, P, D, C, generator=g, dtype=F64)
    valid = torch.rand(B, P, D, generator=g) > 0.4
    valid[0, 1] = False  # a pixel without any valid candidate
    valid[1, 4] = False
    valid[1, 0] = True
    return t, CandidateVolume(x, valid), random_params(C, H, g)


def test_reference_matches_naive_loop(volume_case):
    t, volume, params = volume_case
    got = epipolar_cross_attention_reference(t, volume, params)
    want = naive_layer(t, volume.x, volume.valid, params)
    for g_, w_ in zip(got, want):
        torch.testing.assert_close(g_, w_, **TOL["naive"])


def test_reference_masking(volume_case):
    t, volume, params = volume_case
    t_out, attn, logits = epipolar_cross_attention(t, volume, params, backend="torch", return_logits=True)
    valid = volume.valid
    assert bool((attn[~valid] == 0).all()) and bool((logits[~valid] == 0).all())
    empty = ~valid.any(-1)  # (B, P)
    assert int(empty.sum()) == 2
    assert torch.equal(t_out[empty], t[empty])
    assert bool((attn[empty] == 0).all())
    torch.testing.assert_close(attn.sum(-1)[~empty], torch.ones(int((~empty).sum()), dtype=F64), **TOL["sum"])
    assert not torch.equal(t_out[~empty], t[~empty])
    assert bool((logits[valid] != 0).all())


def test_invalid_candidate_values_do_not_matter(volume_case):
    t, volume, params = volume_case
    scrambled = torch.where(volume.valid[..., None], volume.x, torch.randn_like(volume.x) * 100)
    a = epipolar_cross_attention_reference(t, volume, params)
    b = epipolar_cross_attention_reference(t, CandidateVolume(scrambled, volume.valid), params)
    for x_, y_ in zip(a, b):
        torch.testing.assert_close(x_, y_, **TOL["naive"])


def test_source_and_volume_paths_agree():
    g = torch.Generator().manual_seed(1)
    B, C, h, w, D = 2, 8, 3, 4, 5
    context = torch.randn(B, C, h, w, generator=g, dtype=F64)
    bins = torch.linspace(0.5, 8.0, D, dtype=F64).expand(B, D)
    source = EpipolarSource(context, intrinsics(B, 3.0, 3.0, 1.5, 1.0), pose(B, t=(-0.6, 0.05, 0.1)), bins)
    t = torch.randn(B, h * w, C, generator=g, dtype=F64)
    params = random_params(C, 2, g)
    a = epipolar_cross_attention_reference(t, source, params)
    b = epipolar_cross_attention_reference(t, CandidateVolume(*epipolar_sample(source)), params)
    for x_, y_ in zip(a, b):
        torch.testing.assert_close(x_, y_, **TOL["naive"])


def test_public_op_checks_inputs(volume_case):
    t, volume, params = volume_case
    with pytest.raises(ValueError, match="t: expected shape"):
        epipolar_cross_attention(t[:, :-1], volume, params, backend="torch")
    with pytest.raises(ValueError, match="heads"):
        epipolar_cross_attention(t, volume, AttentionParams(**{**params.__dict__, "heads": 3}), backend="torch")
    with pytest.raises(ValueError, match="AttentionParams.w_k"):
        epipolar_cross_attention(t, volume, AttentionParams(**{**params.__dict__, "w_k": params.w_k[:4]}))


# --- dispatcher ----------------------------------------------------------------------------


def test_unknown_backend_lists_known(volume_case, monkeypatch):
    monkeypatch.delenv(_dispatch.ENV_VAR, raising=False)
    t, volume, params = volume_case
    with pytest.raises(ValueError, match="known backends: auto, torch, triton, cuda"):
        epipolar_cross_attention(t, volume, params, backend="numpy")
    monkeypatch.setenv(_dispatch.ENV_VAR, "fortran")
    with pytest.raises(ValueError, match="DEPTHFORMER_BACKEND.*fortran"):
        epipolar_cross_attention(t, volume, params)


@pytest.mark.parametrize("name", ["triton", "cuda"])
def test_unavailable_backend_raises_with_reasons(volume_case, name):
    t, volume, params = volume_case  # CPU float64 inputs
    with pytest.raises(BackendUnavailableError) as info:
        epipolar_cross_attention(t, volume, params, backend=name)
    assert info.value.backend == name
    assert any("float32 and bfloat16" in r for r in info.value.reasons)  # the inputs are float64
    if name == "cuda":
        assert any("not on a CUDA device" in r for r in info.value.reasons)
    if name == "cuda" and not torch.cuda.is_available():
        assert any("no CUDA device" in r for r in info.value.reasons)
    if name == "cuda" and torch.version.cuda is None:  # a CPU build of torch: the extension cannot exist
        assert any(r.startswith("CUDA extension missing") for r in info.value.reasons)
    assert all(r in str(info.value) for r in info.value.reasons)


def test_environment_variable_and_precedence(volume_case, monkeypatch):
    t, volume, params = volume_case
    monkeypatch.setenv(_dispatch.ENV_VAR, "cuda")
    with pytest.raises(BackendUnavailableError):
        epipolar_cross_attention(t, volume, params)
    epipolar_cross_attention(t, volume, params, backend="torch")  # the argument wins
    monkeypatch.setenv(_dispatch.ENV_VAR, "torch")
    assert _dispatch.select_backend(t, volume, params).name == "torch"
    with pytest.raises(BackendUnavailableError):
        epipolar_cross_attention(t, volume, params, backend="triton")  # no silent fallback


def test_auto_picks_torch_on_cpu(volume_case, monkeypatch):
    monkeypatch.delenv(_dispatch.ENV_VAR, raising=False)
    t, volume, params = volume_case
    assert _dispatch.resolve_backend_name(None) == "auto"
    assert _dispatch.select_backend(t, volume, params).name == "torch"
    assert _dispatch.select_backend(t, volume, params, "auto").name == "torch"
    table = describe_backends("cpu")
    assert set(table) == {"torch", "triton", "cuda"}
    assert table["torch"] == [] and table["cuda"]
    # With the interpreter on (tests/conftest.py), Triton can run CPU inputs when asked by name.
    interpreted = os.environ.get("TRITON_INTERPRET") == "1" and importlib.util.find_spec("triton") is not None
    assert (table["triton"] == []) == interpreted


def test_auto_backend_compiles_without_graph_breaks(volume_case, monkeypatch, caplog):
    """The default backend (``auto``) logs its choice, but not while compiling: a logger call
    inside a compiled region is a graph break, one per layer of the transformer."""
    monkeypatch.delenv(_dispatch.ENV_VAR, raising=False)
    t, volume, params = volume_case
    caplog.set_level("DEBUG", logger=_dispatch.logger.name)
    torch._dynamo.reset()
    compiled = torch.compile(lambda t_in: epipolar_cross_attention(t_in, volume, params)[0], fullgraph=True)
    torch.testing.assert_close(compiled(t), epipolar_cross_attention(t, volume, params)[0])
    assert "auto backend: torch" in caplog.text  # the eager call still says which backend ran


def test_param_tensor_names_are_the_tensor_fields():
    """``PARAM_TENSOR_NAMES`` (what compiled code iterates over instead of ``vars(params)``):
    the twelve tensors of ``AttentionParams`` in declaration order, not ``heads`` or ``eps``."""
    from depthformer.ops.epipolar_attention import PARAM_TENSOR_NAMES

    assert PARAM_TENSOR_NAMES == (
        "ln_t_weight", "ln_t_bias", "ln_x_weight", "ln_x_bias",
        "w_q", "w_k", "w_v", "w_o", "b_q", "b_k", "b_v", "b_o",
    )  # fmt: skip

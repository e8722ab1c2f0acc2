"""Experiment configuration: a tree of frozen dataclasses.

The defaults are the paper's KITTI setting (paper §3–4; docs/design.md: model, losses). YAML
files hold only differences from them; ``--set a.b=c`` overrides one value on top. An unknown
key or a value of the wrong type is a :class:`ConfigError` naming the dotted path. Only the
factories (``models/factory.py``, ``losses/factory.py``) and the training code turn these records
into constructor arguments.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from depthformer.errors import InputError


class ConfigError(InputError):
    """A configuration file or override is invalid; the message names the key or file."""


@dataclass(frozen=True)
class SyntheticDataConfig:
    """Procedural sequences of ``depthformer.data.synthetic`` (the embedded default dataset)."""

    train_seeds: tuple[int, ...] = (0, 1, 2, 3)
    val_seeds: tuple[int, ...] = (1000,)
    frames_per_sequence: int = 24
    num_boxes: int = 6
    # Forward speed of the camera, metres per frame, drawn per sequence (the parallax grows with it).
    speed_range: tuple[float, float] = (0.5, 1.5)
    # Folder of rendered sequences shared between runs and processes ("" = render in memory
    # every time); see depthformer.data.synthetic_cache.
    cache_dir: str = ""


@dataclass(frozen=True)
class DataConfig:
    """Datasets and augmentation (docs/design.md: losses)."""

    dataset: Literal["kitti", "ddad", "folder", "synthetic"] = "kitti"
    root: str = ""
    split: str = "eigen_zhou"
    height: int = 192
    width: int = 640
    context_offsets: tuple[int, ...] = (-1, 1)
    brightness: float = 0.2
    contrast: float = 0.2
    saturation: float = 0.2
    hue: float = 0.05
    flip_probability: float = 0.5
    intrinsics: Literal["calibration", "kitti_average"] = "calibration"
    image_ext: str = ".jpg"
    num_workers: int = 4
    skip_bad_samples: bool = False
    # KITTI: give every sample its camera motion from the drive's OXTS packets (T_ctx_tgt_gt;
    # data.kitti_oxts), for model.pose_source=dataset. Synthetic and DDAD samples always carry it.
    load_poses: bool = False
    synthetic: SyntheticDataConfig = field(default_factory=SyntheticDataConfig)


@dataclass(frozen=True)
class ModelConfig:
    """Architecture (paper §3; docs/design.md: model)."""

    matching_channels: int = 128
    attention_heads: int = 8
    attention_layers: int = 6
    self_attention: Literal["candidates", "target", "none"] = "candidates"
    attention_backend: str | None = None
    # GiB of working memory for one chunk of pixels of the candidate stack (sampling, every
    # candidate self-attention and cross layer, recomputed in backward; models.attention); None:
    # all pixels at once, every (B, P, D, C) volume kept (self_attention=candidates only). Set,
    # the matching network's full-resolution tail is recomputed in backward too (models.matching:
    # 399 → 67 MiB saved an image at 640×192, C = 128, fp32); None: nothing is recomputed.
    # Fewer chunks are faster (each costs host time) and need more memory: at 640×192 (triton,
    # fp32, H200) 2 GiB gives 7 chunks, 1016 ms and a 1650 MiB peak; 3 GiB 5 chunks, 837 ms and
    # 2351 MiB, the fastest step measured within 2.5 GB; 4 GiB 753 ms and 3061 MiB
    # (benchmarks/results/train_step_ed7ae3a_nvidia_h200.json).
    memory_budget_gb: float | None = 3.0
    num_bins: int = 128
    min_depth: float = 0.1
    max_depth: float = 100.0
    bin_spacing: Literal["sid", "linear", "inverse"] = "sid"
    adaptive_bins: bool = False
    adaptive_bins_momentum: float = 0.99
    high_response_radius: int = 1
    confidence_threshold: float = 0.1
    # The decoder's cost-volume mask (models.decoding.mask_cost_volume): "confidence" zeroes
    # columns below λ_min (paper §3.3.1), "valid" those with an invalid candidate (released code),
    # "all" every column (an ablation: the depth network sees the image alone).
    volume_mask: Literal["confidence", "valid", "none", "all"] = "confidence"
    # The volume at the depth network's input: "probability" (the attention as is, 1/D per bin
    # when uniform; the paper) or "bins" (× D: 1 per bin when uniform, the scale of the layer1
    # features it is concatenated with; models.depth_net).
    volume_scale: Literal["probability", "bins"] = "probability"
    context_blocks: int = 8
    context_channels: int = 16
    num_scales: int = 4
    resnet_layers: int = 18
    pose_rotation: Literal["euler", "axis_angle"] = "euler"
    # Scale of the pose network's translation outputs (×0.01, like the rotation; docs/design.md: model).
    # 1 helped at fast motion and made the pose overshoot at normal speed (README, Results).
    pose_translation_scale: float = 0.01
    # Where the camera motion of every warp and of the cost volume comes from: "network" (the
    # pose network, docs/design.md: model) or "dataset" (the batch's T_ctx_tgt_gt: synthetic and DDAD
    # frames carry it, KITTI with data.load_poses from its OXTS packets; ours). With a known
    # metric motion the depths are metric and the pose network is not used.
    pose_source: Literal["network", "dataset"] = "network"
    # Metres at which the untrained depth and teacher networks' output is centred (None:
    # PyTorch's initialisation, about 0.2 m over 0.1-100 m; ours). With pose_source=dataset the
    # depth must start near the scene's scale: from 0.2 m the tiny CPU teacher ended at 1/100
    # of the truth (benchmarks/results/given_pose_fast_tiny_cpu.json).
    initial_depth: float | None = None
    pretrained: str | None = None


@dataclass(frozen=True)
class LossConfig:
    """The training objective's weights and switches (paper §3.4; docs/design.md: losses).

    Every field that :class:`~depthformer.losses.objective.LossWeights` has is copied to it by
    name (:func:`depthformer.losses.factory.build_loss_weights`), and its meaning is documented
    there once. The fields of :data:`depthformer.losses.factory.TRAINER_OPTIONS` are read by the
    trainer itself (a supervised weight and two warm-up schedules), documented here.
    """

    ssim_alpha: float = 0.85
    smoothness: float = 1e-4
    high_response: float = 0.5
    context: float = 0.5
    teacher: float = 1.0
    # train.objective=matching_supervised only: weight of the cost volume's cross-entropy at the
    # true depth's bins (losses.supervised; 0: the smooth L1 of D̂_H and D̂_C alone).
    matching_volume: float = 0.0
    automask: bool = True
    # Steps at the start of training without auto-masking (0 = the paper). From scratch (no
    # ImageNet weights) auto-masking rewards the first, sideways pose guesses: pixels a wrong
    # motion makes worse drop out of the loss, so the pose locks into a near-identity warp for
    # ~1000 steps; a few dozen unmasked steps point it forward first.
    automask_warmup_steps: int = 0
    teacher_ratio: float = 2.0
    use_teacher_mask: bool = True
    teacher_mask_confident_only: bool = False
    consistency_mean: Literal["image", "mask"] = "image"
    automask_multi: bool = True
    volume_hints: float = 0.0
    hint_min_shift: float = 1.0
    # Weight of the cost volume's expected photometric error (losses.volume; ours; 0 = the
    # paper's literal objective, selectable). L_p at every depth bin weighted by the attention
    # reaches every bin, where D̂_H's loss reaches three; the default differs from the paper
    # because without it the transformer's gradient sits near 1e-10, below Adam's eps, and the
    # matcher does not learn from scratch (docs/design.md: losses; docs/results.md).
    volume_photometric: float = 1.0
    # Weight of the teacher's hints for the cost volume (losses.objective; ours; 0 = off): the
    # volume's cross-entropy at the detached single-frame depth's bins where that depth warps
    # better than D̂_C.
    volume_teacher: float = 0.0


@dataclass(frozen=True)
class TrainConfig:
    """Optimisation schedule and run bookkeeping (docs/design.md: losses)."""

    batch_size: int = 1
    learning_rate: float = 2e-4
    betas: tuple[float, float] = (0.9, 0.999)
    lr_step_epochs: int = 20
    lr_gamma: float = 0.5
    epochs: int = 50
    max_steps: int | None = None
    # Wall-clock budget of the training loop in minutes: stop at the step boundary where the
    # next step would end past it (None = no budget).
    max_minutes: float | None = None
    freeze_last_epochs: int = 5
    # Steps at the start in which the two depth networks take no update, held at their initial,
    # nearly constant depth, while the pose network learns (0 = the paper; ours). From scratch a
    # first motion guessed backwards is pulled forward by the photometric loss only while the
    # depth cannot adapt to it: seed 2 at 320x96 reached a translation cosine of 0.97 with the
    # truth by step 50 with 40 such steps, 0.46 by step 90 without; with a small matcher, the seed
    # whose motion wavered held 0.98 after step 50 against 0.73 (benchmarks/results/
    # pose_warmup_320x96_cpu/); on the tiny CPU model (3 seeds, 300 steps) the mean teacher AbsRel
    # fell from 0.309 to 0.272 (benchmarks/results/pose_warmup_tiny_cpu/). At 640x192 (6 runs,
    # benchmarks/results/pose_warmup_640x192_h100/) no pose network found the motion with it.
    pose_warmup_steps: int = 0
    # Steps at the start trained on frames resized to coarse_size (height, width, multiples of
    # 32, at least 64; intrinsics rescaled; frames no larger train as given), then the configured
    # resolution. 0 is the paper (640x192 throughout); the default differs because from scratch
    # at 640x192 the pose network rarely finds the motion, and without it the matcher gets no
    # gradient: at 640x192 with 100 steps at 192x64 first the translation pointed along the truth
    # (cosine 0.98-1.00) in 6 of 6 runs and D_H and D_C beat SSIM arg-min in 5 of 6, against 1 of 6
    # and 1 of 6 with the translation outputs x0.1 and 0 of 6 and 1 of 6 with a pose warm-up
    # (benchmarks/results/coarse_640x192_h200/, pose_scale0.1_640x192_h100/, pose_warmup_640x192_h100/).
    coarse_steps: int = 100
    coarse_size: tuple[int, int] = (64, 192)
    matching_augmentation: float = 0.0
    # "photometric": the self-supervised objective (paper §3.4). "matching_supervised": the
    # matching module alone, with the true pose, regressed onto the true depth (paper §4.5;
    # losses.supervised); needs data with true depth and poses.
    objective: Literal["photometric", "matching_supervised"] = "photometric"
    # A checkpoint whose matching module (features, transformer, context adjustment) initialises
    # this run's; freeze_matcher keeps it fixed (training.matcher).
    matcher_init: str | None = None
    freeze_matcher: bool = False
    precision: Literal["fp32", "bf16"] = "fp32"
    # CUDA only: let cuBLAS run fp32 matrix products (linear layers, batched products) on TF32
    # tensor cores: 10-bit-mantissa inputs, fp32 accumulation. This covers the fp32 dense parts
    # of the fused attention layer, which run in fp32 also under bf16 autocast. Off: exact fp32
    # products, PyTorch's default (cuDNN convolutions use TF32 by PyTorch's default either way).
    tf32: bool = False
    # "transformer": run the epipolar transformer (the cost volume's 6 layers) under torch.compile
    # (Inductor, shapes specialised). Eager, its many small operators leave the fused stack bound
    # by the host: on H100s its bf16 forward+backward took 32-46 ms eager against 11-17 ms compiled
    # with CUDA graphs (benchmarks/results/attention_stack_{80cbc28,4210637}_nvidia_h100.json). The
    # first steps compile (a minute or more). A KITTI training step in bf16 + TF32 on an H100: 390 ms
    # eager, 258 ms compiled (benchmarks/results/train_step_baaa352_nvidia_h100.json).
    compile: Literal["none", "transformer"] = "none"
    grad_clip: float | None = None
    seed: int = 0
    # torch.use_deterministic_algorithms(True, warn_only=True); the triton backend then sums the
    # context gradient in int64 fixed point (bitwise reproducible; a second backward pass).
    deterministic: bool = False
    checkpoint_every: int = 1000
    log_every: int = 50
    val_every: int | None = None


@dataclass(frozen=True)
class EvalConfig:
    """Evaluation protocol (docs/design.md: evaluation)."""

    min_depth: float = 1e-3
    max_depth: float = 80.0
    garg_crop: bool = True
    median_scaling: bool = True
    post_process: bool = False


@dataclass(frozen=True)
class Config:
    """The whole experiment."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


# --------------------------------------------------------------------------- type checking


def _convert(value: Any, tp: Any, path: str) -> Any:
    """Check ``value`` against the annotation ``tp``; return it converted (lists → tuples)."""
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(tp)
        if value is None and type(None) in options:
            return None
        errors = []
        for option in options:
            if option is type(None):
                continue
            try:
                return _convert(value, option, path)
            except ConfigError as err:
                errors.append(str(err))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{path}: {value!r} matches none of {tp}")
    if origin is Literal:
        choices = typing.get_args(tp)
        if value not in choices:
            raise ConfigError(f"{path}: expected one of {list(choices)}, got {value!r}")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{path}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{path}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(v, a, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: expected a mapping, got {value!r}")
        return _build(tp, value, path)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{path}: unsupported annotation {tp}")  # pragma: no cover - a coding error


def _build(cls: type, values: dict[str, Any], path: str = "", base: Any = None) -> Any:
    """Instantiate dataclass ``cls`` from ``values`` on top of ``base`` (or the defaults)."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in values:
        if key not in names:
            dotted = f"{path}.{key}" if path else key
            raise ConfigError(f"{dotted}: unknown key (known: {', '.join(sorted(names))})")
    base = base if base is not None else cls()
    kwargs = {}
    for name in names:
        dotted = f"{path}.{name}" if path else name
        if name not in values:
            continue
        value = values[name]
        current = getattr(base, name)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            kwargs[name] = _build(type(current), value, dotted, current)
        else:
            kwargs[name] = _convert(value, hints[name], dotted)
    return dataclasses.replace(base, **kwargs)


# --------------------------------------------------------------------------- loading


def _parse_override(item: str) -> dict[str, Any]:
    """``"a.b=c"`` → ``{"a": {"b": yaml(c)}}``."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. model.num_bins=64")
    key, raw = item.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise ConfigError(f"--set {item!r}: malformed key {key!r}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as err:
        raise ConfigError(f"--set {item!r}: cannot parse value: {err}") from None
    nested: dict[str, Any] = {parts[-1]: value}
    for part in reversed(parts[:-1]):
        nested = {part: nested}
    return nested


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    out = dict(a)
    for key, value in b.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def read_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML config file into a mapping; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        values = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: invalid YAML: {err}") from None
    if not isinstance(values, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return values


def apply_overrides(
    cfg: Config, path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()
) -> Config:
    """``cfg`` with a YAML file's differences, then ``--set`` overrides, on top.

    Args:
        cfg: the base config (the defaults, or e.g. a checkpoint's resolved config).
        path: a YAML file of differences, or None.
        overrides: ``"a.b=c"`` strings; values are parsed as YAML (``true``, ``64``, ``[1, 2]``).

    Raises:
        ConfigError: unknown key, wrong type or unreadable file, naming the path/key.
    """
    values = config_to_dict(cfg)
    if path is not None:
        file_values = read_yaml(path)
        try:
            _build(Config, file_values)
        except ConfigError as err:
            raise ConfigError(f"{path}: {err}") from None
        values = _merge(values, file_values)
    for item in overrides:
        values = _merge(values, _parse_override(item))
    return _build(Config, values)


def load_config(path: str | Path | None = None, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Defaults, then the YAML file's differences, then ``--set`` overrides (see :func:`apply_overrides`)."""
    return apply_overrides(Config(), path, overrides)


def config_from_dict(values: dict[str, Any]) -> Config:
    """Rebuild a config from :func:`config_to_dict` output (e.g. from a checkpoint)."""
    return _build(Config, values)


def config_to_dict(config: Any) -> dict[str, Any]:
    """Plain nested dict (tuples as lists) for YAML/JSON."""

    def plain(value: Any) -> Any:
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        return value

    return plain(config)


def dump_config(config: Config, path: str | Path) -> None:
    """Write the resolved config as YAML."""
    Path(path).write_text(yaml.safe_dump(config_to_dict(config), sort_keys=False))

"""Backend registry for the epipolar cross-attention op (docs/design.md: backends).

Every backend computes the same function as the PyTorch reference
(:func:`depthformer.ops.reference.epipolar_cross_attention_reference`). A backend is a
``check`` that lists the reasons it cannot run given inputs (empty list: it can) and a ``load``
that returns its implementation; the Triton backend is imported only when loaded, so a missing
toolchain costs nothing until it is asked for. Backends import only
:mod:`depthformer.ops.common`, never this module.

Resolution order: the explicit ``backend=`` argument, then the model config's value (the caller
passes it in as the same argument; ``None`` means unset), then the environment variable
``DEPTHFORMER_BACKEND``, then ``"auto"``: the first of ``cuda``, ``triton``, ``torch`` whose
check passes. A named backend that cannot run raises :class:`BackendUnavailableError` with its
reasons; there is no silent fallback.
"""

from __future__ import annotations

import importlib.util
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass

import torch

from depthformer.ops import reference
from depthformer.ops._extension import extension_status
from depthformer.ops.common import (
    PARAM_TENSOR_NAMES,
    AttentionParams,
    BackendUnavailableError,
    Check,
    EpipolarSource,
    Implementation,
    Source,
)

logger = logging.getLogger(__name__)

ENV_VAR = "DEPTHFORMER_BACKEND"
AUTO = "auto"
AUTO_ORDER = ("cuda", "triton", "torch")  # fastest first

@dataclass(frozen=True)
class Backend:
    """One registered backend.

    Attributes:
        name: ``"torch"``, ``"triton"`` or ``"cuda"``.
        check: ``check(t, source, params) -> list[str]`` reasons it cannot run these inputs.
        load: returns ``impl(t, source, params, need_attention) -> (t_out, attn, logits)`` with
            the shapes of the reference (``attn`` and ``logits`` may be ``None`` when
            ``need_attention`` is False); only called after ``check`` returned no reasons.
        auto_check: the check ``"auto"`` uses instead of ``check`` (``None``: the same), for
            backends that can run an input but should not be picked as the fastest (the Triton
            CPU interpreter).
    """

    name: str
    check: Check
    load: Callable[[], Implementation]
    auto_check: Check | None = None


_REGISTRY: dict[str, Backend] = {}


def register_backend(
    name: str, check: Check, load: Callable[[], Implementation], auto_check: Check | None = None
) -> None:
    """Add or replace a backend (later kernels call this, or edit the entries below)."""
    _REGISTRY[name] = Backend(name=name, check=check, load=load, auto_check=auto_check)


def backend_names() -> tuple[str, ...]:
    """Names accepted by ``backend=``: ``"auto"`` and every registered backend."""
    return (AUTO, *_REGISTRY)


def resolve_backend_name(backend: str | None) -> str:
    """The backend name after the argument → environment → ``"auto"`` resolution.

    Args:
        backend: explicit argument or config value; ``None`` means unset.

    Returns:
        A name from :func:`backend_names`.

    Raises:
        ValueError: the name (from the argument or from ``DEPTHFORMER_BACKEND``) is unknown.
    """
    origin = "backend"
    if backend is None:
        env = os.environ.get(ENV_VAR, "").strip().lower()
        backend, origin = (env, f"environment variable {ENV_VAR}") if env else (AUTO, "default")
    if backend not in backend_names():
        raise ValueError(f"{origin}: unknown backend {backend!r}; known backends: {', '.join(backend_names())}")
    return backend


def select_backend(
    t: torch.Tensor, source: Source, params: AttentionParams, backend: str | None = None
) -> Backend:
    """The backend that runs these inputs.

    Args:
        t: (B, P, C) target tokens; source, params: as for the op.
        backend: name, or ``None`` to resolve through ``DEPTHFORMER_BACKEND`` then ``"auto"``.

    Raises:
        ValueError: unknown backend name.
        BackendUnavailableError: the named backend (or, for ``"auto"``, every backend) refuses.
    """
    name = resolve_backend_name(backend)
    if name != AUTO:
        reasons = _REGISTRY[name].check(t, source, params)
        if reasons:
            raise BackendUnavailableError(name, reasons)
        return _REGISTRY[name]
    refusals: list[str] = []
    for candidate in AUTO_ORDER:
        entry = _REGISTRY[candidate]
        reasons = (entry.auto_check or entry.check)(t, source, params)
        if not reasons:
            if not torch.compiler.is_compiling():  # a logger call would break a compiled graph
                logger.debug("auto backend: %s (refused: %s)", candidate, refusals)
            return _REGISTRY[candidate]
        refusals.extend(f"{candidate}: {reason}" for reason in reasons)
    raise BackendUnavailableError(AUTO, refusals)


def describe_backends(device: torch.device | str | None = None) -> dict[str, list[str]]:
    """Availability of every backend for a generic float32 input, for ``depthformer info``.

    Args:
        device: where the probe input lives; default CUDA if available, else CPU.

    Returns:
        backend name → reasons it cannot run (empty list: available).
    """
    if device is None:
        device = "cuda" if torch.cuda.is_available() else "cpu"
    B, C, h, w, D, heads = 1, 16, 2, 2, 4, 2
    kw = {"dtype": torch.float32, "device": device}
    ones, eye = torch.ones(C, **kw), torch.eye(C, **kw)
    params = AttentionParams(ones, ones, ones, ones, eye, eye, eye, eye, ones, ones, ones, ones, heads=heads)
    source = EpipolarSource(
        context=torch.zeros(B, C, h, w, **kw),
        K=torch.eye(3, **kw).expand(B, 3, 3),
        T_ctx_tgt=torch.eye(4, **kw).expand(B, 4, 4),
        depth_bins=torch.linspace(1.0, 2.0, D, **kw).expand(B, D),
    )
    t = torch.zeros(B, h * w, C, **kw)
    return {name: entry.check(t, source, params) for name, entry in _REGISTRY.items()}


# --- the backends -----------------------------------------------------------------------------


def _torch_check(t: torch.Tensor, source: Source, params: AttentionParams) -> list[str]:
    return []  # the reference runs on any device and floating dtype


def _torch_load() -> Implementation:
    def run(t: torch.Tensor, source: Source, params: AttentionParams, need_attention: bool = True):
        t_out, attn, logits = reference.epipolar_cross_attention_reference(t, source, params)  # t_out needs attn
        return (t_out, attn, logits) if need_attention else (t_out, None, None)

    return run


TRITON_DTYPES = (torch.float32, torch.bfloat16)
TRITON_MAX_CHANNELS = 512  # mirrors depthformer.kernels.launch.MAX_CHANNELS (register tiles)
TRITON_MAX_BINS = 512  # mirrors depthformer.kernels.launch.MAX_BINS
TRITON_MIN_MAP_SIZE = 2  # mirrors depthformer.kernels.launch.MIN_MAP_SIZE


_TRITON_PROBE: dict[str, str | None] = {}  # "problem" -> the probe's answer, once per process


def _fused_input_reasons(
    backend: str, dtypes: tuple[torch.dtype, ...], t: torch.Tensor, features: torch.Tensor, params: AttentionParams
) -> list[str]:
    """What a fused backend refuses in the inputs' dtypes and head split (shared by triton and cuda)."""
    reasons = []
    if t.dtype not in dtypes:
        names = " and ".join(str(d).removeprefix("torch.") for d in dtypes)
        reasons.append(f"t has dtype {t.dtype}; the {backend} backend supports {names}")
    if features.dtype != t.dtype:
        reasons.append(f"candidate features have dtype {features.dtype} but t has {t.dtype}; they must match")
    mismatched = [name for name in PARAM_TENSOR_NAMES if getattr(params, name).dtype != t.dtype]
    if mismatched:
        reasons.append(f"AttentionParams {', '.join(mismatched)} not in t's dtype {t.dtype}")
    C = t.shape[-1]
    if params.heads < 1 or C % params.heads != 0:
        reasons.append(f"heads={params.heads} does not divide C={C}")
    return reasons


def _probe_triton() -> str | None:
    if importlib.util.find_spec("triton") is None:
        return "the triton package is not installed"
    try:
        import triton
    except Exception as error:  # noqa: BLE001 -- any import failure is a refusal reason, verbatim
        return f"triton is not importable: {type(error).__name__}: {error}"
    major = int(str(triton.__version__).split(".")[0])
    if major < 3:
        return f"triton {triton.__version__} is too old (need >= 3.0)"
    return None


@torch.compiler.assume_constant_result
def triton_import_problem() -> str | None:
    """Why Triton cannot be used at all (``None``: importable and recent enough).

    Probed once per process (:func:`forget_triton_probe` forgets the answer). Under
    ``torch.compile`` the answer is a trace-time constant: dynamo will not trace the probe's
    ``importlib`` calls, and on torch 2.11 it broke the graph there once per layer.
    """
    if "problem" not in _TRITON_PROBE:
        _TRITON_PROBE["problem"] = _probe_triton()
    return _TRITON_PROBE["problem"]


def forget_triton_probe() -> None:
    """Make the next :func:`triton_import_problem` probe again (tests that fake a missing Triton)."""
    _TRITON_PROBE.clear()


def triton_interpreted() -> bool:
    """Whether Triton kernels run on the CPU interpreter (``TRITON_INTERPRET=1``)."""
    return os.environ.get("TRITON_INTERPRET") == "1"


def _triton_check(t: torch.Tensor, source: Source, params: AttentionParams) -> list[str]:
    reasons = []
    problem = triton_import_problem()
    if problem is not None:
        reasons.append(problem)
    if t.device.type != "cuda" and not triton_interpreted():
        reasons.append(f"inputs are on {t.device}; Triton needs a CUDA device (or TRITON_INTERPRET=1)")
    if isinstance(source, EpipolarSource):
        features, D = source.context, source.depth_bins.shape[1]
        h, w = features.shape[-2:]
        if h * w and min(h, w) < TRITON_MIN_MAP_SIZE:
            reasons.append(f"context map {h}x{w}: the kernels' bilinear taps need at least 2x2")
    else:
        features, D = source.x, source.x.shape[2]
    reasons += _fused_input_reasons("triton", TRITON_DTYPES, t, features, params)
    C = t.shape[-1]
    if C > TRITON_MAX_CHANNELS:
        reasons.append(f"C={C} > {TRITON_MAX_CHANNELS} channels (register tiles of the kernel)")
    if D > TRITON_MAX_BINS:
        reasons.append(f"D={D} > {TRITON_MAX_BINS} depth bins (per-head logits held in registers)")
    return reasons


def _triton_auto_check(t: torch.Tensor, source: Source, params: AttentionParams) -> list[str]:
    reasons = _triton_check(t, source, params)
    if t.device.type != "cuda":  # the interpreter is correct but far slower than the reference
        reasons.append("auto does not pick the CPU interpreter (name backend='triton' to use it)")
    return reasons


def _triton_load() -> Implementation:
    # Imported here, not at the top: it imports the Triton kernels (and so triton itself), which
    # only a run on this backend needs.
    from depthformer.ops.triton_backend import epipolar_cross_attention_triton

    return epipolar_cross_attention_triton


CUDA_DTYPES = (torch.float32, torch.bfloat16)
CUDA_MAX_HEADS = 16  # mirrors csrc/epipolar_attention.h kMaxHeads (per-thread accumulators)
CUDA_MAX_CHANNELS = 512  # mirrors kMaxChannels
CUDA_MAX_BINS = 1024  # mirrors kMaxBins
CUDA_MAX_SHARED_BYTES = 227 * 1024  # a Hopper block's shared memory (opt-in); the op checks the device's


def cuda_shared_bytes(D: int, C: int, H: int) -> int:
    """Shared memory of the CUDA backward kernel's block (the larger of the two), in bytes:
    mirrors ``shared_layout`` in ``csrc/epipolar_attention.cu`` (a pixel's state; the same for
    fp32 and bf16)."""
    return 4 * (2 * H * C + 8 * CUDA_MAX_HEADS + 6 * D + 3 * H * D + 10 * D)


@torch.compiler.assume_constant_result
def _deterministic_algorithms() -> bool:
    """``torch.are_deterministic_algorithms_enabled()``, a trace-time constant under ``torch.compile``."""
    return torch.are_deterministic_algorithms_enabled()


@torch.compiler.assume_constant_result
def cuda_extension_problem() -> str | None:
    """Why the CUDA extension cannot be used (``None``: loaded), from :func:`extension_status`
    (found, JIT-built or missing once per process). A trace-time constant under ``torch.compile``,
    like :func:`triton_import_problem`."""
    status = extension_status()
    return None if status.module is not None else f"CUDA extension {status.state}: {status.detail}"


def _cuda_check(t: torch.Tensor, source: Source, params: AttentionParams) -> list[str]:
    reasons = []
    if not torch.cuda.is_available():
        reasons.append("no CUDA device (torch.cuda.is_available() is False)")
    if t.device.type != "cuda":
        reasons.append(f"inputs are on {t.device}, not on a CUDA device")
    problem = cuda_extension_problem()
    if problem is not None:
        reasons.append(problem)
    if isinstance(source, EpipolarSource):
        features, D = source.context, source.depth_bins.shape[1]
        if features.requires_grad and _deterministic_algorithms():
            reasons.append(
                "torch.use_deterministic_algorithms(True): the CUDA backward adds the context "
                "gradient with fp32 atomics, whose rounding depends on their order"
            )
    else:
        features, D = source.x, source.x.shape[2]
    reasons += _fused_input_reasons("cuda", CUDA_DTYPES, t, features, params)
    C, H = t.shape[-1], params.heads
    if H > CUDA_MAX_HEADS:
        reasons.append(f"heads={H} > {CUDA_MAX_HEADS} (per-thread accumulators of the kernels)")
    if C % 4 or C > CUDA_MAX_CHANNELS:
        reasons.append(f"C={C}: the kernels read four channels at a time and hold at most {CUDA_MAX_CHANNELS}")
    if D > CUDA_MAX_BINS:
        reasons.append(f"D={D} > {CUDA_MAX_BINS} depth bins")
    shared = cuda_shared_bytes(D, C, H)
    if shared > CUDA_MAX_SHARED_BYTES:
        reasons.append(f"a pixel's state needs {shared} bytes of shared memory (D={D}, C={C}, heads={H}), "
                       f"more than {CUDA_MAX_SHARED_BYTES}")  # fmt: skip
    return reasons


def _cuda_load() -> Implementation:
    # Imported here: it needs the compiled extension, which only a run on this backend does.
    from depthformer.ops.cuda_backend import epipolar_cross_attention_cuda

    return epipolar_cross_attention_cuda


register_backend("torch", _torch_check, _torch_load)
register_backend("triton", _triton_check, _triton_load, auto_check=_triton_auto_check)
register_backend("cuda", _cuda_check, _cuda_load)

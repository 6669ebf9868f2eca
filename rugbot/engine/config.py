"""The engine's resolved configuration: :func:`resolve` is the one place where ``params.train``
(pydantic, as the YAML says it) becomes what one neural run really does on this machine.

Resolved means: ``device: auto`` is a device, ``precision: auto`` a precision, ``attention: auto``
and ``lstm_kernel: auto`` the kernel this machine's calibration picks (:func:`rugbot.engine.calibration.pick`,
measured once per machine and cached; every candidate computes the same function), an option that needs
the C kernels and cannot have them is its documented fallback (with one warning), on CUDA the
CPU-only options are PyTorch's own, and an option a model does not use is ``None`` (so it neither
splits the run store nor is read). The run spec stores the :class:`EngineConfig`; the model and
:func:`rugbot.train.fit` read its attributes and never resolve again. Its :meth:`EngineConfig.key`
is what the run's key hashes (everything but ``eval_batch_size``, which changes no number).

Adding a speed option: a field of :class:`rugbot.params.TrainParams` (its default the paper's
path), a field here and its line in :func:`resolve`, and the engine code that reads it.
"""
from __future__ import annotations

import ast
import importlib.util
import sys
import warnings
from dataclasses import dataclass, fields
from functools import lru_cache
from pathlib import Path

from rugbot import native
from rugbot.params import DEVICES, NEURAL_MODELS, WEIGHTS, ModelParams, TrainParams


@dataclass(frozen=True)
class EngineConfig:
    """What a neural run's engine does (paper §2.4 plus the named options), every value resolved."""

    batch_size: int
    lr: float
    epochs: int
    precision: str                    # fp32 | bf16 (autocast) | bf16_master -- never auto
    device: str                       # cpu | cuda -- never auto
    weights: str                      # which weights the run keeps (rugbot.engine.averaging)
    swa_epochs: int
    ema_epochs: float
    dropout_masks: str | None = None  # Transformer only: torch | packed | fused
    attention: str | None = None      # Transformer only: sdpa | matmul | fused -- never auto
    lstm_kernel: str | None = None    # LSTM only: torch | fused -- never auto
    eval_batch_size: int = TrainParams.model_fields["eval_batch_size"].default   # not in the key

    def __post_init__(self):
        if self.weights not in WEIGHTS:
            raise ValueError(f"train.weights: {self.weights!r} is not one of {', '.join(WEIGHTS)}")
        unresolved = [f.name for f in fields(self) if getattr(self, f.name) == "auto"]
        if unresolved:
            raise ValueError(f"EngineConfig: {', '.join(unresolved)} is auto; rugbot.engine.config.resolve resolves it")

    def key(self) -> dict:
        """The values a run's result depends on (the run store hashes these): the options the model
        does not use and ``eval_batch_size`` are left out."""
        return {f.name: getattr(self, f.name) for f in fields(self)
                if f.name != "eval_batch_size" and getattr(self, f.name) is not None}

    @classmethod
    def from_key(cls, key: dict, eval_batch_size: int | None = None) -> "EngineConfig":
        """The config a stored run's key describes (``RunResult.spec["train"]``)."""
        extra = {} if eval_batch_size is None else {"eval_batch_size": eval_batch_size}
        return cls(**key, **extra)


def resolve(train: TrainParams, model: str, cuda_available: bool | None = None, models: ModelParams | None = None,
            width: int | None = None) -> EngineConfig | None:
    """``params.train`` as the engine of ``model`` runs it here; None for a model without one
    (logistic regression). ``models`` and ``width`` (``params.models``, ``params.windows.width``;
    the defaults when None) are the shapes an ``auto`` kernel is calibrated at."""
    if model not in NEURAL_MODELS:
        return None
    device = resolve_device(train.device, cuda_available)
    precision = resolve_precision(train.precision, device)
    masks = attention = lstm_kernel = None          # the options this model does not use stay None
    if device == "cuda":                            # PyTorch's own paths are the fast ones there
        precision = "fp32" if precision == "fp32" else "bf16"
        masks, attention, lstm_kernel = "torch", "sdpa", "torch"
    else:
        if precision != "fp32" and not cpu_has_bf16():
            _warn_once(f"train.precision={precision} on a CPU without avx512_bf16/AMX: bf16 is emulated and may be "
                       "slower than fp32")
        if model == "transformer":
            masks = _native_or(train.dropout_masks, "dropout_masks", "packed", "the same distribution, a different draw")
            attention = (_calibrated("attention", train, precision, models, width, masks) if train.attention == "auto"
                         else _native_or(train.attention, "attention", "matmul", "the same function, a different dropout draw"))
        if model == "lstm":
            lstm_kernel = (_calibrated("lstm_kernel", train, precision, models, width) if train.lstm_kernel == "auto"
                           else _native_or(train.lstm_kernel, "lstm_kernel", "torch", "the same function"))
    return EngineConfig(
        batch_size=train.batch_size, lr=train.lr, epochs=train.epochs, precision=precision, device=device,
        weights=train.weights, swa_epochs=train.swa_epochs, ema_epochs=train.ema_epochs,
        dropout_masks=masks if model == "transformer" else None,
        attention=attention if model == "transformer" else None,
        lstm_kernel=lstm_kernel if model == "lstm" else None,
        eval_batch_size=train.eval_batch_size)


def _calibrated(option: str, train: TrainParams, precision: str, models, width, masks: str | None = None) -> str:
    """The kernel ``option`` trains with here, from this machine's calibration (cached)."""
    from rugbot.engine import calibration
    return calibration.choose(option, precision, calibration.Shapes.of(train, models, width, masks))["chosen"]


def _native_or(value: str, name: str, fallback: str, same: str) -> str:
    """``value``, or ``fallback`` with one warning when it is ``fused`` and the C kernels cannot be built."""
    if value == "fused" and not native.available():
        _warn_once(f"train.{name}=fused: {native.why_unavailable()}; using {fallback} ({same})")
        return fallback
    return value


@lru_cache(maxsize=1)
def cpu_has_bf16() -> bool:
    """True when the CPU has native bf16 arithmetic (avx512_bf16 or AMX), where bf16 pays."""
    try:
        flags = open("/proc/cpuinfo").read()
    except OSError:
        return False
    return " avx512_bf16" in flags or " amx_bf16" in flags


def torch_sees_gpu() -> bool:
    """``torch.cuda.is_available()``, without importing torch where the installed build has no GPU
    backend (:func:`torch_gpu_build`): there it is False, and a kernel that only makes the specs of
    stored runs (notebook 08, the report) need not pay torch's import for it."""
    if "torch" not in sys.modules and not torch_gpu_build():
        return False
    import torch
    return torch.cuda.is_available()


@lru_cache(maxsize=1)
def torch_gpu_build() -> bool:
    """Whether the installed torch was built with CUDA or ROCm (:func:`gpu_build_in` of its
    ``torch/version.py``), found without importing torch; read once a process. Without either,
    ``torch.cuda.is_available()`` is False on every machine (a ``+cpu`` wheel, as the lock's)."""
    try:
        return gpu_build_in(Path(importlib.util.find_spec("torch").submodule_search_locations[0]) / "version.py")
    except (AttributeError, ImportError, IndexError, TypeError, ValueError):
        return True


def gpu_build_in(version_file: str | Path) -> bool:
    """Whether a torch ``version.py`` names a GPU backend: ``cuda`` or ``hip`` set to something
    other than None. True when the file cannot be read or does not set both, so torch itself is asked."""
    try:
        tree = ast.parse(Path(version_file).read_text())
    except (OSError, SyntaxError, ValueError):
        return True
    found = {}
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        for t in targets:
            if isinstance(t, ast.Name) and t.id in ("cuda", "hip") and node.value is not None:
                try:
                    found[t.id] = ast.literal_eval(node.value)
                except ValueError:
                    found[t.id] = "unknown"
    return set(found) != {"cuda", "hip"} or any(v is not None for v in found.values())


def resolve_device(device: str, cuda_available: bool | None = None) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU (:func:`torch_sees_gpu`), else ``cpu``; ``cuda``
    without one is refused."""
    if device not in DEVICES:
        raise ValueError(f"train.device: {device!r} is not one of {', '.join(DEVICES)}")
    have = torch_sees_gpu() if cuda_available is None else cuda_available
    if device == "cuda" and not have:
        raise ValueError("train.device: cuda, but torch sees no CUDA device (use auto or cpu)")
    return ("cuda" if have else "cpu") if device == "auto" else device


def resolve_precision(precision: str, device: str) -> str:
    """``auto`` -> CUDA bf16 autocast on a GPU, ``bf16_master`` on a CPU with native bf16, else
    ``fp32`` (where the CPU emulates bf16 it is slower than fp32: ``benchmarks/train_throughput.py``)."""
    if precision != "auto":
        return precision
    if device == "cuda":
        return "bf16"
    return "bf16_master" if cpu_has_bf16() else "fp32"


_WARNED: set[str] = set()


def _warn_once(msg: str) -> None:
    if msg not in _WARNED:
        _WARNED.add(msg)
        warnings.warn(msg, stacklevel=3)

"""The four kinematic model families of paper §2.4, one file each, one surface:
``fit(windows, y, val=None)`` / ``predict(windows)`` / ``predict_proba(windows)``.

``build(name, hyper, train, seed)`` makes a model from the registry keyed by
``rugbot.params.MODELS``; :func:`hyper_params` picks from ``Params`` exactly the values a model
depends on, and :func:`rugbot.engine.config.resolve` the training values a network depends on
(the run store hashes both, so a change reruns only the runs it touches).
"""
from __future__ import annotations

import importlib

from rugbot.engine.config import EngineConfig
from rugbot.params import MODELS, NEURAL_MODELS

#: each model: its module in this package, its class, and the arguments that make it that model.
#: The module is imported when a model is built, so reading stored runs does not import torch.
REGISTRY = {
    "logreg_frame": ("logreg", "LogRegClassifier", {"window": False}),
    "logreg_window": ("logreg", "LogRegClassifier", {"window": True}),
    "lstm": ("lstm", "LSTMClassifier", {}),
    "conv1d": ("conv1d", "Conv1DClassifier", {}),
    "transformer": ("transformer", "TransformerClassifier", {}),
}
assert tuple(REGISTRY) == MODELS

NEURAL = NEURAL_MODELS
_LABELS = {"logreg_frame": "LogReg (per-frame)", "logreg_window": "LogReg (window-{W})", "lstm": "LSTM",
           "conv1d": "Conv1D", "transformer": "Transformer"}


def label(name: str, width: int = 11) -> str:
    """The model's name in tables: ``LogReg (window-7)`` at W = 7 (the paper's W is 11)."""
    return _LABELS[name].format(W=width) if name in _LABELS else name


def hyper_params(name: str, params) -> dict:
    """The model's own hyper-parameters from ``params.models`` (JSON-friendly)."""
    m = params.models
    if name.startswith("logreg"):   # threads: absent unless set, so every other run keeps the key it had
        return m.logreg.model_dump(mode="json", exclude_none=True)
    if name == "lstm":
        return m.lstm.model_dump(mode="json")
    if name == "conv1d":
        return m.conv1d.model_dump(mode="json")
    if name == "transformer":
        return {**m.transformer.model_dump(mode="json"), "width": params.windows.width,
                "center_token_only": params.train.center_token_only}
    raise KeyError(f"unknown model {name!r} (allowed: {', '.join(MODELS)})")


def build(name: str, hyper: dict, train: EngineConfig | None = None, seed: int = 0, progress: bool = True):
    """The model ``name`` with its hyper-parameters and, for a network, its resolved engine config."""
    if name not in REGISTRY:
        raise KeyError(f"unknown model {name!r} (allowed: {', '.join(MODELS)})")
    module, cls, fixed = REGISTRY[name]
    kw = {}
    if name in NEURAL:
        if train is None:
            raise ValueError(f"{name}: a network needs its engine config (rugbot.engine.config.resolve)")
        kw["train"] = train
    model = getattr(importlib.import_module(f"rugbot.models.{module}"), cls)
    return model(**fixed, **dict(hyper), **kw, seed=seed, progress=progress)

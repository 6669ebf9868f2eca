"""The four kinematic model families of paper §2.4, one file each, one surface:
``fit(windows, y, val=None)`` / ``predict(windows)`` / ``predict_proba(windows)``.

``build(name, hyper, train, seed)`` makes a model from the registry keyed by
``rugbot.params.MODELS``; :func:`hyper_params` picks from ``Params`` exactly the values a model
depends on (the run store hashes those, so a change reruns only the runs it touches).
"""
from __future__ import annotations

from rugbot.models.conv1d import Conv1DClassifier, Conv1DNet
from rugbot.models.logreg import LogRegClassifier
from rugbot.models.lstm import LSTMClassifier, LSTMNet
from rugbot.models.transformer import TransformerClassifier, TransformerNet
from rugbot.params import MODELS, TrainParams
from rugbot.train import TrainConfig, engine_options, resolve_device

REGISTRY = {
    "logreg_frame": lambda h, **kw: LogRegClassifier(window=False, **h, **kw),
    "logreg_window": lambda h, **kw: LogRegClassifier(window=True, **h, **kw),
    "lstm": lambda h, **kw: LSTMClassifier(**h, **kw),
    "conv1d": lambda h, **kw: Conv1DClassifier(**h, **kw),
    "transformer": lambda h, **kw: TransformerClassifier(**h, **kw),
}
assert tuple(REGISTRY) == MODELS

NEURAL = ("lstm", "conv1d", "transformer")
_LABELS = {"logreg_frame": "LogReg (per-frame)", "logreg_window": "LogReg (window-{W})", "lstm": "LSTM",
           "conv1d": "Conv1D", "transformer": "Transformer"}


def label(name: str, width: int = 11) -> str:
    """The model's name in tables: ``LogReg (window-7)`` at W = 7 (the paper's W is 11)."""
    return _LABELS[name].format(W=width) if name in _LABELS else name


def hyper_params(name: str, params) -> dict:
    """The model's own hyper-parameters from ``params.models`` (JSON-friendly)."""
    m = params.models
    if name.startswith("logreg"):
        return m.logreg.model_dump(mode="json")
    if name == "lstm":
        return m.lstm.model_dump(mode="json")
    if name == "conv1d":
        return m.conv1d.model_dump(mode="json")
    if name == "transformer":
        return {**m.transformer.model_dump(mode="json"), "width": params.windows.width,
                "center_token_only": params.train.center_token_only}
    raise KeyError(f"unknown model {name!r} (allowed: {', '.join(MODELS)})")


def train_params(name: str, params) -> dict:
    """The training values a model depends on (none for logistic regression)."""
    if name not in NEURAL:
        return {}
    t = params.train
    # the options this run really uses on the device it will run on (so a CUDA result never
    # stands in for a CPU one, and an option with no effect on this model does not split the store)
    opts = engine_options(t.precision, t.dropout_masks, t.attention, resolve_device(t.device), t.lstm_kernel)
    out = {"batch_size": t.batch_size, "lr": t.lr, "epochs": t.epochs, "precision": opts["precision"],
           "device": opts["device"],
           # every neural run records what each weights option would give (rugbot/train.py: Candidates)
           "weights": t.weights, "swa_epochs": t.swa_epochs, "ema_epochs": t.ema_epochs}
    if name == "transformer":
        out |= {"dropout_masks": opts["dropout_masks"], "attention": opts["attention"]}
    if name == "lstm":
        out |= {"lstm_kernel": opts["lstm_kernel"]}
    return out


def build(name: str, hyper: dict, train: dict | None = None, seed: int = 0, progress: bool = True,
          threads: int | None = None, eval_batch_size: int = TrainParams().eval_batch_size):
    if name not in REGISTRY:
        raise KeyError(f"unknown model {name!r} (allowed: {', '.join(MODELS)})")
    if name in NEURAL:
        cfg = TrainConfig(**(train or {}), threads=threads, eval_batch_size=eval_batch_size)
        return REGISTRY[name](dict(hyper), train=cfg, seed=seed, progress=progress)
    return REGISTRY[name](dict(hyper), seed=seed, progress=progress)

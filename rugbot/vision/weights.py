"""Local model weights: find them, check they are the model expected, fingerprint them, load offline.

No model hub is reachable at run time. Every loader here is given a local directory (a params
key), passes ``local_files_only=True`` and sets ``HF_HUB_OFFLINE=1``, and fails with one line:

* :class:`WeightsMissing` -- the directory is absent: the caller marks its rows "not run".
* :class:`WeightsError` -- the directory exists but holds the wrong model or a broken file.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path

from rugbot.errors import RugbotError

WEIGHT_FILES = ("model.safetensors", "pytorch_model.bin")


class WeightsMissing(FileNotFoundError):
    """The weights directory is absent (``str()`` is one line)."""


class WeightsError(RugbotError, ValueError):
    """The weights directory holds the wrong model or a broken file (``str()`` is one line)."""


def read_config(model_dir: Path, expected: str, model_types: tuple[str, ...]) -> dict:
    """``config.json`` of ``model_dir``, checked to be one of ``model_types``; one-line errors otherwise."""
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        err = WeightsMissing(f"{model_dir}: weights not present (expected {expected})")
        err.model_dir = model_dir
        raise err
    cfg_path = model_dir / "config.json"
    if not cfg_path.is_file():
        raise WeightsError(f"{model_dir}: no config.json; expected {expected}")
    try:
        cfg = json.loads(cfg_path.read_text())
    except (OSError, ValueError) as e:
        raise WeightsError(f"{model_dir}: config.json is not valid JSON ({e}); expected {expected}") from None
    mt = cfg.get("model_type") if isinstance(cfg, dict) else None
    if mt not in model_types:
        raise WeightsError(f"{model_dir}: holds model_type {mt!r}, expected {expected} (model_type {' or '.join(map(repr, model_types))})")
    if not any((model_dir / f).is_file() or (model_dir / (f + ".index.json")).is_file() for f in WEIGHT_FILES):
        raise WeightsError(f"{model_dir}: no weights file ({' or '.join(WEIGHT_FILES)}); expected {expected}")
    return cfg


# The hub repositories of the two checkpoints, for finding them in the Hugging Face cache.
HUB_REPOS = {"siglip": "google/siglip-base-patch16-224", "smolvlm": "HuggingFaceTB/SmolVLM2-256M-Video-Instruct"}


def locate(model_dir: Path, repo_id: str | None = None) -> Path:
    """``model_dir`` when it exists; else the newest snapshot of ``repo_id`` in the user's Hugging
    Face cache (``HF_HUB_CACHE`` / ``HF_HOME`` / ``~/.cache/huggingface``), found offline by
    ``huggingface_hub``; else ``model_dir`` (the caller then reports it missing)."""
    model_dir = Path(model_dir)
    if model_dir.is_dir() or repo_id is None:
        return model_dir
    try:
        from huggingface_hub import snapshot_download
        snap = Path(snapshot_download(repo_id, local_files_only=True))
    except Exception:  # not cached, or no hub library: the configured directory stays the answer
        return model_dir
    return snap if snap.is_dir() else model_dir


def fingerprint(model_dir: Path) -> str:
    """Content key of a weights directory: its JSON files' bytes, and each weights file's size plus
    the SHA-256 of its first and last MiB (cheap for an 800 MB file, changes with any re-download)."""
    model_dir = Path(model_dir)
    h = hashlib.sha256()
    for p in sorted(model_dir.iterdir()):
        if not p.is_file():
            continue
        if p.suffix in (".json", ".jinja", ".txt", ".model"):
            h.update(p.name.encode() + b"\0" + p.read_bytes())
        elif p.suffix in (".safetensors", ".bin"):
            size = p.stat().st_size
            h.update(f"{p.name}\0{size}".encode())
            with open(p, "rb") as f:
                h.update(f.read(1 << 20))
                f.seek(max(0, size - (1 << 20)))
                h.update(f.read(1 << 20))
    return h.hexdigest()[:16]


@contextlib.contextmanager
def offline():
    """Hub offline mode and quiet loading (no progress bars or load reports from transformers)."""
    import transformers

    old = {k: os.environ.get(k) for k in ("HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE")}
    os.environ["HF_HUB_OFFLINE"] = os.environ["TRANSFORMERS_OFFLINE"] = "1"
    verbosity = transformers.logging.get_verbosity()
    transformers.logging.set_verbosity_error()
    transformers.logging.disable_progress_bar()
    try:
        yield
    finally:
        transformers.logging.set_verbosity(verbosity)
        transformers.logging.enable_progress_bar()
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def broken(model_dir: Path, what: str, expected: str, err: Exception) -> WeightsError:
    msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return WeightsError(f"{model_dir}: {what} failed to load ({type(err).__name__}: {msg[:200]}); expected {expected}")

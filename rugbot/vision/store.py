"""Per-frame feature arrays (SigLIP embeddings, HOG descriptors) cached in the run store.

One entry per (encoder, encoder key, frame identities): ``<cache>/embeddings/<name>-<hash>.npz``
holding ``X`` (n, D) float32, ``ok`` (n,) bool (False = the frame failed to decode; its row is
zeros) and the decode report. Written atomically; a second call with the same inputs loads the
file and never builds or runs the encoder.
"""
from __future__ import annotations

import json
from pathlib import Path
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd

from rugbot.cache import atomic_path, cache_dir, check_sealed, data_stage, quarantine, seal
from rugbot.params import stable_hash
from rugbot.vision.frames import DecodeReport, frame_identities, iter_frames


@dataclass
class Features:
    X: np.ndarray          # (n, D) float32, rows in the order of the frames asked for
    ok: np.ndarray         # (n,) bool: decoded and encoded
    report: DecodeReport
    cached: bool           # loaded from the store (the encoder did not run)
    path: str


def cached_features(name: str, key, frames: pd.DataFrame, make_encoder: Callable[[], Callable],
                    batch_size: int = 32, progress: bool = True, desc: str | None = None) -> Features:
    """Features of every row of ``frames`` (needs ``episode, frame, video``).

    ``make_encoder()`` is called only on a cache miss and returns ``encode(list of RGB images) ->
    (b, D) array``; ``key`` is what the encoder's output depends on (e.g. a weights fingerprint).
    """
    h = stable_hash({"name": name, "key": key, "frames": frame_identities(frames)})
    path = cache_dir("embeddings") / f"{name}-{h}.npz"
    with data_stage("vision embeddings") as stage:
        if check_sealed(path, f"{name} embeddings cache"):
            try:
                with np.load(path, allow_pickle=False) as z:
                    rep = json.loads(str(z["report"]))
                    return Features(z["X"], z["ok"], DecodeReport(rep["requested"], rep["skipped"]), True, str(path))
            except Exception as e:  # sealed yet unreadable: a writer bug; recompute rather than fail every run
                quarantine(path, f"{name} embeddings cache", f"unreadable ({type(e).__name__})")
        stage["generated"] = True
        return _encode_all(frames, make_encoder, path, name, batch_size, progress, desc)


def _encode_all(frames: pd.DataFrame, make_encoder: Callable[[], Callable], path: Path, name: str,
                batch_size: int, progress: bool, desc: str | None) -> Features:
    """Run the encoder over every frame and cache the result at ``path``."""
    from rugbot.progress import bar as tqdm

    encode = make_encoder()
    n = len(frames)
    ok = np.zeros(n, bool)
    out: np.ndarray | None = None
    report = DecodeReport()
    pos_buf, img_buf = [], []

    def flush():
        nonlocal out
        if not img_buf:
            return
        f = np.asarray(encode(img_buf), dtype=np.float32)
        if out is None:
            out = np.zeros((n, f.shape[1]), np.float32)
        out[pos_buf] = f
        ok[pos_buf] = True
        pos_buf.clear()
        img_buf.clear()

    bar = tqdm(total=n, desc=desc or name, disable=not progress, unit="frame")
    for pos, img in iter_frames(frames, report):
        pos_buf.append(pos)
        img_buf.append(img)
        if len(img_buf) >= batch_size:
            bar.update(len(img_buf))
            flush()
    bar.update(len(img_buf))
    flush()
    bar.update(n - bar.n)
    bar.close()
    if out is None:
        out = np.zeros((n, 0), np.float32)
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez(fh, X=out, ok=ok, report=json.dumps({"requested": report.requested, "skipped": report.skipped}))
    seal(path)
    return Features(out, ok, report, False, str(path))

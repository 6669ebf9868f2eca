"""Labelled RGB frames of the real (or surrogate) clips for the vision baselines (paper §2.5).

Sampling is deterministic and documented:

* The pool is the real-domain rows of the frame table (``domain == "real"``) of clips that are
  not excluded, sorted by (clip, frame).
* ``probe`` frames: ``n_probe`` rows evenly strided over the train+val pool
  (row ``floor(i * N / n)`` for ``i = 0..n-1``), i.e. every ~N/n-th frame of every clip.
* ``fusion`` frames: the probe frames plus ``n_fusion - n_probe`` more, evenly strided over the
  rows the probe sample left out (or, when ``n_fusion < n_probe``, an evenly strided subset of
  the probe frames) -- nested, so both heads share one set of SigLIP embeddings.
* ``test`` frames (optional): the test clips strided at the larger of the two rates.
* ``smoke`` frames (SmolVLM): ``n_smoke`` rows evenly strided over one split's clips.

Decoding reads each clip's video sequentially with OpenCV (seeking is unreliable for some
codecs) and converts BGR to RGB. A frame that fails to decode (unreadable file, frame past the
end of the video) is skipped and counted in a :class:`DecodeReport`; the other frames go on.
"""
from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.errors import RugbotError
from rugbot.cache import file_sha256
from rugbot.features import FEATURE_NAMES

ID_COLUMNS = ("episode", "frame")


class FramesError(RugbotError, ValueError):
    """Bad input to frame sampling; ``str()`` is one line naming what is wrong."""


# ----------------------------------------------------------------------------------- clips -> videos
_CLIP_KEYS = ("clip", "name", "episode", "id")
_VIDEO_KEYS = ("video", "video_path", "path")


def _get(obj, keys):
    for k in keys:
        if isinstance(obj, Mapping) and k in obj:
            return obj[k]
        if not isinstance(obj, Mapping) and hasattr(obj, k):
            return getattr(obj, k)
    return None


def video_table(clips) -> pd.DataFrame:
    """Normalise ``clips`` to a DataFrame with columns ``episode, video, excluded``.

    Accepts what :func:`rugbot.recordings.clips` returns -- a DataFrame, or a list of records
    (dicts, dataclasses, named tuples) with a clip name (``clip``/``name``/``episode``), a video
    path (``video``/``video_path``/``path``) and optionally ``excluded`` -- or a plain mapping
    ``{clip: video_path}``.
    """
    if isinstance(clips, pd.DataFrame):
        records = clips.to_dict("records")
    elif isinstance(clips, Mapping):
        records = [{"episode": k, "video": v} for k, v in clips.items()]
    else:
        records = list(clips)
    rows = []
    for i, r in enumerate(records):
        name, video = _get(r, _CLIP_KEYS), _get(r, _VIDEO_KEYS)
        if name is None or video is None:
            raise FramesError(f"clips[{i}]: needs a clip name ({'/'.join(_CLIP_KEYS)}) and a video path "
                              f"({'/'.join(_VIDEO_KEYS)}); got {r!r:.120}")
        excluded = _get(r, ("excluded",))
        rows.append({"episode": str(name), "video": str(video), "excluded": bool(excluded) if excluded is not None else False})
    return pd.DataFrame(rows, columns=["episode", "video", "excluded"])


# ----------------------------------------------------------------------------------- sampling
def strided(n_pool: int, n: int) -> np.ndarray:
    """``n`` positions evenly strided over ``range(n_pool)`` (all of them when n >= n_pool)."""
    if n >= n_pool:
        return np.arange(n_pool)
    if n <= 0:
        return np.zeros(0, np.int64)
    return np.floor(np.arange(n) * (n_pool / n)).astype(np.int64)


def _nested(n_pool: int, n_base: int, n_more: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions of a base sample and of a larger (or smaller) sample that contains (or is in) it."""
    base = strided(n_pool, n_base)
    if n_more >= len(base):
        rest = np.setdiff1d(np.arange(n_pool), base)
        extra = rest[strided(len(rest), n_more - len(base))]
        return base, np.sort(np.concatenate([base, extra]))
    return base, base[strided(len(base), n_more)]


def real_pool(frame_table: pd.DataFrame, clips=None) -> pd.DataFrame:
    """Real-domain rows of clips that have a video and are not excluded, sorted by (clip, frame), with a ``video`` column."""
    missing = [c for c in ("domain", "episode", "frame", "split", "label") if c not in frame_table.columns]
    if missing:
        raise FramesError(f"frame table: missing column(s) {missing}")
    df = frame_table[frame_table["domain"] == "real"].copy()
    df["episode"] = df["episode"].astype(str)
    if clips is not None:
        vt = video_table(clips)
        keep = vt[~vt["excluded"]]
        df = df.merge(keep[["episode", "video"]], on="episode", how="inner")
    elif "video" not in df.columns:
        raise FramesError("frame table has no 'video' column and no clips were given to find the videos")
    return df.sort_values(["episode", "frame"], kind="stable").reset_index(drop=True)


def sample_frames(frame_table: pd.DataFrame, clips, n_probe: int, n_fusion: int, eval_test: bool = True) -> pd.DataFrame:
    """The labelled frames of the probe and fusion rows (see the module docstring for how).

    Returns the pool rows chosen, with the frame-table columns, ``video`` and two booleans
    ``probe`` and ``fusion`` (test rows are in both when ``eval_test``).
    """
    pool = real_pool(frame_table, clips)
    tv = pool[pool["split"].isin(("train", "val"))].reset_index(drop=True)
    if len(tv) == 0:
        raise FramesError("frame table: no real train/val frames to sample vision frames from")
    p_pos, f_pos = _nested(len(tv), n_probe, n_fusion)
    keep = np.zeros(len(tv), bool)
    keep[p_pos] = keep[f_pos] = True
    out = tv[keep].copy()
    out["probe"] = np.isin(np.flatnonzero(keep), p_pos)
    out["fusion"] = np.isin(np.flatnonzero(keep), f_pos)
    parts = [out]
    if eval_test:
        te = pool[pool["split"] == "test"].reset_index(drop=True)
        rate = max(len(p_pos), len(f_pos)) / len(tv)
        t = te.iloc[strided(len(te), int(round(len(te) * rate)))].copy()
        t["probe"] = t["fusion"] = True
        parts.append(t)
    return pd.concat(parts, ignore_index=True)


def smoke_frames(frame_table: pd.DataFrame, clips, n: int, split: str = "val") -> pd.DataFrame:
    """``n`` frames evenly strided over the real clips of one split (SmolVLM smoke test)."""
    pool = real_pool(frame_table, clips)
    sp = pool[pool["split"] == split].reset_index(drop=True)
    if len(sp) == 0:
        raise FramesError(f"frame table: no real '{split}' frames for the SmolVLM smoke test")
    return sp.iloc[strided(len(sp), n)].reset_index(drop=True)


def kinematics(frames: pd.DataFrame) -> np.ndarray:
    """The 13 kinematic features of each sampled frame, (n, 13) float32."""
    return frames[list(FEATURE_NAMES)].to_numpy(np.float32)


# ----------------------------------------------------------------------------------- decoding
@dataclass
class DecodeReport:
    """Frames that were asked for and could not be decoded: ``skipped`` lists ``clip:frame (why)``."""

    requested: int = 0
    skipped: list[str] = field(default_factory=list)

    @property
    def decoded(self) -> int:
        return self.requested - len(self.skipped)

    def line(self) -> str:
        s = f"{self.decoded}/{self.requested} frames decoded"
        if self.skipped:
            more = f" (+{len(self.skipped) - 5} more)" if len(self.skipped) > 5 else ""
            s += f"; {len(self.skipped)} skipped: " + ", ".join(self.skipped[:5]) + more
        return s


def read_video_frames(video: str | Path, wanted) -> tuple[dict[int, np.ndarray], dict[int, str]]:
    """Decode the ``wanted`` frame indices of one video: ``({frame: RGB uint8 (H, W, 3)}, {frame: why it failed})``."""
    import cv2

    wanted = sorted({int(w) for w in wanted})
    got, failed = {}, {}
    if not wanted:
        return got, failed
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        why = "no such video file" if not Path(video).exists() else "video cannot be opened"
        return got, {w: why for w in wanted}
    try:
        want, i, last = set(wanted), 0, wanted[-1]
        while i <= last:
            if not cap.grab():
                break
            if i in want:
                ok, bgr = cap.retrieve()
                if ok and bgr is not None and bgr.ndim == 3:
                    got[i] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                else:
                    failed[i] = "frame does not decode"
            i += 1
        for w in wanted:
            if w not in got and w not in failed:
                failed[w] = f"past the end of the video ({i} frames)"
    finally:
        cap.release()
    return got, failed


def iter_frames(frames: pd.DataFrame, report: DecodeReport | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Yield ``(row position in frames, RGB image)`` clip by clip; failures go into ``report``.

    A row's image is frame ``frame`` of its ``video``, or frame ``video_frame`` where that column
    exists (a rendered sim episode's mp4 holds every k-th frame: :mod:`rugbot.sim.video`)."""
    report = report if report is not None else DecodeReport()
    col = "video_frame" if "video_frame" in frames.columns else "frame"
    for video, grp in frames.groupby("video", sort=False):
        got, failed = read_video_frames(video, grp[col].to_numpy())
        for pos, ep, fr, vf in zip(np.flatnonzero(frames["video"].to_numpy() == video), grp["episode"], grp["frame"], grp[col]):
            report.requested += 1
            if int(vf) in got:
                yield int(pos), got[int(vf)]
            else:
                report.skipped.append(f"{ep}:{int(fr)} ({failed.get(int(vf), 'not decoded')})")


_DIGESTS: dict[tuple, str] = {}


def file_digest(path: str | Path) -> str:
    """SHA-256 of a file's bytes (memoised on path, size and mtime); "missing" when absent."""
    p = Path(path)
    try:
        st = p.stat()
    except OSError:
        return "missing"
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _DIGESTS:
        _DIGESTS[key] = file_sha256(p, 16)
    return _DIGESTS[key]


def frame_identities(frames: pd.DataFrame) -> list[list]:
    """What a cached per-frame result depends on: clip, frame index and the video file's content."""
    digests = {v: file_digest(v) for v in frames["video"].unique()}
    vf = frames["video_frame"] if "video_frame" in frames.columns else None
    ids = [[str(e), int(f), digests[v]] for e, f, v in zip(frames["episode"], frames["frame"], frames["video"])]
    if vf is not None:
        for row, i in zip(ids, vf):
            row.append(int(i))
    return ids


def resolve(path: str | os.PathLike) -> Path:
    """A params path: absolute as given, else relative to the repository root."""
    from rugbot.params import REPO_ROOT

    p = Path(path).expanduser()
    return p if p.is_absolute() else REPO_ROOT / p

"""See a model at work, and label your own clips faster: a stored model's predictions drawn on a
clip (``rugbot annotate``) and its FSM-decoded boundaries as pre-labels (``rugbot prelabel``).

* :func:`find_run` -- a stored run by its label (``conv1d/mixed/full/seed0``) or key; by default
  the paper grid's mixed model with the best *validation* macro-F1 (never chosen on test);
* :func:`predict_clip` -- track one video (:mod:`rugbot.tracking`), build its 13 features as the
  recordings pipeline does, and run the model: raw per-frame classes, the causal FSM filter
  (what a robot would see live: frame t reads frames 0..t) and the offline FSM Viterbi path
  (:class:`rugbot.decoding.FsmDecoder`, fitted on the real training clips' labels);
* :func:`annotated_frame` -- one frame with the hook tip, its trail, the predicted and true
  sub-action, and a timeline strip under it (rows: true, model, FSM) with a cursor;
  :func:`write_video` writes every frame as an mp4 (OpenCV), :func:`filmstrip` a PNG of a few;
* :func:`prelabel` -- ``<clip>.labels.csv`` from the Viterbi path for every video of a folder
  (``<clip>.prelabels.csv`` where a labels file exists: a person's labels are never overwritten),
  with a review file that the labelling tool reads (:mod:`rugbot.labelling`);
* :func:`saving` -- on clips with ground truth, how many pre-label boundaries land within a
  tolerance of a true one, and how many a person would still place or move.

The class colours are :data:`rugbot.taxonomy.COLOURS_BGR`, the ones of Figures 3 and 6.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from rugbot.errors import RugbotError
from rugbot.params import Params
from rugbot.taxonomy import COLOURS_BGR, NAMES

STRIP_ROW, STRIP_GAP, STRIP_LEFT = 12, 3, 64      # timeline strip: row height, gap, label column (pixels)
TRAIL = 20                                        # frames of the tip's trail


class AnnotateError(RugbotError, ValueError):
    """Something ``annotate`` / ``prelabel`` cannot use; ``str()`` names the file or run."""


# --------------------------------------------------------------------------------------------- runs
def find_run(params: Params, frame_table: pd.DataFrame, name: str | None = None):
    """The stored run ``name`` -- a label ``model/regime/ablation/seedN`` of the paper grid at
    ``params``, or a run key (or its first 8+ characters) -- or, when None, the mixed model of
    Table 2 with the best validation macro-F1. AnnotateError naming the run if it is not stored."""
    from rugbot import grid, runs

    if name is None:
        stored = [r for s in grid.section_specs(params, frame_table, "table2").values() if (r := runs.load(s)) is not None]
        if not stored:
            raise AnnotateError(f"no mixed model of profile {params.profile} is in the run store: run its section 04 "
                                "first, or name a run with --model")
        return max(stored, key=lambda r: r.val_macro_f1)
    if "/" in name:
        specs = {s.label(): s for s in grid.all_specs(params, frame_table)}
        if name not in specs:
            raise AnnotateError(f"--model {name}: not a run of profile {params.profile}'s grid "
                                f"(e.g. {', '.join(list(specs)[:3])})")
        r = runs.load(specs[name])
        if r is None:
            raise AnnotateError(f"--model {name}: not in the run store (train it: its section of the paper)")
        return r
    if not re.fullmatch(r"[0-9a-f]{8,16}", name):
        raise AnnotateError(f"--model {name}: neither a run label (model/regime/ablation/seedN) nor a run key (hex)")
    hits = sorted(runs.store_path("x").parent.glob(f"{name}*.npz"))
    if len(hits) != 1:
        raise AnnotateError(f"--model {name}: {'no' if not hits else len(hits)} stored run(s) with that key")
    r = runs.load_key(hits[0].stem)
    if r is None:
        raise AnnotateError(f"--model {name}: the stored run is unreadable (moved aside; see the log)")
    return r


def run_label(r) -> str:
    s = r.spec
    return f"{s['model']}/{s['regime']}/{s['ablation']}/seed{s['seed']}"


# --------------------------------------------------------------------------------------- predicting
@dataclass
class ClipPrediction:
    """One clip's track and the model's classes: raw argmax, causal FSM filter, offline Viterbi."""

    clip: str
    track: pd.DataFrame          # rugbot.tracking.TRACK_COLUMNS, one row a frame
    proba: np.ndarray            # (n, 7)
    raw: np.ndarray              # (n,)
    causal: np.ndarray           # (n,) FSM filter: frame t from frames 0..t
    viterbi: np.ndarray          # (n,) FSM Viterbi (offline)
    model: str                   # the run's label

    @property
    def n(self) -> int:
        return len(self.raw)


def clip_features(track: pd.DataFrame, params: Params) -> np.ndarray:
    """The 13 features of a tracked clip, exactly as the recordings pipeline builds them."""
    from rugbot.recordings.features import features_from_track, features_with_orientation
    from rugbot.warp import Warp

    f = features_with_orientation if params.tracking.orientation_from_aruco else features_from_track
    return f(track, Warp(params.warp))


def predict_clip(video: str | Path, calib: str | Path, run, params: Params, decoder, on_start=None) -> ClipPrediction:
    """Track ``video`` with ``calib`` and run stored ``run`` on it (:func:`predict_track`)."""
    from rugbot.tracking import track_video

    track = track_video(video, calib, tracking_params=params.tracking, on_start=on_start)
    return predict_track(track, Path(video).stem, run, params, decoder)


def predict_track(track: pd.DataFrame, clip: str, run, params: Params, decoder) -> ClipPrediction:
    """Run stored ``run`` on a tracked clip (windows of its width, its ablation): raw, causal FSM, Viterbi."""
    from rugbot.features import FEATURE_NAMES, ablation_mask
    from rugbot.windows import from_frame_table

    table = pd.DataFrame(clip_features(track, params), columns=list(FEATURE_NAMES))
    table.insert(0, "frame", np.arange(len(table)))
    table.insert(0, "episode", clip)
    table.insert(0, "domain", "real")
    w = from_frame_table(table, max(run.spec["width"], 1), ablation_mask(run.spec["ablation"]), clip)
    proba = run.model(params.train.eval_batch_size).predict_proba(w).astype(np.float64)
    return ClipPrediction(clip, track, proba, proba.argmax(1), decoder.filter(proba), decoder.decode(proba), run_label(run))


def saving_table(rows: list[tuple[str, np.ndarray, np.ndarray]], tolerance: int = 2) -> pd.DataFrame:
    """:func:`saving` per clip (clip, true labels, pre-labels) and over all clips (the last row)."""
    t = pd.DataFrame([{"clip": c, **saving(y, q, tolerance)} for c, y, q in rows])
    total = t.drop(columns="clip").sum()
    return pd.concat([t, pd.DataFrame([{"clip": "all", **total.to_dict()}])], ignore_index=True)


def truth_of(labels: str | Path, n_frames: int, clip: str) -> np.ndarray:
    """Per-frame true labels from a boundary file (one line naming the file and row if it does not fit the clip)."""
    from rugbot.recordings.labels import frame_labels, read_boundaries

    return frame_labels(read_boundaries(labels, n_frames=n_frames, clip=clip))


# ---------------------------------------------------------------------------------------- drawing
def _frame_of_column(width: int, n: int) -> np.ndarray:
    """The frame each column of the strip's timeline shows (the frame under the column's centre)."""
    span = max(width - STRIP_LEFT - 4, 1)
    return np.minimum(((np.arange(span) + 0.5) * n / span).astype(int), n - 1)


def strip(width: int, n: int, rows: list[tuple[str, np.ndarray]], cursor: int | None = None) -> np.ndarray:
    """The timeline strip (BGR): one row a label sequence, coloured by class, its name at the left; a
    white cursor tick above and below the rows at frame ``cursor`` (the rows keep their colour there).
    Each column shows the frame under its centre, so a clip longer than the strip is wide skips frames."""
    h = STRIP_GAP + len(rows) * (STRIP_ROW + STRIP_GAP) + STRIP_GAP
    img = np.full((h, width, 3), 30, np.uint8)
    frames = _frame_of_column(width, n)
    colours = np.array(COLOURS_BGR, np.uint8)
    for i, (name, labels) in enumerate(rows):
        y0 = 2 * STRIP_GAP + i * (STRIP_ROW + STRIP_GAP)
        cv2.putText(img, name, (4, y0 + STRIP_ROW - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.36, (230, 230, 230), 1, cv2.LINE_AA)
        img[y0:y0 + STRIP_ROW, STRIP_LEFT:STRIP_LEFT + len(frames)] = colours[np.asarray(labels, dtype=int)[frames]][None]
    if cursor is not None:
        x = cursor_x(width, n, cursor)
        img[:STRIP_GAP + 2, max(0, x - 1):x + 2] = 255
        img[h - STRIP_GAP:, max(0, x - 1):x + 2] = 255
    return img


def cursor_x(width: int, n: int, k: int) -> int:
    """The strip column of frame ``k``: the first column showing it (or the nearest frame shown)."""
    return STRIP_LEFT + int(np.argmin(np.abs(_frame_of_column(width, n) - int(k))))


def _rows(pred: ClipPrediction, truth: np.ndarray | None) -> list[tuple[str, np.ndarray]]:
    return ([("true", truth)] if truth is not None else []) + [("model", pred.raw), ("FSM", pred.causal)]


def _label(img, x, y, text, colour) -> None:
    cv2.rectangle(img, (x, y - 11), (x + 11, y), colour, -1)
    cv2.putText(img, text, (x + 16, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)


def annotated_frame(frame: np.ndarray, k: int, pred: ClipPrediction, truth: np.ndarray | None = None,
                    scale: float = 1.0, with_strip: bool = True) -> np.ndarray:
    """Frame ``k`` of the clip (BGR) with the tracked tip and its trail, the model's class raw and
    FSM-filtered (causal), the true class if given, and the timeline strip with the cursor at k.
    ``scale``: the frame was resized by it (the track's pixels are the video's); the text keeps its size."""
    img = frame.copy()
    tr = pred.track
    uv = tr[["tip_u", "tip_v"]].to_numpy(dtype=float)[max(0, k - TRAIL + 1):k + 1] * scale
    pts = [(int(round(u)), int(round(v))) for u, v in uv if np.isfinite(u) and np.isfinite(v)]
    for a, b in zip(pts[:-1], pts[1:]):
        cv2.line(img, a, b, (255, 255, 255), 1, cv2.LINE_AA)
    if np.isfinite(uv[-1]).all():
        cv2.circle(img, pts[-1], 6, COLOURS_BGR[int(pred.raw[k])], 2, cv2.LINE_AA)
    box_h = 64 if truth is not None else 46
    cv2.rectangle(img, (0, 0), (min(img.shape[1], 300), box_h), (0, 0, 0), -1)
    cv2.putText(img, f"frame {k}/{pred.n - 1}  {pred.model}", (6, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (200, 200, 200), 1,
                cv2.LINE_AA)
    _label(img, 6, 32, f"model {NAMES[int(pred.raw[k])]}   FSM {NAMES[int(pred.causal[k])]}", COLOURS_BGR[int(pred.raw[k])])
    if truth is not None:
        _label(img, 6, 52, f"true  {NAMES[int(truth[k])]}", COLOURS_BGR[int(truth[k])])
    return np.vstack([img, strip(img.shape[1], pred.n, _rows(pred, truth), k)]) if with_strip else img


def _frames(video: str | Path):
    from rugbot.tracking import read_frames
    return read_frames(video)


def write_video(video: str | Path, out: str | Path, pred: ClipPrediction, truth: np.ndarray | None = None,
                fps: float | None = None, progress: bool = False) -> Path:
    """Every frame of ``video`` annotated (:func:`annotated_frame`) into ``out`` (mp4v, written atomically)."""
    from rugbot.cache import atomic_path
    from rugbot.progress import bar
    from rugbot.tracking.tracker import video_info

    out = Path(out)
    n, w, h, vfps = video_info(video)
    writer = None
    with atomic_path(out) as tmp:
        name = str(tmp) + ".mp4"
        try:
            for k, frame in enumerate(bar(_frames(video), total=pred.n, desc=f"annotate {out.name}", unit="frame",
                                          disable=not progress)):
                if k >= pred.n:
                    break
                img = annotated_frame(frame, k, pred, truth)
                if writer is None:
                    writer = cv2.VideoWriter(name, cv2.VideoWriter_fourcc(*"mp4v"), float(fps or vfps or 20),
                                             (img.shape[1], img.shape[0]))
                    if not writer.isOpened():
                        raise AnnotateError(f"{out}: cv2.VideoWriter could not open an mp4v writer")
                writer.write(img)
        finally:
            if writer is not None:
                writer.release()
        Path(name).replace(tmp)
    return out


def filmstrip(video: str | Path, pred: ClipPrediction, truth: np.ndarray | None = None, n_frames: int = 8,
              per_row: int = 4, width: int = 320) -> np.ndarray:
    """``n_frames`` evenly spaced annotated frames (without their own strip) in a grid, and the
    clip's whole timeline strip under them with a tick at each frame shown (BGR)."""
    picks = np.linspace(0, pred.n - 1, n_frames + 2).round().astype(int)[1:-1]
    tiles = {}
    for k, frame in enumerate(_frames(video)):
        if k in picks:
            f = width / frame.shape[1]
            small = cv2.resize(frame, (width, int(round(frame.shape[0] * f))), interpolation=cv2.INTER_AREA)
            tiles[k] = annotated_frame(small, k, pred, truth, scale=f, with_strip=False)
        if k >= picks[-1]:
            break
    blank = np.zeros_like(next(iter(tiles.values())))
    rows = [np.hstack([tiles.get(k, blank) for k in picks[i:i + per_row]]) for i in range(0, len(picks), per_row)]
    grid_img = np.vstack([r if r.shape[1] == rows[0].shape[1] else np.hstack([r, np.zeros((r.shape[0],
                          rows[0].shape[1] - r.shape[1], 3), np.uint8)]) for r in rows])
    s = strip(grid_img.shape[1], pred.n, _rows(pred, truth))
    for k in picks:
        x = cursor_x(s.shape[1], pred.n, k)
        s[:STRIP_GAP + 2, max(0, x - 1):x + 2] = 255
        s[s.shape[0] - STRIP_GAP:, max(0, x - 1):x + 2] = 255
    legend = np.full((18, grid_img.shape[1], 3), 30, np.uint8)
    x = 4
    for c, name in enumerate(NAMES):
        cv2.rectangle(legend, (x, 4), (x + 10, 14), COLOURS_BGR[c], -1)
        cv2.putText(legend, name, (x + 14, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (230, 230, 230), 1, cv2.LINE_AA)
        x += 22 + 8 * len(name)
    return np.vstack([grid_img, s, legend])


def write_png(img: np.ndarray, out: str | Path) -> Path:
    from rugbot.cache import atomic_path

    out = Path(out)
    with atomic_path(out) as tmp:
        ok, buf = cv2.imencode(".png", img)
        if not ok:
            raise AnnotateError(f"{out}: could not encode the PNG")
        Path(tmp).write_bytes(buf.tobytes())
    return out


# ------------------------------------------------------------------------------------ pre-labelling
def boundary_rows(labels: np.ndarray) -> list[tuple[int, int, int]]:
    """Boundary-file rows (start, end inclusive, label) of a per-frame label sequence."""
    from rugbot.segments import segments

    return [(s, e - 1, lab) for lab, s, e in segments(np.asarray(labels))]


def write_prelabels(path: str | Path, clip: str, labels: np.ndarray, model: str) -> Path:
    """A boundary file from ``labels`` and its review file (every boundary from ``model``, none confirmed yet)."""
    from rugbot.recordings.labels import write_boundaries, write_review

    write_boundaries(path, clip, boundary_rows(labels))
    write_review(path, clip, model, confirmed=())
    return Path(path)


def prelabel(clips_dir: str | Path, run, params: Params, decoder, calib: str | Path | None = None,
             progress: bool = True) -> list[dict]:
    """Pre-label every video of ``clips_dir``: ``<clip>.labels.csv`` from the FSM Viterbi path of ``run``,
    or ``<clip>.prelabels.csv`` where a labels file exists. One row a clip: what was written, or the
    one-line reason it was skipped (a bad video does not stop the others)."""
    from rugbot.recordings.catalogue import videos_in
    from rugbot.tracking import CalibrationError, TrackError

    folder = Path(clips_dir)
    videos = videos_in(folder, "prelabel")
    calib = Path(calib) if calib else folder / "calibration.json"
    out = []
    for v in videos:
        labels = v.with_name(v.stem + ".labels.csv")
        target = labels if not labels.exists() else v.with_name(v.stem + ".prelabels.csv")
        try:
            pred = predict_clip(v, calib, run, params, decoder)
        except (TrackError, CalibrationError, ValueError, OSError) as e:
            out.append({"clip": v.stem, "written": None, "boundaries": 0, "note": str(e)})
            continue
        write_prelabels(target, v.stem, pred.viterbi, pred.model)
        out.append({"clip": v.stem, "written": str(target), "boundaries": len(boundary_rows(pred.viterbi)) - 1,
                    "note": "labels existed: pre-labels beside them" if target != labels else ""})
        if progress:
            print(f"rugbot prelabel: {v.name}: {out[-1]['boundaries']} boundaries -> {target.name}", flush=True)
    return out


def saving(true_labels: np.ndarray, pre_labels: np.ndarray, tolerance: int = 2) -> dict:
    """How much a pre-labelled clip saves against labelling it from scratch (boundaries, not segments:
    frame 0 needs no boundary). A true boundary is *kept* when a pre-label boundary into the same
    class lies within ``tolerance`` frames (matched one to one, nearest first); the person must *move or
    place* every other true boundary and *delete* every unmatched pre-label boundary."""
    def bounds(y):
        y = np.asarray(y)
        k = np.flatnonzero(y[1:] != y[:-1]) + 1
        return [(int(i), int(y[i])) for i in k]

    t, p = bounds(true_labels), bounds(pre_labels)
    used, kept = set(), 0
    for i, lab in t:
        cand = [(abs(j - i), n) for n, (j, plab) in enumerate(p) if plab == lab and abs(j - i) <= tolerance and n not in used]
        if cand:
            used.add(min(cand)[1])
            kept += 1
    return {"true boundaries": len(t), "pre-label boundaries": len(p), f"within ±{tolerance} frames": kept,
            "to place or move": len(t) - kept, "to delete": len(p) - len(used),
            "edits": len(t) - kept + len(p) - len(used)}

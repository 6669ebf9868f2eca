"""Boundary label files: one CSV per clip, one row per labelled segment.

Format (``<clip>.labels.csv``; header required; frames are 0-based and ``end_frame`` is inclusive)::

    clip,start_frame,end_frame,label
    clip_000,0,17,GRASP
    clip_000,18,41,LOOP_R

``label`` is a sub-action name (``LOOP_R``), its abbreviation (``LR``) or its id (``1``). Rows
must tile the clip exactly: the first starts at frame 0, each starts one frame after the
previous one ends, the last ends at the clip's last frame. Two consecutive rows may carry the
same label (a loop tied twice). The loader refuses anything else with one line naming the file
and the row (row 1 is the first row after the header). Frames are plain ASCII integers (``1_0``
and non-ASCII digits are refused); a UTF-8 byte-order mark (Excel's "CSV UTF-8") is skipped.
Consecutive labels that the FSM of Figure 3 does not allow (``LOOP_L`` then ``GRASP``) are
warned about, naming the rows, or refused with ``fsm="refuse"`` (``recordings.labels_fsm``).

A boundary file a model proposed (``rugbot prelabel``) has a *review file* beside it,
``<stem>.review.json`` (:func:`review_path`): the model, and the start frames a person has
confirmed. :func:`write_review` and :func:`read_review` are its only writer and reader.
"""
from __future__ import annotations

import csv
import json
import logging
import re
from pathlib import Path

import numpy as np

from rugbot.errors import RugbotError
from rugbot.cache import atomic_path
from rugbot.taxonomy import NAMES, is_allowed, label_of

log = logging.getLogger(__name__)
_INT = re.compile(r"[0-9]+")   # ASCII digits only: int() also takes '1_0' and other scripts' digits

COLUMNS = ("clip", "start_frame", "end_frame", "label")


class LabelError(RugbotError, ValueError):
    """A boundary file that cannot be used; ``str()`` names the file and the row."""


def read_boundaries(path: str | Path, n_frames: int | None = None, clip: str | None = None,
                    fsm: str = "warn") -> list[tuple[int, int, int]]:
    """Load and check one boundary file -> [(start, end, label id), ...] covering frames 0..n_frames-1.

    ``fsm``: ``"warn"`` logs one line per transition the FSM forbids, ``"refuse"`` raises, ``"ignore"``.
    """
    if fsm not in ("warn", "refuse", "ignore"):
        raise ValueError(f"fsm: {fsm!r} is not one of warn, refuse, ignore")
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise LabelError(f"{path}: boundary file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise LabelError(f"{path}: cannot read boundary file ({e})") from None
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise LabelError(f"{path}: empty boundary file (expected header {','.join(COLUMNS)})")
    reader = csv.reader(lines)
    header = [h.strip() for h in next(reader)]
    if tuple(header) != COLUMNS:
        raise LabelError(f"{path}: header is {','.join(header)!r}, expected {','.join(COLUMNS)!r}")
    rows: list[tuple[int, int, int]] = []
    for i, rec in enumerate(reader, start=1):
        where = f"{path}: row {i}"
        if len(rec) != 4:
            raise LabelError(f"{where}: expected 4 fields ({','.join(COLUMNS)}), got {len(rec)}")
        name, s, e, lab = (x.strip() for x in rec)
        if clip is not None and name != clip:
            raise LabelError(f"{where}: clip {name!r} does not match the video {clip!r}")
        if not (_INT.fullmatch(s) and _INT.fullmatch(e)):
            raise LabelError(f"{where}: start_frame/end_frame must be plain integers 0-9 (got {rec[1]!r}, {rec[2]!r})")
        s, e = int(s), int(e)
        try:
            if lab.isdigit() and not _INT.fullmatch(lab):
                raise ValueError(lab)
            lab = int(label_of(lab))
        except ValueError:
            raise LabelError(f"{where}: unknown label {lab!r} (allowed: {', '.join(NAMES)})") from None
        if s < 0 or e < s:
            raise LabelError(f"{where}: need 0 <= start_frame <= end_frame (got {s}..{e})")
        if rows:
            prev = rows[-1][1]
            if s <= prev:
                raise LabelError(f"{where}: frames {s}..{e} overlap the previous row (which ends at {prev})")
            if s > prev + 1:
                raise LabelError(f"{where}: gap: frames {prev + 1}..{s - 1} have no label")
        elif s != 0:
            raise LabelError(f"{where}: gap: frames 0..{s - 1} have no label (the first row must start at 0)")
        if n_frames is not None and e >= n_frames:
            raise LabelError(f"{where}: end_frame {e} is past the clip end (the clip has {n_frames} frames, last {n_frames - 1})")
        rows.append((s, e, lab))
    if not rows:
        raise LabelError(f"{path}: no rows after the header")
    if n_frames is not None and rows[-1][1] != n_frames - 1:
        raise LabelError(f"{path}: row {len(rows)}: gap: frames {rows[-1][1] + 1}..{n_frames - 1} at the clip end have no label")
    if fsm != "ignore":
        for msg in fsm_violations(rows):
            if fsm == "refuse":
                raise LabelError(f"{path}: {msg}")
            log.warning(f"{path}: {msg}")
    return rows


def fsm_violations(rows: list[tuple[int, int, int]]) -> list[str]:
    """One line per pair of consecutive segments whose order the knot FSM (Figure 3) forbids."""
    return [f"rows {i}-{i + 1}: {NAMES[a]} then {NAMES[b]} is not a transition of the FSM (Figure 3; frame {rows[i][0]})"
            for i, ((_, _, a), (_, _, b)) in enumerate(zip(rows, rows[1:]), start=1) if not is_allowed(a, b)]


def frame_labels(rows: list[tuple[int, int, int]]) -> np.ndarray:
    """Per-frame label ids from checked boundary rows."""
    out = np.empty(rows[-1][1] + 1, dtype=np.int64)
    for s, e, lab in rows:
        out[s:e + 1] = lab
    return out


REVIEW_FORMAT = "rugbot-review/1"


def review_path(labels_path: str | Path) -> Path:
    """The review file beside a boundary file: which boundaries came from a model, which a person confirmed."""
    p = Path(labels_path)
    return p.with_name(p.name.removesuffix(".csv") + ".review.json")


def write_review(labels_path: str | Path, clip: str, model: str, confirmed) -> Path:
    """Write the review file of ``labels_path`` atomically: ``model`` proposed its boundaries, and the
    start frames ``confirmed`` are a person's."""
    from rugbot.cache import write_text
    return write_text(review_path(labels_path), json.dumps({"format": REVIEW_FORMAT, "clip": clip, "prelabelled_by": model,
                                                            "confirmed": sorted(int(k) for k in confirmed)}, indent=1))


def read_review(labels_path: str | Path, clip: str) -> tuple[str, set[int]] | None:
    """(the model that proposed the boundaries, the confirmed start frames) from the review file of
    ``labels_path``; None when there is none (a person's own labels). LabelError naming the file
    when it is not a review file, or reviews another clip."""
    review = review_path(labels_path)
    if not review.exists():
        return None
    try:
        r = json.loads(review.read_text())
        confirmed, by = {int(k) for k in r["confirmed"]}, str(r["prelabelled_by"])
        if r.get("clip") not in (None, clip):
            raise ValueError(f"it reviews clip {r.get('clip')!r}, not {clip!r}")
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise LabelError(f"{review}: not a review file of {labels_path} ({e})") from None
    return by, confirmed


def write_boundaries(path: str | Path, clip: str, rows) -> Path:
    """Write a boundary file atomically (labels by name). Only a ``.csv`` name is written, so a
    slip cannot overwrite a clip's video."""
    path = Path(path)
    if path.suffix.lower() != ".csv":
        raise LabelError(f"{path}: a boundary file is a .csv (not written, so nothing else is overwritten)")
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(COLUMNS)
            for s, e, lab in rows:
                w.writerow([clip, int(s), int(e), NAMES[int(lab)]])
    return path

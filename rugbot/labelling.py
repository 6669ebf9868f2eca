"""The frame-boundary labelling tool (paper §1.2.4, §3.2: ``label_boundaries.py``), as testable logic.

The widget front-end is ``notebooks/label_boundaries.ipynb`` (ipywidgets: a frame scrubber, one
button per sub-action, save). It only calls this module:

* :class:`FrameReader` -- random access to the frames of a video (small LRU cache);
* :class:`LabelSession` -- the boundaries being edited: "the segment starting at this frame is
  LOOP_R"; each segment runs until the next boundary; saving writes a boundary file
  (:mod:`rugbot.recordings.labels`) that the loader then checks like any other. Boundaries a
  model proposed (``rugbot prelabel``, :mod:`rugbot.annotate`) start unconfirmed: a person
  confirms each (or moves it, which confirms the new one), and the review file beside the
  boundary file keeps which are confirmed;
* :func:`labelling_widget` -- builds the widget for a video (used by the notebook).
"""
from __future__ import annotations

from collections import OrderedDict
from pathlib import Path

import cv2
import numpy as np

from rugbot.recordings.labels import (LabelError, fsm_violations, read_boundaries, read_review, write_boundaries,
                                     write_review)
from rugbot.taxonomy import ABBREVS, COLOURS, COLOURS_BGR, NAMES, SubAction, label_of


class FrameReader:
    """Frames of a video by index (BGR), decoding forward from the nearest position."""

    def __init__(self, video: str | Path, cache: int = 64):
        from rugbot.tracking import TrackError

        self.video = str(video)
        self.cap = cv2.VideoCapture(self.video)
        if not self.cap.isOpened():
            raise TrackError(f"{video}: cannot open video (unreadable or not a video)")
        self.n_frames = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        if self.n_frames <= 0:
            raise TrackError(f"{video}: video has zero frames")
        self._pos = 0
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._size = cache

    def __len__(self) -> int:
        return self.n_frames

    def __getitem__(self, i: int) -> np.ndarray:
        i = int(i)
        if not 0 <= i < self.n_frames:
            raise IndexError(f"{self.video}: frame {i} outside 0..{self.n_frames - 1}")
        if i in self._cache:
            self._cache.move_to_end(i)
            return self._cache[i]
        if i != self._pos:
            self.cap.set(cv2.CAP_PROP_POS_FRAMES, i)
        ok, f = self.cap.read()
        if not ok:
            raise IndexError(f"{self.video}: cannot decode frame {i}")
        self._pos = i + 1
        self._cache[i] = f
        if len(self._cache) > self._size:
            self._cache.popitem(last=False)
        return f

    def close(self):
        self.cap.release()


class LabelSession:
    """Boundaries of one clip being labelled: ``starts`` maps a start frame to its sub-action."""

    def __init__(self, clip: str, n_frames: int):
        if n_frames <= 0:
            raise ValueError(f"{clip}: a clip needs at least one frame")
        self.clip, self.n_frames = clip, int(n_frames)
        self.starts: dict[int, int] = {}
        self.confirmed: set[int] = set()      # start frames a person has confirmed (or placed)
        self.prelabelled_by: str | None = None   # the model that proposed the boundaries (None: all by hand)

    @classmethod
    def from_file(cls, path: str | Path, clip: str, n_frames: int) -> "LabelSession":
        """The boundaries of a boundary file; with its review file (pre-labels), only the confirmed
        ones count as confirmed, otherwise every boundary does (a person's own labels)."""
        s = cls(clip, n_frames)
        for start, _, lab in read_boundaries(path, n_frames=n_frames, clip=clip):
            s.starts[start] = lab
        review = read_review(path, clip)
        if review is None:
            s.confirmed = set(s.starts)
        else:
            s.prelabelled_by, confirmed = review
            s.confirmed = confirmed & set(s.starts)
        return s

    def mark(self, frame: int, label) -> None:
        """The segment starting at ``frame`` is ``label`` (a SubAction, name, abbreviation or id); a
        boundary a person marks is confirmed."""
        frame = int(frame)
        if not 0 <= frame < self.n_frames:
            raise ValueError(f"{self.clip}: frame {frame} outside 0..{self.n_frames - 1}")
        self.starts[frame] = int(label_of(str(int(label)) if isinstance(label, (int, np.integer, SubAction)) else label))
        self.confirmed.add(frame)

    def confirm(self, frame: int) -> int | None:
        """Confirm the boundary that starts the segment at ``frame`` (returns its frame; None if none)."""
        ks = [k for k in self.starts if k <= int(frame)]
        if not ks:
            return None
        self.confirmed.add(max(ks))
        return max(ks)

    def unconfirmed(self) -> list[int]:
        return sorted(set(self.starts) - self.confirmed)

    def unmark(self, frame: int) -> None:
        """Remove the boundary at ``frame`` (the previous segment then extends over it)."""
        self.starts.pop(int(frame), None)
        self.confirmed.discard(int(frame))

    def label_at(self, frame: int) -> int | None:
        """The label in force at ``frame`` (None before the first boundary)."""
        ks = [k for k in self.starts if k <= frame]
        return self.starts[max(ks)] if ks else None

    def rows(self) -> list[tuple[int, int, int]]:
        ks = sorted(self.starts)
        return [(k, (ks[i + 1] - 1) if i + 1 < len(ks) else self.n_frames - 1, self.starts[k]) for i, k in enumerate(ks)]

    def problems(self) -> list[str]:
        """What stops the labels from being saved (empty list: ready)."""
        if not self.starts:
            return ["no boundaries yet"]
        if 0 not in self.starts:
            return [f"frames 0..{min(self.starts) - 1} have no label (mark frame 0)"]
        return []

    def order_warnings(self) -> list[str]:
        """The orders the knot FSM forbids (saved all the same: a person may label what happened)."""
        return fsm_violations(self.rows())

    def save(self, path: str | Path) -> Path:
        """Write the boundary file and read it back through the loader's checks."""
        bad = self.problems()
        if bad:
            raise LabelError(f"{path}: not saved: {bad[0]}")
        write_boundaries(path, self.clip, self.rows())
        read_boundaries(path, n_frames=self.n_frames, clip=self.clip)
        if self.prelabelled_by is not None:          # keep which of the model's boundaries a person confirmed
            write_review(path, self.clip, self.prelabelled_by, self.confirmed & set(self.starts))
        return Path(path)

    def summary(self) -> str:
        def mark(s):
            return "" if s in self.confirmed else "   ? pre-label, not confirmed"
        return "\n".join(f"{s:5d}..{e:5d}  {NAMES[l]}{mark(s)}" for s, e, l in self.rows()) or "(no boundaries)"

    def progress(self) -> str:
        n = len(self.starts)
        if self.prelabelled_by is None:
            return f"{n} boundaries"
        return f"{n - len(self.unconfirmed())} of {n} boundaries confirmed (pre-labels by {self.prelabelled_by})"


def overlay(frame: np.ndarray, session: LabelSession, i: int, width: int = 640) -> bytes:
    """JPEG bytes of frame ``i`` with the current label and a timeline strip drawn under it."""
    img = frame.copy()
    h, w = img.shape[:2]
    strip = np.full((18, w, 3), 40, np.uint8)
    for s, e, lab in session.rows():
        strip[:, int(s * w / session.n_frames):int((e + 1) * w / session.n_frames)] = COLOURS_BGR[lab]
    x = int(i * w / session.n_frames)
    strip[:, max(0, x - 1):x + 1] = 255
    img = np.vstack([img, strip])
    lab = session.label_at(i)
    txt = f"frame {i}/{session.n_frames - 1}  {NAMES[lab] if lab is not None else '-'}"
    cv2.putText(img, txt, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
    if img.shape[1] != width:
        img = cv2.resize(img, (width, int(img.shape[0] * width / img.shape[1])))
    return cv2.imencode(".jpg", img)[1].tobytes()


def labelling_widget(video: str | Path, labels_path: str | Path, clip: str | None = None):
    """The ipywidgets tool: scrubber, one button per sub-action (marks a boundary at the current frame), save."""
    from rugbot.cache import check_output
    check_output(labels_path, video, what="labels file")     # saving must never overwrite the video
    import ipywidgets as W

    reader = FrameReader(video)
    clip = clip or Path(video).stem
    pre = Path(video).with_name(Path(video).stem + ".prelabels.csv")
    source = labels_path if Path(labels_path).exists() or not pre.exists() else pre   # pre-labels when no labels yet
    try:
        session = LabelSession.from_file(source, clip, len(reader))
        note = f"loaded {source}: {session.progress()}"
    except LabelError as e:
        session = LabelSession(clip, len(reader))
        note = f"new labels ({e})" if Path(source).exists() else "new labels"
    img = W.Image(format="jpeg")
    slider = W.IntSlider(0, 0, len(reader) - 1, description="frame", continuous_update=False, layout=W.Layout(width="640px"))
    status = W.HTML(note)
    listing = W.Textarea(session.summary(), layout=W.Layout(width="640px", height="120px"))

    def show(*_):
        img.value = overlay(reader[slider.value], session, slider.value)
        listing.value = session.summary()

    def marker(lab):
        def f(_):
            session.mark(slider.value, lab)
            show()
        return f

    buttons = []
    for a in SubAction:
        b = W.Button(description=f"{ABBREVS[a]} {NAMES[a]}", layout=W.Layout(width="120px"))
        b.style.button_color = COLOURS[a]
        b.on_click(marker(a))
        buttons.append(b)
    rm = W.Button(description="remove boundary")
    rm.on_click(lambda _: (session.unmark(slider.value), show()))
    ok = W.Button(description="confirm boundary", tooltip="the boundary that starts this segment is right")

    def do_confirm(_):
        at = session.confirm(slider.value)
        status.value = f"confirmed the boundary at frame {at}: {session.progress()}" if at is not None else "no boundary here"
        show()
    ok.on_click(do_confirm)
    step = [W.Button(description=d, layout=W.Layout(width="60px")) for d in ("-10", "-1", "+1", "+10")]
    for b in step:
        b.on_click(lambda b: setattr(slider, "value", int(np.clip(slider.value + int(b.description), 0, len(reader) - 1))))
    save = W.Button(description="save", button_style="success")

    def do_save(_):
        try:
            status.value = f"saved {session.save(labels_path)}" + "".join(
                f"; <b>warning: {w}</b>" for w in session.order_warnings())
        except LabelError as e:
            status.value = f"<b>{e}</b>"
    save.on_click(do_save)
    slider.observe(show, "value")
    show()
    return (W.VBox([img, W.HBox([slider, *step]), W.HBox(buttons[:4]), W.HBox([*buttons[4:], rm, ok, save]), status, listing]),
            session)

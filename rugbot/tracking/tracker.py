"""The hook tracker of paper §3.2: ArUco fins, then orange tape, then short-gap interpolation.

Per frame: (1) ``cv2.aruco.ArucoDetector`` looks for the three fin markers; each marker found
gives the tip through its own homography (the tip lies in the fin's plane, see
:mod:`rugbot.tracking.calibration`), and several markers are averaged; (2) when no marker is
found, the largest orange blob in the tape's HSV range gives the tip: the blob centre moved by
the calibrated tape-to-tip distance along the blob's long axis, toward the tip (the side away
from the handle, whose direction is the last one a marker showed, or the calibrated usual one);
(3) after the whole clip, runs of at most ``max_gap`` untracked frames between two tracked ones
are filled linearly. Everything else stays untracked.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from rugbot.errors import RugbotError
from rugbot.params import TrackingParams
from rugbot.tracking.calibration import Calibration, CalibrationError, load_calibration

SOURCES = ("aruco", "tape", "interp", "none")
TRACK_COLUMNS = ("frame", "source", "tip_u", "tip_v", "x", "y", "n_markers", "handle_dx", "handle_dy")


class TrackError(RugbotError, ValueError):
    """A video that cannot be tracked; ``str()`` is one line naming the file."""


@dataclass
class Detection:
    source: str                       # aruco | tape | none
    tip: tuple[float, float] | None   # pixel (u right, v down)
    markers: list                     # [(id, corners (4, 2))] of the rig's markers
    tape_centre: tuple[float, float] | None = None
    tape_axis: tuple[float, float] | None = None
    tape_area: int = 0
    handle_dir: tuple[float, float] | None = None


class HookTracker:
    """Stateful per-frame detector (keeps the last handle direction a marker showed)."""

    def __init__(self, calib: Calibration, tp: TrackingParams | None = None):
        self.tp = tp or TrackingParams()
        self.calib = calib
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.tp.aruco_dictionary))
        prm = cv2.aruco.DetectorParameters()
        prm.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector = cv2.aruco.ArucoDetector(d, prm)
        self.ids = set(self.tp.marker_ids)
        missing = [i for i in self.tp.marker_ids if i not in calib.marker_tip_uv]
        if missing:
            raise CalibrationError(f"{calib.path}: rig.marker_tip_uv: no tip offset for marker id(s) {missing} (tracking.marker_ids)")
        self.handle_dir = np.asarray(calib.handle_dir, dtype=np.float64)
        self._kernel = np.ones((3, 3), np.uint8)

    # -- ArUco -----------------------------------------------------------------------------
    def markers(self, gray: np.ndarray) -> list:
        corners, ids, _ = self.detector.detectMarkers(gray)
        if ids is None:
            return []
        return [(int(i), c.reshape(4, 2).astype(np.float64)) for i, c in zip(ids.ravel(), corners) if int(i) in self.ids]

    def tip_from_marker(self, marker_id: int, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tip pixel and the unit tip-to-handle direction from one marker's corners."""
        sq = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32)
        H = cv2.getPerspectiveTransform(sq, corners.astype(np.float32)).astype(np.float64)
        u, v = self.calib.marker_tip_uv[marker_id]
        pts = np.array([[u, v, 1.0], [u + 1.0, v, 1.0]]) @ H.T  # marker +u runs along the shaft to the handle
        pts = pts[:, :2] / pts[:, 2:3]
        d = pts[1] - pts[0]
        return pts[0], d / (np.linalg.norm(d) + 1e-12)

    def plausible(self, marker_id: int, corners: np.ndarray) -> bool:
        """Whether a marker's tip estimate is geometrically possible.

        The tip is rigidly attached to the fin, |tip_uv - centre| marker sides away; seen from any
        angle it cannot project farther from the marker than that many of the marker's longest
        image sides (with 25% slack for perspective). A blurred, nearly edge-on marker whose
        homography throws the tip farther is dropped (and the tape fallback gets its turn).
        """
        tip, _ = self.tip_from_marker(marker_id, corners)
        u, v = self.calib.marker_tip_uv[marker_id]
        side = float(np.linalg.norm(np.roll(corners, -1, axis=0) - corners, axis=1).max())
        reach = 1.25 * float(np.hypot(u - 0.5, v - 0.5)) * side
        return bool(np.isfinite(tip).all() and np.linalg.norm(tip - corners.mean(axis=0)) <= reach)

    # -- orange tape -----------------------------------------------------------------------
    def tape(self, bgr: np.ndarray):
        """(centre, unit long axis, area) of the largest solid tape-coloured blob, or None."""
        hsv = cv2.cvtColor(bgr, cv2.COLOR_BGR2HSV)
        mask = cv2.inRange(hsv, np.array(self.tp.tape_hsv_low, np.uint8), np.array(self.tp.tape_hsv_high, np.uint8))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, self._kernel)
        n, lab, stats, cent = cv2.connectedComponentsWithStats(mask, connectivity=8)
        blob = None
        for k in 1 + np.argsort(-stats[1:, cv2.CC_STAT_AREA]):
            area = int(stats[k, cv2.CC_STAT_AREA])
            if area < self.tp.tape_min_area_px:
                break
            x, y, w, h = (int(stats[k, j]) for j in (cv2.CC_STAT_LEFT, cv2.CC_STAT_TOP, cv2.CC_STAT_WIDTH, cv2.CC_STAT_HEIGHT))
            sub = (lab[y:y + h, x:x + w] == k).astype(np.uint8)
            pts = cv2.findNonZero(sub)
            hull = cv2.contourArea(cv2.convexHull(pts)) if len(pts) >= 3 else 0.0
            if area >= self.tp.tape_min_solidity * max(hull, 1.0):
                blob = (k, area, x, y, sub)
                break
        if blob is None:
            return None
        k, area, x, y, sub = blob
        m = cv2.moments(sub, binaryImage=True)
        c = np.array([x + m["m10"] / m["m00"], y + m["m01"] / m["m00"]])
        mu20, mu02, mu11 = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
        ev = np.linalg.eigh(np.array([[mu20, mu11], [mu11, mu02]]))
        elong = ev[0][1] / max(ev[0][0], 1e-9)
        axis = ev[1][:, 1] if elong > 2.0 else None  # a round blob has no usable axis
        return c, axis, area

    # -- one frame -------------------------------------------------------------------------
    def detect(self, bgr: np.ndarray) -> Detection:
        gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
        found = [(i, c) for i, c in self.markers(gray) if self.plausible(i, c)]
        if found:
            tips, dirs = zip(*(self.tip_from_marker(i, c) for i, c in found))
            tip = np.mean(tips, axis=0)
            d = np.mean(dirs, axis=0)
            d = d / (np.linalg.norm(d) + 1e-12)
            self.handle_dir = d
            return Detection("aruco", (float(tip[0]), float(tip[1])), found, handle_dir=(float(d[0]), float(d[1])))
        t = self.tape(bgr)
        if t is not None:
            c, axis, area = t
            to_tip = -self.handle_dir
            if axis is not None:
                to_tip = axis * np.sign(axis @ to_tip or 1.0)
            tip = c + self.calib.tape_tip_px * to_tip
            return Detection("tape", (float(tip[0]), float(tip[1])), [], (float(c[0]), float(c[1])),
                             None if axis is None else (float(axis[0]), float(axis[1])), area)
        return Detection("none", None, [])


def fill_gaps(source: np.ndarray, uv: np.ndarray, max_gap: int) -> tuple[np.ndarray, np.ndarray]:
    """Linearly interpolate runs of at most ``max_gap`` untracked frames between two tracked ones.

    ``source`` holds "aruco"/"tape"/"none" per frame and ``uv`` (n, 2) the tip (NaN where none).
    Returns new arrays; filled frames get source "interp". Runs at the clip's start or end,
    and runs longer than ``max_gap``, stay "none".
    """
    source = np.asarray(source, dtype=object).copy()
    uv = np.asarray(uv, dtype=np.float64).copy()
    n = len(source)
    i = 0
    while i < n:
        if source[i] != "none":
            i += 1
            continue
        j = i
        while j < n and source[j] == "none":
            j += 1
        if i > 0 and j < n and (j - i) <= max_gap:
            w = (np.arange(i, j) - (i - 1)) / (j - (i - 1))
            uv[i:j] = (1 - w)[:, None] * uv[i - 1] + w[:, None] * uv[j]
            source[i:j] = "interp"
        i = j
    return source, uv


def coverage(source) -> dict:
    """Fractions of frames by source (aruco, tape, interp, untracked; they add up to 1) and coverage."""
    s = pd.Series(np.asarray(source, dtype=object))
    n = max(len(s), 1)
    out = {k: float((s == k).sum()) / n for k in ("aruco", "tape", "interp")}
    out["untracked"] = float((s == "none").sum()) / n
    out["coverage"] = out["aruco"] + out["tape"] + out["interp"]
    out["frames"] = int(len(s))
    return out


def track_frames(frames, calib: Calibration, tp: TrackingParams | None = None, name: str = "video") -> pd.DataFrame:
    """Track an iterable of BGR frames -> the per-frame track (see TRACK_COLUMNS)."""
    tp = tp or TrackingParams()
    tr = HookTracker(calib, tp)
    src, uv, nm, hd = [], [], [], []
    for f in frames:
        d = tr.detect(f)
        src.append(d.source)
        uv.append(d.tip if d.tip is not None else (np.nan, np.nan))
        nm.append(len(d.markers))
        hd.append(d.handle_dir if d.handle_dir is not None else (np.nan, np.nan))
    if not src:
        raise TrackError(f"{name}: video has zero frames")
    source, tip = fill_gaps(np.array(src, dtype=object), np.array(uv, dtype=np.float64), tp.max_gap)
    xy = calib.normalise(tip)
    hd = np.array(hd, dtype=np.float64)
    return pd.DataFrame({
        "frame": np.arange(len(source), dtype=np.int64), "source": pd.Categorical(source, categories=SOURCES),
        "tip_u": tip[:, 0], "tip_v": tip[:, 1], "x": xy[:, 0], "y": xy[:, 1],
        "n_markers": np.array(nm, dtype=np.int16), "handle_dx": hd[:, 0], "handle_dy": hd[:, 1]})


def read_frames(video: str | Path):
    """Yield BGR frames of a video; TrackError (one line naming the file) if it cannot be read whole."""
    video = Path(video)
    if not video.is_file():
        raise TrackError(f"{video}: video file not found")
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise TrackError(f"{video}: cannot open video (unreadable or not a video)")
    try:
        expected = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        n = 0
        while True:
            ok, f = cap.read()
            if not ok:
                break
            n += 1
            yield f
        if n == 0:
            raise TrackError(f"{video}: video has zero frames")
        if expected > 0 and n < expected - 1:
            raise TrackError(f"{video}: truncated video (decoded {n} of {expected} frames)")
    finally:
        cap.release()


def video_info(video: str | Path) -> tuple[int, int, int, float]:
    """(frame count from the container, width, height, fps); TrackError if missing or unreadable."""
    p = Path(video)
    if not p.exists():
        raise TrackError(f"{video}: video file not found")
    if not p.is_file():
        raise TrackError(f"{video}: is a folder, not a video file")
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise TrackError(f"{video}: cannot open video (unreadable or not a video)")
    try:
        return (int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0), int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), float(cap.get(cv2.CAP_PROP_FPS) or 0))
    finally:
        cap.release()


def track_video(video_path, calib_path, out_path=None, tracking_params: TrackingParams | None = None,
                on_start=None) -> pd.DataFrame:
    """Track one video with one calibration file; write the track to ``out_path`` (Parquet, atomic) if given.

    Raises TrackError / CalibrationError with one line naming the file. The returned frame has
    TRACK_COLUMNS; ``df.attrs["coverage"]`` holds :func:`coverage` of the clip. ``on_start(n_frames)``
    is called once every input has been checked, as the frames start to be read.
    """
    from rugbot.cache import atomic_path, check_output

    if out_path is not None:       # before any work: the output must not be the video or the calibration
        out_path = check_output(out_path, video_path, None if isinstance(calib_path, Calibration) else calib_path,
                                what="track output")
    calib = calib_path if isinstance(calib_path, Calibration) else load_calibration(calib_path)
    n, w, h, _ = video_info(video_path)
    calib.check_video(video_path, w, h)
    if on_start is not None:
        on_start(n)
    df = track_frames(read_frames(video_path), calib, tracking_params, name=str(video_path))
    df.attrs["coverage"] = coverage(df["source"].astype(str))
    if out_path is not None:
        with atomic_path(out_path) as tmp:
            df.to_parquet(tmp, index=False)
    return df

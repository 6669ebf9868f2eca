"""Per-set-up calibration: where the warp frame is in the image, and where the tip is on the rig.

A calibration file is JSON (``.json``) or YAML (``.yaml``/``.yml``) with these keys::

    format: rugbot-calibration/1
    image_size: [640, 480]                 # width, height of the videos it belongs to
    warp_box_px:                           # the warp-frame box corners in image pixels, in order
      - [81.5, 57.3]                       #   top-left     -> normalised (0, 0)
      - [558.5, 57.3]                      #   top-right    -> (1, 0)
      - [558.5, 398.7]                     #   bottom-right -> (1, 1)
      - [81.5, 398.7]                      #   bottom-left  -> (0, 1)
    rig:
      marker_tip_uv: {"0": [-2.9, 2.1], "1": [...], "2": [...]}   # tip in each marker's plane (see below)
      tape_tip_px: 28.0                    # tape-band centre to tip, in pixels, at the usual tilt
      handle_dir: [0.64, 0.77]             # usual tip-to-handle direction in the image (x right, y down)
    warp: {...}                            # optional: the warp geometry (informational)

``marker_tip_uv`` gives the hook tip in the coordinates of each fin's marker: (0, 0) is the
marker's corner 0 (top-left of the printed pattern), (1, 0) corner 1, (1, 1) corner 2. Because
each fin's plane contains the shaft axis, the tip lies in that plane and the marker's image
homography takes (u, v) straight to the tip pixel. Measure it once on the rig with a ruler:
u = (distance along the marker's top edge direction) / marker side, v likewise down its left edge.

The four corners define the homography from the image to normalised warp coordinates
(x right, y down, [0, 1] over the box; :mod:`rugbot.warp`).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from rugbot.errors import RugbotError


class CalibrationError(RugbotError, ValueError):
    """A calibration file that cannot be used; ``str()`` names the file and the field."""


@dataclass(frozen=True)
class Calibration:
    path: str
    image_size: tuple[int, int]
    warp_box_px: np.ndarray                # (4, 2)
    marker_tip_uv: dict[int, tuple[float, float]]
    tape_tip_px: float
    handle_dir: tuple[float, float]
    raw: dict

    @property
    def to_norm(self) -> np.ndarray:
        """3x3 homography: image pixel -> normalised warp coordinates."""
        dst = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64)
        return cv2.getPerspectiveTransform(self.warp_box_px.astype(np.float32), dst.astype(np.float32)).astype(np.float64)

    def normalise(self, px: np.ndarray) -> np.ndarray:
        """(n, 2) pixels -> (n, 2) normalised warp coordinates (NaN stays NaN)."""
        px = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        h = np.c_[px, np.ones(len(px))] @ self.to_norm.T
        return h[:, :2] / h[:, 2:3]

    def check_video(self, video: str | Path, width: int, height: int) -> None:
        if (width, height) != tuple(self.image_size):
            raise CalibrationError(
                f"{self.path}: image_size {list(self.image_size)} does not fit video {video} ({width}x{height})")


def _non_finite(obj, where: str = "") -> str | None:
    """The key path of the first NaN or infinite number inside ``obj`` (YAML's .nan / .inf), or None."""
    import math
    if isinstance(obj, float) and not math.isfinite(obj):
        return where or "(value)"
    if isinstance(obj, dict):
        for k, v in obj.items():
            hit = _non_finite(v, f"{where}.{k}" if where else str(k))
            if hit:
                return hit
    if isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            hit = _non_finite(v, f"{where}[{i}]")
            if hit:
                return hit
    return None


def load_calibration(path: str | Path) -> Calibration:
    """Read and check a calibration file; CalibrationError with one line naming the file and field."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"{path}: cannot read calibration file ({e})") from None
    def no_constant(c):
        raise ValueError(f"{c} is not a number a calibration can hold")
    try:
        raw = json.loads(text, parse_constant=no_constant) if path.suffix.lower() == ".json" else yaml.safe_load(text)
    except ValueError as e:
        if not isinstance(e, json.JSONDecodeError):
            raise CalibrationError(f"{path}: {e} (NaN and Infinity are refused)") from None
        raise CalibrationError(f"{path}: not valid JSON ({str(e).splitlines()[0]})") from None
    except yaml.YAMLError as e:
        raise CalibrationError(f"{path}: not valid {'JSON' if path.suffix.lower() == '.json' else 'YAML'} ({str(e).splitlines()[0]})") from None
    if not isinstance(raw, dict):
        raise CalibrationError(f"{path}: must be a mapping with image_size, warp_box_px and rig")
    bad = _non_finite(raw)
    if bad:
        raise CalibrationError(f"{path}: {bad}: not a finite number (NaN and Infinity are refused)")

    def need(obj, key, where):
        if not isinstance(obj, dict) or key not in obj:
            raise CalibrationError(f"{path}: {where}{key}: required key is missing")
        return obj[key]

    try:
        size = need(raw, "image_size", "")
        w, h = int(size[0]), int(size[1])
        if len(size) != 2 or w <= 0 or h <= 0:
            raise ValueError
    except (TypeError, ValueError, IndexError):
        raise CalibrationError(f"{path}: image_size: must be [width, height] in pixels (got {raw.get('image_size')!r})") from None
    try:
        box = np.asarray(need(raw, "warp_box_px", ""), dtype=np.float64)
        if box.shape != (4, 2) or not np.isfinite(box).all():
            raise ValueError
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: warp_box_px: must be four [x, y] corners (TL, TR, BR, BL)") from None
    # a convex quadrilateral in clockwise image order (TL, TR, BR, BL), with real area
    x2 = lambda a, b: float(a[0] * b[1] - a[1] * b[0])
    cross = [x2(box[(i + 1) % 4] - box[i], box[(i + 2) % 4] - box[(i + 1) % 4]) for i in range(4)]
    if not all(c > 0 for c in cross):
        raise CalibrationError(f"{path}: warp_box_px: corners must form a convex box in the order top-left, top-right, bottom-right, bottom-left")
    area = 0.5 * abs(x2(box[2] - box[0], box[3] - box[1]))
    if area < 100:
        raise CalibrationError(f"{path}: warp_box_px: box area {area:.0f} px^2 is too small")
    rig = need(raw, "rig", "")
    uv = need(rig, "marker_tip_uv", "rig.")
    try:
        marker_tip_uv = {int(k): (float(v[0]), float(v[1])) for k, v in dict(uv).items()}
    except (TypeError, ValueError, IndexError):
        raise CalibrationError(f"{path}: rig.marker_tip_uv: must map marker id -> [u, v]") from None
    try:
        tape_tip_px = float(rig.get("tape_tip_px", 0.0))
        hd = rig.get("handle_dir", [0.0, 1.0])
        hd = np.asarray(hd, dtype=np.float64)
        if hd.shape != (2,) or not np.isfinite(hd).all() or np.linalg.norm(hd) == 0:
            raise ValueError
        hd = hd / np.linalg.norm(hd)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: rig.tape_tip_px / rig.handle_dir: tape_tip_px a number, handle_dir a non-zero [dx, dy]") from None
    return Calibration(str(path), (w, h), box, marker_tip_uv, tape_tip_px, (float(hd[0]), float(hd[1])), raw)


def write_calibration(path: str | Path, calib: dict) -> Path:
    from rugbot.cache import write_json
    return write_json(path, calib)

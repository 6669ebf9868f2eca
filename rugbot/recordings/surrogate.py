"""Surrogate demonstrator: overhead videos of a hand-held, instrumented crochet hook (paper §3.2).

The paper's 50 recorded clips are not public. This module renders stand-ins that go through
exactly the same path as recordings (video file -> :mod:`rugbot.tracking` -> features): an
overhead camera looks down at the warp frame (white thread pairs, red yarn, the woven pile of
previous rows); a person's right hand holds a hook with three ArUco-marked fins at 120 deg on
the shaft and a band of orange tape near the tip; the left hand holds the yarn. Nothing here is
the SO-101 robot, and the motion is not the robot's script: every sub-action is a stochastic
via-point path, timed like a person (see :class:`Human`).

What a clip writes (all atomically, in the cache):

* ``<clip>.mp4`` -- the video (mp4v, ``recordings.fps``), read back with ``cv2.VideoCapture``;
* ``<clip>.labels.csv`` -- the boundary file (clip, start_frame, end_frame, label) that an
  annotator would write: the true timeline with a few frames of boundary jitter;
* ``<clip>.truth.csv`` -- the rendered tip pixel per frame, used ONLY to measure tracker error;
* ``calibration.json`` (one per render set) -- the warp-frame box in pixels and the rig geometry
  (where the tip lies relative to each marker and to the tape), exactly what a user measures
  once for their own set-up.

Every physical number below carries the reason it has that value. None was tuned to move the
paper's result numbers; tracking coverage *emerges* from fin foreshortening, finger occlusion
and the left hand passing over the tape.
"""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from rugbot.cache import atomic_path
from rugbot.params import Params, RecordingsParams, WarpParams, stable_hash
from rugbot.taxonomy import SubAction, row_sequence
from rugbot.warp import Warp

# ---------------------------------------------------------------------------------------------
# Physical description (documented constants; what a user would change lives in params)
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Rig:
    """The instrumented hook. Lengths in metres, measured from the hook tip along the shaft."""

    shaft_length: float = 0.080    # metal shaft of a large (6 mm) rug-knotting crochet hook
    shaft_radius: float = 0.003    # 6 mm hook: the size used for thick rug yarn
    handle_length: float = 0.070   # a plastic handle, held in the palm
    handle_radius: float = 0.0055
    tape: tuple[float, float] = (0.012, 0.030)  # orange tape band: close to the tip, clear of the hand
    fin_span: tuple[float, float] = (0.040, 0.068)  # fins sit on the shaft between tape and fingers
    fin_height: float = 0.027      # radial extent of a fin: carries an 24 mm marker with a margin
    fin_thickness: float = 0.0015  # 1.5 mm printed plastic
    fin_angles_deg: tuple[float, float, float] = (0.0, 120.0, 240.0)  # paper §3.2: fins at 120 deg
    marker_side: float = 0.024     # printed square incl. a 1-cell white quiet zone
    marker_pixels: int = 6         # DICT_4X4: 4x4 data bits + 1-bit black border = 6 cells
    quiet_cells: int = 1           # white margin (cells) around the black border, needed to detect


@dataclass(frozen=True)
class Scene:
    """Camera and table. The camera looks straight down, like the paper's fixed overhead camera."""

    camera_height: float = 0.40    # a phone on a stand 40 cm above the loom
    view_height: float = 0.30      # visible table height: the 0.20 m frame plus the hand's rest area
    thread_radius: float = 0.0008  # cotton warp thread, 1.6 mm thick
    thread_z: float = 0.004        # threads stretched 4 mm above the board
    rest_norm: tuple[float, float] = (1.14, 0.92)  # hook rests on the table right of the frame


@dataclass(frozen=True)
class Human:
    """How the demonstrator moves (per sub-action stochastic via-point paths)."""

    # Median duration (s) of each sub-action for a practised weaver (loops slowest: the hook goes
    # around and under a thread; ADVANCE and BEAT quickest). Their scale is set by one fact of
    # §3.2: a clip of 3 knots, with its hesitations and redone loops, lasts about 335 frames at 20 fps.
    median_s: tuple[float, ...] = (0.8, 1.05, 1.05, 0.7, 0.6, 0.6, 1.0)  # GR LR LL PL BT AD RS
    duration_sigma: float = 0.25   # lognormal spread of one sub-action (human timing CV ~25%)
    via_sigma_m: float = 0.0015    # scatter of each via point (1.5 mm: a thread is 1.6 mm thick)
    tremor_hz: tuple[float, float] = (8.0, 12.0)  # physiological tremor band
    tremor_amp_m: float = 0.0003   # sub-millimetre tremor amplitude at the tip
    elevation_deg: tuple[float, float] = (30.0, 6.0)   # shaft tilt above the table: mean, sd
    azimuth_deg: tuple[float, float] = (-50.0, 8.0)    # tip-to-handle direction (right hand, near side)
    loop_roll_deg: tuple[float, float] = (70.0, 25.0)  # the hook is twisted to catch the yarn in a loop
    hesitation_s: float = 0.35     # median length of a pause
    occlusion_s: float = 0.8       # median time the index finger rests over the fins
    left_hand_tape_cover: float = 0.5  # fraction of PULL/BEAT time the left hand pinches the tufts near the tip


SURROGATE_VERSION = 4  # bump when the rendering code changes in a way that changes the pixels


# ---------------------------------------------------------------------------------------------
# Marker images and the calibration of the rendered set-up
# ---------------------------------------------------------------------------------------------


def marker_image(dictionary: str, marker_id: int, rig: Rig, px_per_cell: int = 16) -> np.ndarray:
    """The printed marker (RGB uint8): the ArUco image plus its white quiet zone."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    img = cv2.aruco.generateImageMarker(d, int(marker_id), rig.marker_pixels * px_per_cell, borderBits=1)
    q = rig.quiet_cells * px_per_cell
    img = cv2.copyMakeBorder(img, q, q, q, q, cv2.BORDER_CONSTANT, value=255)
    return np.repeat(img[:, :, None], 3, axis=2)


def _fin_frame(rig: Rig, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit vectors (shaft axis a, radial r, fin normal n) of fin k in the hook body frame."""
    th = math.radians(rig.fin_angles_deg[k])
    a = np.array([1.0, 0.0, 0.0])
    r = np.array([0.0, math.cos(th), math.sin(th)])
    return a, r, np.cross(a, r)


def _marker_centre(rig: Rig, k: int) -> np.ndarray:
    a, r, n = _fin_frame(rig, k)
    x = 0.5 * (rig.fin_span[0] + rig.fin_span[1])
    rc = rig.shaft_radius + 0.5 * rig.fin_height
    return x * a + rc * r + (0.5 * rig.fin_thickness + 0.0002) * n


def tip_in_marker(rig: Rig, k: int) -> tuple[float, float]:
    """Where the hook tip lies in the marker's own plane coordinates.

    Coordinates (u, v) are those of the detected black square: corner 0 (top-left of the
    printed marker) = (0, 0), corner 1 = (1, 0), corner 2 = (1, 1), corner 3 = (0, 1). The fin
    plane contains the shaft axis, so the tip lies in the marker's plane and the marker's
    image homography maps (u, v) of the tip straight to its pixel.

    On a box face MuJoCo maps texture u to the geom's +x and the texture's top row to +y; the
    marker geom's +x is the shaft axis, +y the fin's radial direction.
    """
    c = _marker_centre(rig, k)
    a, r, _ = _fin_frame(rig, k)
    d = -c  # the tip is the body origin
    S = rig.marker_side
    u_tex, v_tex = float(d @ a) / S + 0.5, 0.5 - float(d @ r) / S
    cells = rig.marker_pixels + 2 * rig.quiet_cells
    b = rig.quiet_cells / cells
    return (u_tex - b) / (1 - 2 * b), (v_tex - b) / (1 - 2 * b)


@dataclass(frozen=True)
class Camera:
    width: int
    height: int
    scene: Scene

    @property
    def fovy_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 * self.scene.view_height / self.scene.camera_height))

    @property
    def focal_px(self) -> float:
        return 0.5 * self.height / math.tan(math.radians(self.fovy_deg) / 2)

    def project(self, p: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> pixel (u right, v down), OpenCV convention (pixel centres at integers)."""
        p = np.asarray(p, dtype=np.float64)
        zc = self.scene.camera_height - p[..., 2]
        u = 0.5 * self.width - 0.5 + self.focal_px * p[..., 0] / zc
        v = 0.5 * self.height - 0.5 - self.focal_px * p[..., 1] / zc
        return np.stack([u, v], axis=-1)


def calibration(rp: RecordingsParams, wp: WarpParams, dictionary: str, marker_ids, rig: Rig = Rig(),
                scene: Scene = Scene(), human: Human = Human()) -> dict:
    """The calibration file a user would write for this set-up (see :mod:`rugbot.tracking.calibration`)."""
    cam = Camera(rp.width, rp.height, scene)
    w, h = wp.frame_width_m / 2, wp.frame_height_m / 2
    corners = cam.project(np.array([[-w, h, 0], [w, h, 0], [w, -h, 0], [-w, -h, 0]]))
    px_per_m = cam.focal_px / scene.camera_height
    el = math.radians(human.elevation_deg[0])
    az = math.radians(human.azimuth_deg[0])
    return {
        "format": "rugbot-calibration/1",
        "source": "surrogate demonstrator (rendered camera; exact)",
        "image_size": [rp.width, rp.height],
        "warp_box_px": [[round(float(x), 3), round(float(y), 3)] for x, y in corners],
        "warp": wp.model_dump(mode="json"),
        "rig": {
            "aruco_dictionary": dictionary,
            "marker_tip_uv": {str(i): [round(c, 5) for c in tip_in_marker(rig, k)] for k, i in enumerate(marker_ids)},
            # tape-band centre to tip, in pixels, for the shaft at its typical tilt
            "tape_tip_px": round(0.5 * sum(rig.tape) * px_per_m * math.cos(el), 3),
            # typical tip-to-handle direction in the image (x right, y down), used before any marker is seen
            "handle_dir": [round(math.cos(az), 4), round(-math.sin(az), 4)],
        },
    }


# ---------------------------------------------------------------------------------------------
# Scene composition (mujoco.MjSpec; no robot)
# ---------------------------------------------------------------------------------------------
TAPE_RGB = (1.0, 0.42, 0.05)      # orange PVC electrical tape
YARN_RGB = (0.72, 0.06, 0.08)     # red rug wool (hue ~0: outside the tape's HSV band)
SKIN_RGB = (0.86, 0.68, 0.56)     # low saturation: outside the tape's HSV band
N_YARN_SEG = 8


def build_model(rp: RecordingsParams, wp: WarpParams, dictionary: str, marker_ids, rig: Rig = Rig(),
                scene: Scene = Scene()):
    import mujoco

    warp = Warp(wp)
    s = mujoco.MjSpec()
    s.visual.quality.shadowsize = 0
    s.visual.quality.numslices = 12
    s.visual.quality.offsamples = 0
    s.visual.global_.offwidth = max(rp.width, 640)
    s.visual.global_.offheight = max(rp.height, 480)
    s.visual.headlight.ambient = [0.5, 0.5, 0.5]
    s.visual.headlight.diffuse = [0.55, 0.55, 0.55]
    s.visual.headlight.specular = [0.05, 0.05, 0.05]
    G = mujoco.mjtGeom
    wb = s.worldbody

    def box(body, size, pos, rgb, **kw):
        return body.add_geom(type=G.mjGEOM_BOX, size=size, pos=pos, rgba=[*rgb, 1], contype=0, conaffinity=0, **kw)

    fw, fh = wp.frame_width_m, wp.frame_height_m
    box(wb, [0.6, 0.5, 0.01], [0, 0, -0.011], (0.78, 0.78, 0.76))               # table
    box(wb, [fw / 2, fh / 2, 0.001], [0, 0, -0.001], (0.22, 0.25, 0.30))        # loom board
    bar = 0.012
    for sx in (-1, 1):                                                          # frame bars (grey-brown, unsaturated)
        box(wb, [bar / 2, fh / 2 + bar, 0.006], [sx * (fw / 2 + bar / 2), 0, 0.005], (0.42, 0.40, 0.37))
    for sy in (-1, 1):
        box(wb, [fw / 2 + bar, bar / 2, 0.006], [0, sy * (fh / 2 + bar / 2), 0.005], (0.42, 0.40, 0.37))
    for x in warp.thread_x_m:                                                   # white warp threads
        wb.add_geom(type=G.mjGEOM_CAPSULE, fromto=[x, -fh / 2, scene.thread_z, x, fh / 2, scene.thread_z],
                    size=[scene.thread_radius, 0, 0], rgba=[0.97, 0.97, 0.95, 1], contype=0, conaffinity=0)
    x0, x1 = warp.thread_x_m.min() - 0.004, warp.thread_x_m.max() + 0.004
    y_pile = warp.from_norm(0.5, wp.knot_row_y + 0.07)[1]                      # previous rows: red pile toward the weaver
    box(wb, [(x1 - x0) / 2, (y_pile + fh / 2) / 2, 0.003], [(x0 + x1) / 2, (y_pile - fh / 2) / 2, 0.006], YARN_RGB)
    y_tuft = warp.from_norm(0.5, wp.knot_row_y + 0.035)[1]
    for i, c in enumerate(warp.pair_centres_m):                                # knots of this row, shown once tied
        box(wb, [wp.thread_gap_m / 2 + 0.002, 0.006, 0.003], [c, y_tuft, -0.5], YARN_RGB, name=f"tuft{i}")

    # the hook (a mocap body; tip at its origin, shaft along +x toward the handle)
    for k, mid in enumerate(marker_ids):
        t = s.add_texture(name=f"aruco{mid}", type=mujoco.mjtTexture.mjTEXTURE_2D)
        img = marker_image(dictionary, mid, rig)
        t.width, t.height, t.nchannel = img.shape[1], img.shape[0], 3
        t.data = img.tobytes()
        m = s.add_material(name=f"aruco{mid}", specular=0.1)
        m.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = f"aruco{mid}"
    hook = wb.add_body(name="hook", mocap=True)
    steel, plastic = (0.62, 0.64, 0.68), (0.15, 0.30, 0.32)
    hook.add_geom(type=G.mjGEOM_CAPSULE, fromto=[0.002, 0, 0, rig.shaft_length, 0, 0], size=[rig.shaft_radius, 0, 0],
                  rgba=[*steel, 1], contype=0, conaffinity=0)
    hook.add_geom(type=G.mjGEOM_CAPSULE, fromto=[0, 0, 0, 0.004, 0, 0.002], size=[0.0018, 0, 0],
                  rgba=[*steel, 1], contype=0, conaffinity=0)                    # the hook's barb
    hook.add_geom(type=G.mjGEOM_CAPSULE, fromto=[rig.shaft_length, 0, 0, rig.shaft_length + rig.handle_length, 0, 0],
                  size=[rig.handle_radius, 0, 0], rgba=[*plastic, 1], contype=0, conaffinity=0)
    hook.add_geom(type=G.mjGEOM_CYLINDER, fromto=[rig.tape[0], 0, 0, rig.tape[1], 0, 0], size=[rig.shaft_radius + 0.0004, 0, 0],
                  rgba=[*TAPE_RGB, 1], contype=0, conaffinity=0)
    fx = 0.5 * (rig.fin_span[0] + rig.fin_span[1])
    for k, mid in enumerate(marker_ids):
        a, r, n = _fin_frame(rig, k)
        R = np.stack([a, r, n], axis=1)  # geom x = shaft, y = radial, z = fin normal
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, R.ravel())
        rc = rig.shaft_radius + 0.5 * rig.fin_height
        hook.add_geom(type=G.mjGEOM_BOX, size=[(rig.fin_span[1] - rig.fin_span[0]) / 2, rig.fin_height / 2, rig.fin_thickness / 2],
                      pos=list(fx * a + rc * r), quat=list(quat), rgba=[0.93, 0.93, 0.90, 1], contype=0, conaffinity=0)
        hook.add_geom(type=G.mjGEOM_BOX, size=[rig.marker_side / 2, rig.marker_side / 2, 0.0001],
                      pos=list(_marker_centre(rig, k)), quat=list(quat), material=f"aruco{mid}", rgba=[1, 1, 1, 1],
                      contype=0, conaffinity=0)

    # hands: capsule segments whose ends are set per frame, and a palm per hand
    def segment(name, radius, rgb):
        b = wb.add_body(name=name, mocap=True)
        b.add_geom(name=name, type=G.mjGEOM_CAPSULE, size=[radius, 0.01, 0], rgba=[*rgb, 1], contype=0, conaffinity=0)

    for name in ("r_index", "r_thumb", "r_middle", "l_index", "l_thumb", "l_middle", "l_ring"):
        segment(name, 0.0075, SKIN_RGB)
    for i in range(N_YARN_SEG):
        segment(f"yarn{i}", 0.0018, YARN_RGB)
    for name, size in (("r_palm", [0.040, 0.030, 0.017]), ("l_palm", [0.036, 0.034, 0.016])):
        b = wb.add_body(name=name, mocap=True)
        b.add_geom(type=G.mjGEOM_ELLIPSOID, size=size, rgba=[*SKIN_RGB, 1], contype=0, conaffinity=0)
    cam = Camera(rp.width, rp.height, scene)
    wb.add_camera(name="overhead", pos=[0, 0, scene.camera_height], fovy=cam.fovy_deg)
    # lit by the headlight only (a lamp beside the overhead camera): a second light costs ~50% render time
    return s.compile()


# ---------------------------------------------------------------------------------------------
# Human-like motion
# ---------------------------------------------------------------------------------------------


def _min_jerk(t):
    t = np.clip(t, 0.0, 1.0)
    return t ** 3 * (10 - 15 * t + 6 * t ** 2)


def _path(points: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Catmull-Rom spline through ``points`` (k, 3), sampled at arc-length fractions ``s``."""
    P = np.vstack([points[:1], points, points[-1:]])
    dense = []
    for i in range(1, len(P) - 2):
        p0, p1, p2, p3 = P[i - 1], P[i], P[i + 1], P[i + 2]
        t = np.linspace(0, 1, 16, endpoint=False)[:, None]
        dense.append(0.5 * (2 * p1 + (-p0 + p2) * t + (2 * p0 - 5 * p1 + 4 * p2 - p3) * t ** 2 + (-p0 + 3 * p1 - 3 * p2 + p3) * t ** 3))
    dense.append(P[-2][None])
    D = np.vstack(dense)
    L = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(D, axis=0), axis=1))])
    if L[-1] < 1e-9:
        return np.repeat(D[:1], len(s), axis=0)
    return np.stack([np.interp(s * L[-1], L, D[:, j]) for j in range(3)], axis=1)


@dataclass
class Segment:
    label: SubAction
    t0: float
    t1: float
    moves: list = field(default_factory=list)  # (t_start, t_end, via points (k,3), roll_from, roll_to)


class Demonstrator:
    """Generates one clip's timeline and per-frame poses from a random generator."""

    def __init__(self, rp: RecordingsParams, wp: WarpParams, rng: np.random.Generator,
                 human: Human = Human(), scene: Scene = Scene()):
        self.rp, self.wp, self.rng, self.h, self.scene = rp, wp, rng, human, scene
        self.warp = Warp(wp)
        sp = rp.surrogate
        self.tempo = float(np.exp(rng.normal(0, sp.tempo_sigma)))   # < 1: a quick day, > 1: a slow one
        self.y0 = self.warp.knot_row_y_m

    # via points of each sub-action, world metres, relative to the pair being knotted
    def _via(self, a: SubAction, pair: int, cur: np.ndarray) -> list[np.ndarray]:
        w, rng, sg = self.warp, self.rng, self.h.via_sigma_m
        c = w.pair_centres_m[pair]
        g = self.wp.thread_gap_m / 2
        y0, zt = self.y0, self.scene.thread_z
        j = lambda p: np.asarray(p, float) + rng.normal(0, sg, 3) * np.array([1, 1, 0.5])
        approach = np.array([c + g - 0.004, y0 + 0.012, zt + 0.012])
        if a == SubAction.GRASP:
            lift = 0.5 * (cur + approach) + np.array([0, 0, 0.025])
            return [j(lift), j(approach)]
        if a in (SubAction.LOOP_R, SubAction.LOOP_L):
            xs, sgn = (c + g, 1) if a == SubAction.LOOP_R else (c - g, -1)
            loop = [(xs - sgn * 0.004, y0 + 0.010, zt + 0.008), (xs + sgn * 0.006, y0 + 0.004, zt + 0.003),
                    (xs + sgn * 0.006, y0 - 0.006, zt - 0.002), (xs - sgn * 0.003, y0 - 0.009, zt + 0.001),
                    (xs - sgn * 0.006, y0 + 0.001, zt + 0.008), (c, y0 + 0.010, zt + 0.012)]
            return [j(p) for p in loop]
        if a == SubAction.PULL:
            return [j((c, y0 + 0.002, zt + 0.010)), j((c + rng.normal(0, 0.003), y0 - 0.040 + rng.normal(0, 0.006), zt + 0.030))]
        if a == SubAction.BEAT:
            yb = y0 - 0.018
            return [j((c, yb, zt + 0.014)), j((c, yb - 0.002, zt + 0.002)), j((c, yb, zt + 0.012)), j((c, yb - 0.002, zt + 0.002)),
                    j((c, yb + 0.004, zt + 0.015))]
        if a == SubAction.ADVANCE:
            nc = w.pair_centres_m[min(pair + 1, self.wp.n_pairs - 1)]
            nxt = np.array([nc + g - 0.004, y0 + 0.012, zt + 0.012])
            return [j(0.5 * (cur + nxt) + np.array([0, 0, 0.02])), j(nxt)]
        rest = np.array([*w.from_norm(*self.scene.rest_norm), 0.006])
        return [j(cur + np.array([0.01, -0.01, 0.03])), rest + rng.normal(0, 0.003, 3) * np.array([1, 1, 0])]

    def timeline(self) -> tuple[list[Segment], int]:
        """Sub-action segments (seconds) and the knot-start pair for one clip."""
        rng, h, sp = self.rng, self.h, self.rp.surrogate
        med = np.array(h.median_s)
        knot = med[:5].sum() + med[5]
        n_knots = max(1, int(round((self.rp.frames_per_clip / self.rp.fps - med[6] + med[5]) / knot)))
        n_knots = min(n_knots, self.wp.n_pairs)
        pair = int(rng.integers(0, self.wp.n_pairs - n_knots + 1))
        seq = row_sequence(n_knots)
        t = float(rng.uniform(0.0, 0.3))  # the clip starts a moment before the hand reaches the hook
        rest = np.array([*self.warp.from_norm(*self.scene.rest_norm), 0.006])
        cur, roll = rest.copy(), float(rng.uniform(0, 2 * np.pi))
        segs, first = [], True
        i = 0
        while i < len(seq):
            a = seq[i]
            dur = self.tempo * med[a] * float(np.exp(rng.normal(0, h.duration_sigma)))
            seg = Segment(a, t if not first else 0.0, 0.0)
            t_start = t
            via = self._via(a, pair, cur)
            if a in (SubAction.LOOP_R, SubAction.LOOP_L):
                roll_to = roll + math.radians(rng.normal(*h.loop_roll_deg)) * rng.choice([-1, 1])
            else:
                roll_to = roll + rng.normal(0, 0.25)
            if rng.random() < sp.hesitation_prob and len(via) >= 2:  # stop at a via point, then go on
                k = int(rng.integers(1, len(via)))
                pause = h.hesitation_s * float(np.exp(rng.normal(0, 0.4)))
                frac = k / len(via)
                mid_roll = roll + frac * (roll_to - roll)
                seg.moves.append((t_start, t_start + frac * dur, np.vstack([cur, *via[:k]]), roll, mid_roll))
                seg.moves.append((t_start + frac * dur + pause, t_start + dur + pause, np.vstack([via[k - 1], *via[k:]]), mid_roll, roll_to))
                dur += pause
            else:
                seg.moves.append((t_start, t_start + dur, np.vstack([cur, *via]), roll, roll_to))
            t += dur
            seg.t1 = t
            segs.append(seg)
            cur, roll, first = via[-1], roll_to, False
            redo = a in (SubAction.LOOP_R, SubAction.LOOP_L) and rng.random() < sp.redo_loop_prob
            if a == SubAction.ADVANCE:
                pair = min(pair + 1, self.wp.n_pairs - 1)
            if not redo:
                i += 1  # a missed loop is tied again: the same sub-action once more
        return segs, n_knots

    def poses(self, segs: list[Segment], n_frames: int, rate: float | None = None):
        """Per-sample tip position (n, 3), roll (n,), azimuth, elevation and label, sampled at ``rate`` Hz (default fps)."""
        fps = int(rate or self.rp.fps)
        t = np.arange(n_frames) / fps
        tip = np.zeros((n_frames, 3))
        roll = np.zeros(n_frames)
        label = np.zeros(n_frames, dtype=int)
        bounds = np.array([s.t1 for s in segs])
        for k in range(n_frames):
            label[k] = segs[min(int(np.searchsorted(bounds, t[k], side="right")), len(segs) - 1)].label
        # piecewise: hold the end of the last move until the next one starts
        moves = [m for s in segs for m in s.moves]
        p_hold, r_hold = moves[0][2][0], moves[0][3]
        mi = 0
        for k in range(n_frames):
            while mi < len(moves) and t[k] >= moves[mi][1]:
                p_hold, r_hold = moves[mi][2][-1], moves[mi][4]
                mi += 1
            if mi < len(moves) and t[k] >= moves[mi][0]:
                t0, t1, P, r0, r1 = moves[mi]
                sfrac = float(_min_jerk((t[k] - t0) / max(t1 - t0, 1e-6)))
                tip[k] = _path(P, np.array([sfrac]))[0]
                roll[k] = r0 + sfrac * (r1 - r0)
            else:
                tip[k], roll[k] = p_hold, r_hold
        h, rng = self.h, self.rng
        for ax in range(3):  # physiological tremor: two components in the 8-12 Hz band
            for _ in range(2):
                f = rng.uniform(*h.tremor_hz)
                tip[:, ax] += h.tremor_amp_m / math.sqrt(2) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
        tip[:, 2] = np.maximum(tip[:, 2], 0.001)
        # slow drift of the grip angles (a random walk smoothed over ~1 s)
        def drift(mean, sd):
            x = np.cumsum(rng.normal(0, 1, n_frames))
            x = np.convolve(x - x.mean(), np.ones(fps) / fps, mode="same")
            return math.radians(mean) + math.radians(sd) * x / (x.std() + 1e-9)
        az, el = drift(*h.azimuth_deg), drift(*h.elevation_deg)
        return tip, roll, az, el, label

    def occlusion(self, n_frames: int, rate: float | None = None) -> np.ndarray:
        """1 while the index finger lies over the fins (a Poisson process of grip shifts), sampled at ``rate`` Hz."""
        fps, sp = int(rate or self.rp.fps), self.rp.surrogate
        occ = np.zeros(n_frames)
        t = self.rng.exponential(1 / sp.finger_occlusion_rate_hz)
        while t * fps < n_frames:
            d = self.h.occlusion_s * float(np.exp(self.rng.normal(0, 0.5)))
            occ[int(t * fps):int((t + d) * fps) + 1] = 1
            t += d + self.rng.exponential(1 / sp.finger_occlusion_rate_hz)
        # ease the finger in and out over ~0.15 s
        k = max(1, int(0.15 * fps))
        return np.convolve(occ, np.ones(2 * k + 1) / (2 * k + 1), mode="same")


def annotate(labels: np.ndarray, rng: np.random.Generator, jitter: int, segment=None) -> list[tuple[int, int, int]]:
    """Boundary rows (start, end, label) of a per-frame label array, each inner boundary moved by a few frames.

    Human annotators place a boundary within a few frames of where another would (the frame
    where a loop "starts" is a judgement); segments keep at least one frame. ``segment`` (per-frame
    segment ids) keeps a redone loop as its own row (LOOP_R twice), as an annotator would mark it.
    """
    n = len(labels)
    seg = labels if segment is None else np.asarray(segment)
    cuts = [0] + [i for i in range(1, n) if seg[i] != seg[i - 1]] + [n]
    starts = [0]
    for b in cuts[1:-1]:
        nb = b + int(np.clip(np.round(rng.normal(0, jitter / 2)), -jitter, jitter)) if jitter else b
        nb = max(starts[-1] + 1, nb)
        starts.append(nb)
    rows = []
    for i, s in enumerate(starts):
        e = (starts[i + 1] - 1) if i + 1 < len(starts) else n - 1
        e = max(e, s)
        rows.append((s, min(e, n - 1), int(labels[cuts[i]])))
    # a boundary pushed past the next one: keep the rows consistent and inside the clip
    out = []
    for s, e, lab in rows:
        if out and s <= out[-1][1]:
            s = out[-1][1] + 1
        if s <= e and s < n:
            out.append((s, e, lab))
    if out[-1][1] != n - 1:
        out[-1] = (out[-1][0], n - 1, out[-1][2])
    return out


# ---------------------------------------------------------------------------------------------
# Rendering one clip
# ---------------------------------------------------------------------------------------------


def _quat_z_to(d: np.ndarray) -> np.ndarray:
    """Quaternion rotating +z onto unit vector d."""
    z = np.array([0.0, 0.0, 1.0])
    d = d / (np.linalg.norm(d) + 1e-12)
    c = float(z @ d)
    if c < -0.999999:
        return np.array([0.0, 1.0, 0.0, 0.0])
    v = np.cross(z, d)
    q = np.array([1 + c, *v])
    return q / np.linalg.norm(q)


def _hook_rotation(az: float, el: float, roll: float) -> np.ndarray:
    """Body frame of the hook: +x from tip to handle (azimuth az in the table plane, raised by el), rolled."""
    ca, sa, ce, se = math.cos(az), math.sin(az), math.cos(el), math.sin(el)
    Rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    Ry = np.array([[ce, 0, -se], [0, 1, 0], [se, 0, ce]])  # tilts +x upward by el
    cr, sr = math.cos(roll), math.sin(roll)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


class Stage:
    """The composed scene, a renderer and setters for the moving parts (hook, hands, yarn, tufts)."""

    AWAY = np.array([0.05, -0.06, 0.05])  # where the right hand hovers when it does not hold the hook

    def __init__(self, rp: RecordingsParams, wp: WarpParams, dictionary: str, marker_ids,
                 rig: Rig = Rig(), scene: Scene = Scene()):
        import mujoco

        self.mj, self.rp, self.wp, self.rig, self.scene = mujoco, rp, wp, rig, scene
        self.model = build_model(rp, wp, dictionary, marker_ids, rig, scene)
        self.data = mujoco.MjData(self.model)
        self.cam = Camera(rp.width, rp.height, scene)
        self.warp = Warp(wp)
        m = self.model
        self.bid = {m.body(i).name: m.body_mocapid[i] for i in range(m.nbody) if m.body_mocapid[i] >= 0}
        self.gid = {m.geom(i).name: i for i in range(m.ngeom) if m.geom(i).name}
        self.renderer = mujoco.Renderer(m, rp.height, rp.width)

    def _seg(self, nm, a, b):
        m = self.bid[nm]
        self.data.mocap_pos[m] = 0.5 * (a + b)
        self.data.mocap_quat[m] = _quat_z_to(b - a)
        self.model.geom_size[self.gid[nm], 1] = max(0.5 * np.linalg.norm(b - a), 1e-4)

    def pose(self, tip, az, el, roll, held=1.0, finger_over_fins=0.0, left_hand=None, yarn_to=None, tied=()):
        """Place everything for one frame. ``held`` 0..1 blends the right hand from hovering to gripping."""
        rig, d = self.rig, self.data
        tip = np.asarray(tip, dtype=np.float64)
        # a hook lying on the table is nearly flat (4 deg: its handle is thicker than the tip)
        R = _hook_rotation(az, held * el + (1 - held) * math.radians(4.0), roll)
        q = np.zeros(4)
        self.mj.mju_mat2Quat(q, R.ravel())
        d.mocap_pos[self.bid["hook"]], d.mocap_quat[self.bid["hook"]] = tip, q
        ax, up = R[:, 0], np.array([0.0, 0.0, 1.0])
        side = np.cross(up, ax)
        side /= np.linalg.norm(side) + 1e-12
        # right hand: palm over the handle, three fingers pinching the shaft behind the fins;
        # the index finger slides forward over the fins while ``finger_over_fins`` is up
        off = (1 - held) * self.AWAY
        grip = tip + ax * (rig.shaft_length + 0.035) + up * 0.022 + off
        d.mocap_pos[self.bid["r_palm"]], d.mocap_quat[self.bid["r_palm"]] = grip, q
        reach = rig.fin_span[1] + 0.012 - finger_over_fins * (rig.fin_span[1] - rig.fin_span[0] + 0.004)
        base = grip - ax * 0.030 - up * 0.010
        self._seg("r_index", base + side * 0.004, tip + ax * reach + up * (rig.shaft_radius + 0.0085) + side * 0.002 + off)
        self._seg("r_thumb", base - side * 0.012, tip + ax * (rig.fin_span[1] + 0.020) - side * 0.009 + off)
        self._seg("r_middle", base + side * 0.014 - up * 0.005, tip + ax * (rig.shaft_length - 0.002) + side * 0.011 - up * 0.004 + off)
        # left hand (holds the yarn); off the table unless given
        lh = np.array([0.3, -0.3, 0.05]) if left_hand is None else np.asarray(left_hand, dtype=np.float64)
        d.mocap_pos[self.bid["l_palm"]] = lh
        d.mocap_quat[self.bid["l_palm"]] = [math.cos(0.3), 0, 0, math.sin(0.3)]
        for fi, nm in enumerate(("l_index", "l_thumb", "l_middle", "l_ring")):
            ang = math.radians(-10 + 25 * fi)
            dv = np.array([math.cos(ang), math.sin(ang) * 0.6 - 0.3, -0.2])
            self._seg(nm, lh + dv * 0.02, lh + dv * 0.055)
        # yarn: a strand from the left hand's fingers to ``yarn_to`` (hidden under the table if None)
        a0 = lh + np.array([0.04, 0.0, -0.02])
        end = a0 + np.array([0, 0, -1.0]) if yarn_to is None else np.asarray(yarn_to, dtype=np.float64)
        mid = 0.5 * (a0 + end) + np.array([0, -0.01, -0.01])
        ts = np.linspace(0, 1, N_YARN_SEG + 1)[:, None]
        pts = (1 - ts) ** 2 * a0 + 2 * (1 - ts) * ts * mid + ts ** 2 * end
        for i in range(N_YARN_SEG):
            self._seg(f"yarn{i}", pts[i], pts[i + 1])
        for i in range(self.wp.n_pairs):
            self.model.geom_pos[self.gid[f"tuft{i}"], 2] = 0.006 if i in tied else -0.5
        return self.cam.project(tip)

    def render(self) -> np.ndarray:
        """The current frame, BGR uint8 (OpenCV order)."""
        self.mj.mj_forward(self.model, self.data)
        self.renderer.update_scene(self.data, camera="overhead")
        return np.ascontiguousarray(self.renderer.render()[:, :, ::-1])

    def close(self):
        self.renderer.close()


def render_still(p: Params, tip_norm=(0.5, 0.5), tip_z: float = 0.015, az_deg: float = -50.0, el_deg: float = 30.0,
                 roll_deg: float = 0.0, finger_over_fins: float = 0.0, left_hand=None) -> tuple[np.ndarray, np.ndarray]:
    """One frame of the surrogate scene with the hook tip at a known place -> (BGR image, true tip pixel)."""
    st = Stage(p.recordings, p.warp, p.tracking.aruco_dictionary, p.tracking.marker_ids)
    try:
        tip = np.array([*Warp(p.warp).from_norm(*tip_norm), tip_z], dtype=np.float64)
        uv = st.pose(tip, math.radians(az_deg), math.radians(el_deg), math.radians(roll_deg),
                     finger_over_fins=finger_over_fins, left_hand=left_hand)
        return st.render(), uv
    finally:
        st.close()


def render_clip(job: dict) -> dict:
    """Render one clip to ``job['dir']``: video, boundary file, truth sidecar. Returns its paths."""
    p = Params.model_validate(job["params"])
    rp, wp, tp = p.recordings, p.warp, p.tracking
    name, out = job["name"], Path(job["dir"])
    rng = np.random.default_rng(job["seed"])
    human, scene = Human(), Scene()
    demo = Demonstrator(rp, wp, rng, human, scene)
    segs, n_knots = demo.timeline()
    n = int(math.ceil(segs[-1].t1 * rp.fps))
    # motion blur: each frame averages S renders spread over the exposure (see SurrogateParams.blur_samples)
    S = rp.surrogate.blur_samples
    N, rate = n * S, rp.fps * S
    tip, roll, az, el, labels_fine = demo.poses(segs, N, rate)
    labels = labels_fine[np.arange(n) * S + S // 2]  # the label at mid-exposure, like the true tip
    occ = demo.occlusion(N, rate)
    mid = np.arange(n) * S + S // 2  # the sample at mid-exposure: the frame's true tip
    warp = Warp(wp)
    # the pair each segment works on (follows the ADVANCE steps from the first pair), and when each knot is tied
    pair = int(np.argmin(np.abs(warp.pair_centres_m - tip[min(n - 1, int(segs[0].t1 * rp.fps))][0])))
    seg_pair, tied_at = [], {}
    for s in segs:
        seg_pair.append(pair)
        if s.label == SubAction.PULL:
            tied_at.setdefault(pair, s.t1)
        if s.label == SubAction.ADVANCE:
            pair = min(pair + 1, wp.n_pairs - 1)
    seg_end = np.array([s.t1 for s in segs])
    t = np.arange(N) / rate
    si_of = np.minimum(np.searchsorted(seg_end, t, side="right"), len(segs) - 1)
    # held: 0 while the hook lies on the table (before the hand takes it, after it puts it down)
    held_raw = np.ones(N)
    for k in range(N):
        sg = segs[si_of[k]]
        if (sg.label == SubAction.GRASP and si_of[k] == 0 and t[k] < sg.t1 * 0.35) or \
                (sg.label == SubAction.RESET and t[k] > sg.t0 + 0.8 * (sg.t1 - sg.t0)):
            held_raw[k] = 0.0
    kk = max(1, int(0.15 * rate))
    held = np.convolve(np.pad(held_raw, kk, mode="edge"), np.ones(2 * kk + 1) / (2 * kk + 1), mode="valid")
    lh_cover = np.random.default_rng(job["seed"] + 7).random(len(segs)) < human.left_hand_tape_cover
    stage = Stage(rp, wp, tp.aruco_dictionary, tp.marker_ids, Rig(), scene)
    truth = np.zeros((n, 2))
    video = out / f"{name}.mp4"
    try:
        with atomic_path(video) as tmp:
            vw = cv2.VideoWriter(str(tmp) + ".mp4", cv2.VideoWriter_fourcc(*"mp4v"), rp.fps, (rp.width, rp.height))
            if not vw.isOpened():
                raise RuntimeError(f"{video}: cv2.VideoWriter could not open an mp4v writer")
            acc = np.zeros((rp.height, rp.width, 3), np.float32)
            for k in range(N):
                sg, pr = segs[si_of[k]], seg_pair[si_of[k]]
                c = warp.pair_centres_m[pr]
                # left hand: holds the yarn left of the pair; pinches the tufts near the tip while pulling / beating
                lh = np.array([c - 0.060, warp.knot_row_y_m - 0.045, 0.030])
                if sg.label in (SubAction.PULL, SubAction.BEAT) and lh_cover[si_of[k]]:
                    f = min(1.0, (t[k] - sg.t0) / max(0.3 * (sg.t1 - sg.t0), 1e-6))
                    lh = (1 - f) * lh + f * (tip[k] + np.array([-0.030, 0.004, 0.028]))
                knot = np.array([c, warp.knot_row_y_m, scene.thread_z])
                yarn_to = tip[k] if sg.label in (SubAction.LOOP_R, SubAction.LOOP_L) else knot
                tied = {i for i, tt in tied_at.items() if t[k] >= tt}
                uv = stage.pose(tip[k], az[k], el[k], roll[k], float(held[k]), float(occ[k]), lh, yarn_to, tied)
                if k % S == S // 2:
                    truth[k // S] = uv
                if S == 1:
                    vw.write(stage.render())
                    continue
                acc += stage.render()
                if k % S == S - 1:
                    vw.write(np.round(acc / S).astype(np.uint8))
                    acc[:] = 0
            vw.release()
            os.replace(str(tmp) + ".mp4", tmp)
    finally:
        stage.close()
    rows = annotate(labels, rng, rp.surrogate.annotator_jitter_frames, segment=si_of[mid])
    from rugbot.recordings.labels import write_boundaries
    write_boundaries(out / f"{name}.labels.csv", name, rows)
    tdf = pd.DataFrame({"frame": np.arange(n), "tip_u": truth[:, 0], "tip_v": truth[:, 1],
                        "tip_x_m": tip[mid, 0], "tip_y_m": tip[mid, 1], "tip_z_m": tip[mid, 2], "label": labels,
                        "finger_over_fins": occ[mid]})
    with atomic_path(out / f"{name}.truth.csv") as tmp:
        tdf.to_csv(tmp, index=False, float_format="%.4f")
    return {"name": name, "video": str(video), "labels": str(out / f"{name}.labels.csv"),
            "truth": str(out / f"{name}.truth.csv"), "frames": n, "knots": n_knots}


def surrogate_key(p: Params) -> str:
    """Cache key of a render set: exactly what the pixels depend on."""
    rp = p.recordings.model_dump(mode="json")
    rp = {k: rp[k] for k in ("n_clips", "fps", "frames_per_clip", "width", "height", "surrogate")}
    tp = p.tracking
    return stable_hash({"v": SURROGATE_VERSION, "seed": p.seed, "recordings": rp, "warp": p.warp.model_dump(mode="json"),
                        "markers": [tp.aruco_dictionary, list(tp.marker_ids)],
                        "physics": [asdict(Rig()), asdict(Scene()), asdict(Human())]})

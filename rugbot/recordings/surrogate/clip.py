"""One surrogate clip, rendered: video, boundary file, truth sidecar; and the calibration of the set-up.

What a clip writes (all atomically, in the cache):

* ``<clip>.mp4`` -- the video (mp4v, ``recordings.fps``), read back with ``cv2.VideoCapture``;
* ``<clip>.labels.csv`` -- the boundary file (clip, start_frame, end_frame, label) that an
  annotator would write: the true timeline with a few frames of boundary jitter;
* ``<clip>.truth.csv`` -- the rendered tip pixel per frame, used ONLY to measure tracker error;
* ``calibration.json`` (one per render set) -- the warp-frame box in pixels and the rig geometry
  (where the tip lies relative to each marker and to the tape), exactly what a user measures
  once for their own set-up.
"""
from __future__ import annotations

import math
import os
from dataclasses import asdict, replace
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from rugbot.cache import atomic_path
from rugbot.knot import knot_of
from rugbot.params import Params, RecordingsParams, WarpParams, stable_hash
from rugbot.recordings.labels import write_boundaries
from rugbot.recordings.surrogate.annotator import annotate
from rugbot.recordings.surrogate.motion import Demonstrator, Human
from rugbot.recordings.surrogate.rig import Rig, tip_in_marker
from rugbot.recordings.surrogate.scene import Scene
from rugbot.recordings.surrogate.stage import Stage
from rugbot.taxonomy import SubAction
from rugbot.warp import Warp

SURROGATE_VERSION = 5  # bump when the rendering code changes in a way that changes the pixels (5: the knot of rugbot.knot)


def calibration(rp: RecordingsParams, wp: WarpParams, dictionary: str, marker_ids, rig: Rig = Rig(),
                scene: Scene = Scene(), human: Human = Human()) -> dict:
    """The calibration file a user would write for this set-up (see :mod:`rugbot.tracking.calibration`)."""
    cam = scene.camera(rp)
    w, h = wp.frame_width_m / 2, wp.frame_height_m / 2
    corners = cam.project(np.array([[-w, h, 0], [w, h, 0], [w, -h, 0], [-w, -h, 0]]))
    px_per_m = cam.f_px / scene.camera_height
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
    """Render one clip to ``job['dir']``: video, boundary file, truth sidecar. Returns its paths.

    ``job['render']``: ``composite`` (the default: :meth:`Stage.render`) or ``whole``
    (:meth:`Stage.render_whole`, one pass over every geom: the same bytes, slower; the reference
    of ``benchmarks/surrogate_render.py``)."""
    p = Params.model_validate(job["params"])
    rp, wp, tp = p.recordings, p.warp, p.tracking
    name, out = job["name"], Path(job["dir"])
    rng = np.random.default_rng(job["seed"])
    human, scene = human_of(job.get("human")), Scene()
    demo = Demonstrator(rp, wp, rng, human, scene, knot=knot_of(p), index=int(job.get("index", 0)),
                        start=p.assumptions.start_pair)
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
    seg_pair = [s.pair for s in segs]               # the pair each segment works on
    tied_at = {}                                    # when each knot is tied (its PULL ends)
    for s in segs:
        if s.label == SubAction.PULL:
            tied_at.setdefault(s.pair, s.t1)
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
    how = job.get("render", "composite")
    if how not in ("composite", "whole"):
        raise ValueError(f"render: {how!r} is not one of composite, whole")
    stage = Stage(rp, wp, tp.aruco_dictionary, tp.marker_ids, Rig(), scene)
    render = stage.render if how == "composite" else stage.render_whole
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
                    vw.write(render())
                    continue
                cv2.accumulate(render(), acc)     # acc += frame, exact in float32
                if k % S == S - 1:
                    vw.write(np.round(acc / S).astype(np.uint8))
                    acc[:] = 0
            vw.release()
            os.replace(str(tmp) + ".mp4", tmp)
    finally:
        stage.close()
    rows = annotate(labels, rng, rp.surrogate.annotator_jitter_frames, segment=si_of[mid])
    write_boundaries(out / f"{name}.labels.csv", name, rows)
    tdf = pd.DataFrame({"frame": np.arange(n), "tip_u": truth[:, 0], "tip_v": truth[:, 1],
                        "tip_x_m": tip[mid, 0], "tip_y_m": tip[mid, 1], "tip_z_m": tip[mid, 2], "label": labels,
                        "finger_over_fins": occ[mid]})
    with atomic_path(out / f"{name}.truth.csv") as tmp:
        tdf.to_csv(tmp, index=False, float_format="%.4f")
    return {"name": name, "video": str(video), "labels": str(out / f"{name}.labels.csv"),
            "truth": str(out / f"{name}.truth.csv"), "frames": n, "knots": n_knots}


def human_of(overrides: dict | None) -> Human:
    """The demonstrator's style: :class:`Human`'s defaults (the first person) with ``overrides``."""
    if not overrides:
        return Human()
    return replace(Human(), **{k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()})


def second_human(sd) -> dict:
    """:class:`Human` overrides of the second demonstrator (``params.beyond.second_demonstrator``):
    every sub-action ``tempo`` times as long, ``via_scatter``, and for a left hand the handle's
    direction mirrored across the warp's vertical (azimuth a -> 180 deg - a)."""
    h = Human()
    out = {"median_s": [round(x * sd.tempo, 6) for x in h.median_s], "via_scatter": sd.via_scatter}
    if sd.handed == "left":
        out["azimuth_deg"] = [-180.0 - h.azimuth_deg[0], h.azimuth_deg[1]]
    return out


def surrogate_key(p: Params, human: dict | None = None) -> str:
    """Cache key of a render set: exactly what the pixels depend on. Not the number of clips: clip i
    is the same clip in a set of any size (its seed and start pair depend on i alone)."""
    rp = p.recordings.model_dump(mode="json")
    rp = {k: rp[k] for k in ("fps", "frames_per_clip", "width", "height", "surrogate")}
    changed = p.assumptions.changed("start_pair")          # the knot's key covers assumptions.loops
    tp = p.tracking
    return stable_hash({"v": SURROGATE_VERSION, "seed": p.seed, "recordings": rp, "warp": p.warp.model_dump(mode="json"),
                        "markers": [tp.aruco_dictionary, list(tp.marker_ids)],
                        "physics": [asdict(Rig()), asdict(Scene()), asdict(human_of(human))], "knot": knot_of(p).key(p.warp),
                        **({"assumptions": changed} if changed else {})})

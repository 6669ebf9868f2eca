"""Figures of the simulator: Figure 5 (rendered headless) and a feature trace with its labels.

Rendering replays recorded postures (``Episode.qpos``) -- nothing is re-simulated -- and draws
the scripted yarn (:mod:`rugbot.sim.yarn`) into the scene. Under OSMesa the full SO-101 meshes
render at a few frames per second, so Figure 5 renders just five images.
"""
from __future__ import annotations

import matplotlib.pyplot as plt
import mujoco  # the backend is chosen by rugbot.gl.headless(), which importing rugbot runs
import numpy as np
from matplotlib.patches import Patch, Rectangle

from rugbot.features import FEATURE_NAMES
from rugbot.sequences import runs_of
from rugbot.sim import yarn
from rugbot.sim.episode import Context, Episode
from rugbot.taxonomy import ABBREVS, COLOURS, NAMES, SubAction

YARN_RGBA = np.array([0.80, 0.08, 0.10, 1.0], dtype=np.float32)


def frame_state(ep: Episode, frame: int) -> tuple[int, float]:
    """(segment index, phase 0..1 within it) of a frame."""
    seg = ep.segment_of_frame()[frame]
    start = sum(s.frames for s in ep.segments[:seg])
    return int(seg), (frame - start + 1) / ep.segments[seg].frames


def find_frame(ep: Episode, label: SubAction, phase: float, occurrence: int = 0) -> int:
    """The frame at ``phase`` of the ``occurrence``-th segment labelled ``label``."""
    starts = np.cumsum([0] + [s.frames for s in ep.segments])
    hits = [i for i, s in enumerate(ep.segments) if s.label == label]
    i = hits[min(occurrence, len(hits) - 1)]
    return int(starts[i] + min(ep.segments[i].frames - 1, round(phase * ep.segments[i].frames)))


def yarn_polylines(ctx: Context, ep: Episode, frame: int) -> list[np.ndarray]:
    """All yarn visible at ``frame``: finished knots of this episode and the active one."""
    w = ctx.scene.warp
    g2, yk, zw = w.p.thread_gap_m / 2, w.knot_row_y_m, ctx.scene.warp_z
    seg_i, phase = frame_state(ep, frame)
    lines = []
    for i, s in enumerate(ep.segments[:seg_i]):      # knots whose PULL is over
        if s.label == SubAction.PULL:
            lines += yarn.knot(float(w.pair_centres_m[s.pair]), g2, yk, zw)
    cur = ep.segments[seg_i]
    if cur.label in (SubAction.GRASP, SubAction.LOOP_R, SubAction.LOOP_L, SubAction.PULL):
        lines += yarn.polylines(cur.label, phase, float(w.pair_centres_m[cur.pair]), g2, yk, zw,
                                ep.tip[frame], ep.jaw[frame])
    return lines


def _add_polylines(scn: mujoco.MjvScene, lines, radius=yarn.YARN_RADIUS, rgba=YARN_RGBA):
    for pts in lines:
        for a, b in zip(pts[:-1], pts[1:]):
            if scn.ngeom >= scn.maxgeom or np.linalg.norm(b - a) < 1e-6:
                continue
            g = scn.geoms[scn.ngeom]
            mujoco.mjv_initGeom(g, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), np.eye(3).ravel(), rgba)
            mujoco.mjv_connector(g, mujoco.mjtGeom.mjGEOM_CAPSULE, radius, a.astype(np.float64), b.astype(np.float64))
            scn.ngeom += 1


class Renderer:
    """Headless renderer of one episode's frames (one OpenGL context)."""

    def __init__(self, ctx: Context, width: int, height: int):
        self.ctx = ctx
        self.data = mujoco.MjData(ctx.scene.model)
        self.r = mujoco.Renderer(ctx.scene.model, height=height, width=width, max_geom=4000)
        self.opt = mujoco.MjvOption()
        self.shadows = True   # the figures' lit view; rugbot.sim.video renders as the clips are lit (no shadow)

    def close(self):
        self.r.close()

    def frame(self, ep: Episode, frame: int, camera="wide", yarn_on: bool = True) -> np.ndarray:
        m, d = self.ctx.scene.model, self.data
        d.qpos[:] = ep.qpos[frame]
        mujoco.mj_forward(m, d)
        self.r.update_scene(d, camera=camera, scene_option=self.opt)
        self.r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.shadows
        if yarn_on:
            _add_polylines(self.r.scene, yarn_polylines(self.ctx, ep, frame))
        return self.r.render().copy()


def closeup_camera(lookat, distance=0.07, azimuth=-68.0, elevation=-33.0) -> mujoco.MjvCamera:
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance, cam.azimuth, cam.elevation = distance, azimuth, elevation
    return cam


def figure5(ctx: Context, ep: Episode, width: int = 640, height: int = 480):
    """Figure 5: wide view, the overhead camera's view, and close-ups of the hook at the threads."""
    w = ctx.scene.warp
    yk, zw = w.knot_row_y_m, ctx.scene.warp_z
    f_wide = find_frame(ep, SubAction.LOOP_R, 0.56)
    f_lr = find_frame(ep, SubAction.LOOP_R, 0.56, occurrence=1)
    f_ll = find_frame(ep, SubAction.LOOP_L, 0.50, occurrence=1)
    f_pl = find_frame(ep, SubAction.PULL, 0.75, occurrence=1)
    rend = Renderer(ctx, width, height)
    try:
        wide = rend.frame(ep, f_wide, "wide")
        over = rend.frame(ep, f_wide, "overhead")
        close = []
        for f, lab in ((f_lr, "LOOP_R"), (f_ll, "LOOP_L"), (f_pl, "PULL")):
            seg = ep.segments[frame_state(ep, f)[0]]
            c = float(w.pair_centres_m[seg.pair])
            dx = {"LOOP_R": 0.5, "LOOP_L": -0.5, "PULL": 0.0}[lab] * w.p.thread_gap_m
            look = np.array([c + dx, yk - (0.012 if lab == "PULL" else 0.0), zw + 0.003])
            close.append((rend.frame(ep, f, closeup_camera(look)), lab, f))
    finally:
        rend.close()

    # Where the features say the hook tip is, drawn on the overhead image (a projection check).
    sc = ctx.scene
    sx, sy = width / sc.camera.width, height / sc.camera.height
    u, v = sc.camera.project(ep.tip[f_wide]) * [sx, sy]
    u0, v0, u1, v1 = np.array(sc.box_px) * [sx, sy, sx, sy]

    fig = plt.figure(figsize=(12, 7.3))
    gs = fig.add_gridspec(2, 6, height_ratios=[1.0, 0.74], hspace=0.16, wspace=0.06, bottom=0.07, top=0.89)
    ax = fig.add_subplot(gs[0, 0:3])
    ax.imshow(wide)
    ax.set_title(f"Wide view: SO-101 at the warp\n(LOOP_R, frame {f_wide})", fontsize=10)
    ax = fig.add_subplot(gs[0, 3:6])
    ax.imshow(over)
    ax.add_patch(Rectangle((u0, v0), u1 - u0, v1 - v0, fill=False, ec="#00c8ff", lw=1.2, ls="--"))
    ax.plot([u], [v], marker="+", ms=14, mew=1.8, color="#00ff66")
    ax.set_title("Overhead camera (the features' view):\nwarp box dashed, projected hook tip green +", fontsize=10)
    for k, (img, lab, f) in enumerate(close):
        ax = fig.add_subplot(gs[1, 2 * k:2 * k + 2])
        ax.imshow(img)
        ax.set_title(f"Close-up: {lab} (frame {f})", fontsize=10)
    for a in fig.axes:
        a.set_xticks([])
        a.set_yticks([])
    fig.suptitle(f"MuJoCo simulation (episode {ep.index}, {len(ep.table)} frames): SO-101 + hook end-effector, "
                 "warp frame and scripted yarn", fontsize=11, y=0.995)
    fig.text(0.5, 0.03, "Close-ups look from beyond the warp toward the weaver (the weaver's right is on the image left); "
             "previous rows of pile lie below the knot row.", ha="center", fontsize=8.5, color="0.3")
    return fig


def trace_figure(ep: Episode, title: str = ""):
    """The 13 features of one episode over time, with the FSM label as a colour band."""
    t = ep.table
    lab = t["label"].to_numpy()
    x = np.arange(len(t))
    groups = [("hook position", ["hook_x", "hook_y"]), ("hook velocity", ["hook_vx", "hook_vy"]),
              ("hook orientation", ["hook_dx", "hook_dy"]), ("engaged / gripper", ["hook_engaged", "gripper_open"]),
              ("arm joints (rad)", [n for n in FEATURE_NAMES if n.startswith("j")])]
    fig, axes = plt.subplots(len(groups) + 1, 1, figsize=(13.5, 8.5), sharex=True,
                             gridspec_kw={"height_ratios": [0.35] + [1] * len(groups)})
    band = axes[0]
    starts, ends, labels = runs_of(lab)
    for a, b, c in zip(starts, ends, labels):
        band.axvspan(a - 0.5, b - 0.5, color=COLOURS[c], lw=0)
        if b - a > 12:
            band.text((a + b) / 2, 0.5, ABBREVS[c], ha="center", va="center", fontsize=7, color="white")
    band.set_yticks([])
    band.set_ylabel("label", rotation=0, ha="right", va="center")
    for ax, (name, cols) in zip(axes[1:], groups):
        for col in cols:
            ax.plot(x, t[col].to_numpy(), lw=0.9, label=col)
        ax.set_ylabel(name, fontsize=8)
        # beside the panel, not over its curves
        ax.legend(loc="upper left", bbox_to_anchor=(1.005, 1.0), fontsize=7, frameon=False, borderaxespad=0)
        for a in starts[1:]:
            ax.axvline(a - 0.5, color="0.85", lw=0.5, zorder=0)
    axes[-1].set_xlabel("frame (20 fps)")
    axes[-1].set_xlim(-0.5, len(t) - 0.5)
    handles = [Patch(color=COLOURS[i], label=NAMES[i]) for i in range(len(NAMES))]
    fig.legend(handles=handles, loc="upper center", ncol=7, fontsize=8, frameon=False, bbox_to_anchor=(0.5, 1.0))
    fig.suptitle(title or f"Synthetic episode {ep.index}: the 13 features and their FSM labels", y=1.03, fontsize=11)
    fig.tight_layout()
    return fig

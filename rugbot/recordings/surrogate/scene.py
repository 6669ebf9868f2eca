"""The surrogate's recording set-up: an overhead phone camera over a tabletop loom, composed with MjSpec (no robot).

The warp comes from ``params.warp`` (:class:`rugbot.warp.Warp`), shared with the simulator; the
rest -- the board, the frame bars, the red pile of earlier rows, the tufts that appear as knots
are tied, the hook with its fins, markers and tape, the two hands and the yarn -- is added in
code. Everything moving is a mocap body that :class:`rugbot.recordings.surrogate.stage.Stage`
places per frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rugbot.camera import Pinhole
from rugbot.params import RecordingsParams, WarpParams
from rugbot.recordings.surrogate.rig import Rig, _fin_frame, _marker_centre, marker_image
from rugbot.warp import Warp


@dataclass(frozen=True)
class Scene:
    """Camera and table. The camera looks straight down, like the paper's fixed overhead camera."""

    camera_height: float = 0.40    # a phone on a stand 40 cm above the loom
    view_height: float = 0.30      # visible table height: the 0.20 m frame plus the hand's rest area
    thread_radius: float = 0.0008  # cotton warp thread, 1.6 mm thick
    thread_z: float = 0.004        # threads stretched 4 mm above the board

    @property
    def fovy_deg(self) -> float:
        return math.degrees(2 * math.atan(0.5 * self.view_height / self.camera_height))

    def camera(self, rp: RecordingsParams) -> Pinhole:
        """The overhead camera (the one pinhole model of :mod:`rugbot.camera`)."""
        return Pinhole.overhead(self.camera_height, self.fovy_deg, rp.width, rp.height)


TAPE_RGB = (1.0, 0.42, 0.05)      # orange PVC electrical tape
YARN_RGB = (0.72, 0.06, 0.08)     # red rug wool (hue ~0: outside the tape's HSV band)
SKIN_RGB = (0.86, 0.68, 0.56)     # low saturation: outside the tape's HSV band
N_YARN_SEG = 8


# The lamp beside the overhead camera: the headlight alone (no light of the model's own, no shadow).
# The sim's rendered frames for notebook 12 are lit the same way (rugbot.sim.video).
HEADLIGHT = {"ambient": (0.5, 0.5, 0.5), "diffuse": (0.55, 0.55, 0.55), "specular": (0.05, 0.05, 0.05)}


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
    for k, v in HEADLIGHT.items():
        setattr(s.visual.headlight, k, list(v))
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
    wb.add_camera(name="overhead", pos=[0, 0, scene.camera_height], fovy=scene.fovy_deg)
    # lit by the headlight only (a lamp beside the overhead camera): a second light costs ~50% render time
    return s.compile()

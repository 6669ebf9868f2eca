"""The stage: the composed surrogate scene, a renderer, and setters for what moves (hook, hands, yarn, tufts).

Rendering composites (:meth:`Stage.render`): the still part of the scene (table, board, frame,
warp threads, pile, tufts) is rendered once with its depth and kept until it changes (a tuft
appears when its knot is tied); each frame renders only the moving parts (hook, hands, yarn) and
keeps their pixels where they lie in front of the still scene's depth -- within their projected
bounding box. Every geom is opaque and lit by the headlight alone, so a pixel's colour is that of
its nearest fragment whichever pass drew it: the frame is bitwise :meth:`Stage.render_whole`'s
(tests compare them, and with ``mujoco.Renderer``). Why: most of a whole render is the still
geoms, a paper-profile clip renders 3 times a frame for its motion blur, and rendering is most of
the recordings stage (``benchmarks/tracking_throughput.py`` times rendering against tracking;
``benchmarks/surrogate_render.py`` composited against whole renders).
"""
from __future__ import annotations

import math

import numpy as np

from rugbot.params import RecordingsParams, WarpParams
from rugbot.recordings.surrogate.rig import Rig
from rugbot.recordings.surrogate.scene import N_YARN_SEG, Scene, build_model
from rugbot.warp import Warp


def _quat_z_to(d: np.ndarray) -> np.ndarray:
    """Quaternion rotating +z onto unit vector d: (1 + z.d, z x d), normalised.

    z.d and z x d are written out term by term as numpy's dot and cross compute them for
    z = (0, 0, 1), so the result is bitwise theirs (tests check it) without ``np.cross``'s
    overhead on 3-vectors; a clip calls it 15 times a render."""
    d = d / (np.linalg.norm(d) + 1e-12)
    if d[2] < -0.999999:
        return np.array([0.0, 1.0, 0.0, 0.0])
    q = np.array([1 + float(d[2]), *_z_cross(d)])
    return q / np.linalg.norm(q)


def _z_cross(v: np.ndarray) -> list[float]:
    """(0, 0, 1) x v, term by term as ``np.cross`` computes it (bitwise the same, without its
    array machinery)."""
    v0, v1, v2 = v.tolist()
    return [0.0 * v2 - 1.0 * v1, 1.0 * v0 - 0.0 * v2, 0.0 * v1 - 0.0 * v0]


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
    STILL, MOVING = 0, 1                   # geom groups (both shown by MuJoCo's default options)
    MARGIN_PX = 3                          # around the moving geoms' projected box (rasterisation and rounding)

    def __init__(self, rp: RecordingsParams, wp: WarpParams, dictionary: str, marker_ids,
                 rig: Rig = Rig(), scene: Scene = Scene()):
        import mujoco

        self.mj, self.rp, self.wp, self.rig, self.scene = mujoco, rp, wp, rig, scene
        self.model = build_model(rp, wp, dictionary, marker_ids, rig, scene)
        self.data = mujoco.MjData(self.model)
        self.cam = scene.camera(rp)
        self.warp = Warp(wp)
        m = self.model
        self.bid = {m.body(i).name: m.body_mocapid[i] for i in range(m.nbody) if m.body_mocapid[i] >= 0}
        self.gid = {m.geom(i).name: i for i in range(m.ngeom) if m.geom(i).name}
        # still geoms (the world body's) in group STILL, moving ones (mocap bodies) in group MOVING
        self.still = np.asarray(m.geom_bodyid) == 0
        m.geom_group[:] = np.where(self.still, self.STILL, self.MOVING)
        self.opt = {}
        for name, groups in (("whole", (self.STILL, self.MOVING)), ("still", (self.STILL,)), ("moving", (self.MOVING,))):
            o = mujoco.MjvOption()
            o.geomgroup[:] = 0
            o.geomgroup[list(groups)] = 1
            self.opt[name] = o
        W, H = rp.width, rp.height
        self.gl = mujoco.GLContext(W, H)
        self.gl.make_current()
        self.con = mujoco.MjrContext(m, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self.con)
        self.con.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR   # depth read back: 0 far, larger nearer
        self.scn = mujoco.MjvScene(m, maxgeom=10000)
        self.camera = mujoco.MjvCamera()
        self.camera.type, self.camera.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, m.camera("overhead").id
        self.rect = mujoco.MjrRect(0, 0, W, H)
        self._rgb, self._depth = np.empty((H, W, 3), np.uint8), np.empty((H, W), np.float32)
        self._still_key, self._still = None, None      # the still scene's state and its (BGR, depth), top row first
        mv = np.flatnonzero(~self.still)
        A, free = zip(*(_half_extents(int(t)) for t in m.geom_type[mv]))
        self._extents = mv, np.array(A), np.array(free)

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
        side = np.array(_z_cross(ax))                # up x ax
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
        """The current frame, BGR uint8 (OpenCV order), composited (see the module docstring):
        bitwise :meth:`render_whole`, which it is whenever the scene, as it stands now, could not be
        composited exactly (:func:`composites_exactly`)."""
        import cv2
        if not composites_exactly(self.model):
            return self.render_whole()
        mj, m = self.mj, self.model
        mj.mj_forward(m, self.data)
        key = b"".join(a[self.still].tobytes() for a in (m.geom_pos, m.geom_quat, m.geom_size, m.geom_rgba))
        if key != self._still_key:
            self._update("still")
            rgb, depth = self._draw(self.rect)
            self._still, self._still_key = (cv2.cvtColor(cv2.flip(rgb, 0), cv2.COLOR_RGB2BGR), cv2.flip(depth, 0)), key
        bgr, depth = self._still
        out = bgr.copy()
        box = self._moving_box()
        if box is None:
            return out
        self._update("moving")
        x, y, w, h = box
        rgb, dm = self._draw(mj.MjrRect(x, y, w, h))
        rows, cols = slice(self.rp.height - y - h, self.rp.height - y), slice(x, x + w)
        sub = cv2.cvtColor(cv2.flip(rgb, 0), cv2.COLOR_RGB2BGR)
        # the later-drawn fragment wins a tie of depth (MuJoCo's reversed-z test is >=), as the moving geoms did
        near = cv2.compare(cv2.flip(dm, 0), depth[rows, cols], cv2.CMP_GE)
        cv2.copyTo(sub, near, out[rows, cols])     # into the view: OpenCV's masked copy
        return out

    def render_whole(self) -> np.ndarray:
        """The current frame rendered in one pass (every geom), BGR uint8: the reference
        :meth:`render` is checked against. The channel swap is OpenCV's (the same bytes as numpy's
        strided copy ``ascontiguousarray(rgb[:, :, ::-1])``, in one pass)."""
        import cv2
        self.mj.mj_forward(self.model, self.data)
        self._update("whole")
        rgb, _ = self._draw(self.rect, depth=False)
        return cv2.cvtColor(cv2.flip(rgb, 0), cv2.COLOR_RGB2BGR)

    def _update(self, which: str) -> None:
        """The scene to draw: the ``which`` geoms (whole, still, moving) seen by the overhead camera."""
        mj = self.mj
        mj.mjv_updateScene(self.model, self.data, self.opt[which], None, self.camera, mj.mjtCatBit.mjCAT_ALL, self.scn)

    def _draw(self, rect, depth: bool = True):
        """Render the scene over the full view; read back ``rect`` (window coordinates, bottom row
        first): (RGB, depth or None), views of reused buffers."""
        mj = self.mj
        self.gl.make_current()
        mj.mjr_render(self.rect, self.scn, self.con)
        n = rect.width * rect.height
        rgb = self._rgb.reshape(-1)[:3 * n].reshape(rect.height, rect.width, 3)
        d = self._depth.reshape(-1)[:n].reshape(rect.height, rect.width) if depth else None
        mj.mjr_readPixels(rgb, d, rect, self.con)
        return rgb, d

    def _moving_box(self):
        """Window rectangle (x, y from the bottom-left, w, h) holding every pixel of the moving
        geoms (after ``mj_forward``), or None: each lies within its oriented box (half-extents
        :func:`_half_extents` of its size), whose corners project (:class:`rugbot.camera.Pinhole`,
        the camera MuJoCo renders with) around all of it; a geom reaching behind the camera takes
        the frame."""
        mv, A, free = self._extents
        e = np.einsum("nij,nj->ni", A, self.model.geom_size[mv])               # (n, 3) half-extents
        mat = self.data.geom_xmat[mv].reshape(-1, 3, 3).copy()                 # local -> world
        mat[free] = np.eye(3)
        corners = (self.data.geom_xpos[mv][:, None, :] + np.einsum("nij,knj->nki", mat, _CUBE[:, None, :] * e[None])).reshape(-1, 3)
        W, H = self.rp.width, self.rp.height
        depth = -((corners - np.asarray(self.cam.pos)) @ np.asarray(self.cam.xmat))[:, 2]
        if depth.min() <= 1e-3:
            return 0, 0, W, H
        uv = self.cam.project(corners)
        x0 = max(int(math.floor(uv[:, 0].min())) - self.MARGIN_PX, 0)
        x1 = min(int(math.ceil(uv[:, 0].max())) + self.MARGIN_PX + 1, W)
        v0 = max(int(math.floor(uv[:, 1].min())) - self.MARGIN_PX, 0)
        v1 = min(int(math.ceil(uv[:, 1].max())) + self.MARGIN_PX + 1, H)
        if x1 <= x0 or v1 <= v0:
            return None
        return x0, H - v1, x1 - x0, v1 - v0

    def close(self):
        self.gl.make_current()
        self.con.free()
        self.gl.free()


def composites_exactly(model) -> bool:
    """Whether a frame composited from separate still and moving passes is bitwise one pass over
    every geom: each pixel must be its nearest fragment's colour alone. So no light of the model's
    own (only the headlight, which casts no shadow: a hand's shadow on the table would be lost), no
    translucent geom or material (blending reads what lies behind: a half-transparent palm over the
    warp differs in 8,422 pixels, in the tests), no reflective material (MuJoCo mirrors other geoms
    in a reflective plane; this scene has none, so that condition only guards a future one).
    Checked at every render, so a change made while the stage is in use is caught too."""
    return (model.nlight == 0 and bool((model.geom_rgba[:, 3] == 1).all())
            and bool((model.mat_rgba[:, 3] == 1).all()) and bool((model.mat_reflectance == 0).all()))


def _half_extents(geom_type: int) -> tuple[np.ndarray, bool]:
    """(A, free): a geom of this type lies within the box of half-extents ``A @ size`` in its own
    axes (box, ellipsoid: the sizes; capsule: radius, radius, half-length + radius; cylinder:
    radius, radius, half-length; sphere: the radius), or, when ``free``, in the world-aligned
    cube of half-side sum(size) (any other type)."""
    import mujoco

    G = mujoco.mjtGeom
    if geom_type in (G.mjGEOM_BOX, G.mjGEOM_ELLIPSOID):
        return np.eye(3), False
    if geom_type == G.mjGEOM_CAPSULE:
        return np.array([[1.0, 0, 0], [1, 0, 0], [1, 1, 0]]), False
    if geom_type == G.mjGEOM_CYLINDER:
        return np.array([[1.0, 0, 0], [1, 0, 0], [0, 1, 0]]), False
    if geom_type == G.mjGEOM_SPHERE:
        return np.array([[1.0, 0, 0], [1, 0, 0], [1, 0, 0]]), False
    return np.ones((3, 3)), True


_CUBE = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)

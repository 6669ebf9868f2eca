"""Rendered overhead videos of sim episodes, for the vision rows (notebook 12; paper §5.5, third direction).

The paper's third future direction is to render visual frames from the simulator, for a
data-controlled comparison of kinematic and vision features. Here each chosen episode is rendered
from the overhead camera whose projection gives the sim's features (``rugbot.camera``), at the
surrogate clips' resolution (``recordings.width`` x ``recordings.height``), and written as an mp4
through OpenCV like a clip, so the vision code reads sim frames exactly as it reads real ones.

What is rendered (the render budget, ``data_volume.render_episodes`` and ``render_every``, chosen
for time): ``render_episodes`` episodes evenly strided over ``sim.episodes``, every
``render_every``-th frame of each (frame ``f`` is video frame ``f // render_every``).

How it is lit: as the surrogate clips are -- the headlight alone with the clips' lamp values
(``rugbot.recordings.surrogate.scene.HEADLIGHT``), no light of the model's own, no shadow, no
multisampling. So the two domains differ in what is in the picture (an SO-101 holding a hook
against a hand holding an instrumented hook, their warps), not in how the renderer lights it.
It is also much cheaper than the figures' lit, shadowed view (the shadow pass draws the SO-101's
meshes a second time). The clips' motion blur (``recordings.surrogate.blur_samples``)
is a property of their camera and is not reproduced: the sim frames are sharp.

The cache: one sealed mp4 per episode under ``cache_dir("sim_frames")/<key>/``, the key covering
the episodes (the sim dataset's key), the render settings and :data:`RENDER_VERSION`. An entry cut
short or altered fails its seal, is quarantined and rendered again; a killed render leaves no
entry (written atomically), and the episodes already rendered are kept.
"""
from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.cache import atomic_path, cache_dir, check_sealed, data_stage, seal
from rugbot.errors import RugbotError
from rugbot.params import Params, stable_hash
from rugbot.workers import pool_options

RENDER_VERSION = "simvideo-1"


class SimVideoError(RugbotError, RuntimeError):
    """A sim episode could not be rendered; ``str()`` names the episode and why."""


def episode_indices(params: Params) -> np.ndarray:
    """The rendered episodes: ``render_episodes`` indices evenly strided over ``sim.episodes``."""
    from rugbot.vision.frames import strided

    return strided(params.sim.episodes, params.data_volume.render_episodes)


def render_key(params: Params) -> str:
    from rugbot.recordings.surrogate.scene import HEADLIGHT
    from rugbot.sim.table import cache_key

    rp = params.recordings
    return stable_hash({"sim": cache_key(params), "width": rp.width, "height": rp.height, "fps": rp.fps,
                        "every": params.data_volume.render_every, "light": HEADLIGHT, "version": RENDER_VERSION})


def video_path(params: Params, index: int) -> Path:
    from rugbot.sim.table import episode_id

    return cache_dir("sim_frames", render_key(params)) / f"{episode_id(index)}.mp4"


# --------------------------------------------------------------------------------- the camera
def box_px(scene, width: int, height: int) -> tuple[float, float, float, float]:
    """The sim scene's warp-frame box (``scene.box_px``, at the sim camera's resolution) in a
    ``width`` x ``height`` image of the same camera."""
    sx, sy = width / scene.camera.width, height / scene.camera.height
    u0, v0, u1, v1 = scene.box_px
    return u0 * sx, v0 * sy, u1 * sx, v1 * sy


class OverheadCamera:
    """The sim's overhead camera at the clips' resolution, lit as the clips are (see the module docstring)."""

    def __init__(self, params: Params):
        import mujoco

        from rugbot.recordings.surrogate.scene import HEADLIGHT
        from rugbot.sim.episode import Context
        from rugbot.sim.render import Renderer

        self.params = params
        self.ctx = Context(params)          # its own model: the lighting below changes it
        m = self.ctx.scene.model
        m.light_active[:] = 0
        m.vis.quality.offsamples = 0
        m.vis.headlight.active = 1
        for k, v in HEADLIGHT.items():
            getattr(m.vis.headlight, k)[:] = v
        rp = params.recordings
        self.width, self.height = rp.width, rp.height
        self.renderer = Renderer(self.ctx, rp.width, rp.height)
        self.renderer.shadows = False
        self._mujoco = mujoco

    @property
    def camera(self):
        """The overhead :class:`~rugbot.camera.Pinhole` at this resolution (the features' camera, rescaled)."""
        return replace(self.ctx.scene.camera, width=self.width, height=self.height)

    def box_px(self) -> tuple[float, float, float, float]:
        """The warp-frame box in this camera's image (the features' normalisation)."""
        return box_px(self.ctx.scene, self.width, self.height)

    def frame(self, ep, frame: int) -> np.ndarray:
        """RGB uint8 (H, W, 3) of one recorded frame of ``ep``, with its yarn."""
        return self.renderer.frame(ep, frame, "overhead")

    def close(self):
        self.renderer.close()


# --------------------------------------------------------------------------------- rendering
def _write(cam: OverheadCamera, ep, every: int, path: Path) -> int:
    """Render every ``every``-th frame of ``ep`` into the mp4 ``path`` (atomically); the frames written."""
    import cv2

    rp = cam.params.recordings
    n = 0
    with atomic_path(path) as tmp:
        vw = cv2.VideoWriter(str(tmp) + ".mp4", cv2.VideoWriter_fourcc(*"mp4v"), rp.fps, (cam.width, cam.height))
        if not vw.isOpened():
            raise SimVideoError(f"{path}: cv2.VideoWriter could not open an mp4v writer")
        try:
            for f in range(0, len(ep.table), every):
                vw.write(cam.frame(ep, f)[:, :, ::-1])
                n += 1
        finally:
            vw.release()
        os.replace(str(tmp) + ".mp4", tmp)
    seal(path)
    return n


_CAM: OverheadCamera | None = None


def _init(params_json: str):
    global _CAM
    _CAM = OverheadCamera(Params.model_validate_json(params_json))


def _render(index: int) -> int:
    from rugbot.sim.table import replay

    p = _CAM.params
    try:
        ep = replay(p, int(index), _CAM.ctx)
    except Exception as e:   # the one line names the episode; the other episodes go on
        raise SimVideoError(f"sim episode {index}: could not be replayed for rendering ({type(e).__name__}: {e})") from None
    return _write(_CAM, ep, p.data_volume.render_every, video_path(p, index))


def videos(params: Params, progress: bool = True) -> pd.DataFrame:
    """The rendered episodes, one row each: ``episode, video, frames`` (rendered frames), cached.

    Renders what the cache lacks, one episode per worker (``sim.workers``, spawned processes)."""
    from rugbot.progress import bar as tqdm
    from rugbot.sim.table import episode_id

    idx = [int(i) for i in episode_indices(params)]
    with data_stage("sim frames") as stage:
        todo = [i for i in idx if not check_sealed(video_path(params, i), f"rendered sim episode {episode_id(i)}")]
        if todo:
            stage["generated"] = True
            workers = max(1, min(params.sim.workers, len(todo)))
            bar = tqdm(total=len(todo), desc="sim frames rendered", unit="ep", disable=not progress)
            pj = params.model_dump_json()
            if workers == 1:
                global _CAM
                _init(pj)
                try:
                    for i in todo:
                        _render(i)
                        bar.update()
                finally:
                    _CAM.close()
                    _CAM = None      # the renderer and its model are not kept in this process
            else:
                o = pool_options(_init, pj, kind="clips")
                with o["mp_context"].Pool(workers, initializer=o["initializer"], initargs=o["initargs"]) as pool:
                    for _ in pool.imap_unordered(_render, todo, chunksize=1):
                        bar.update()
            bar.close()
    every = params.data_volume.render_every
    return pd.DataFrame({"episode": [episode_id(i) for i in idx], "video": [str(video_path(params, i)) for i in idx],
                         "every": every})


def frame_rows(sim_rows: pd.DataFrame, vids: pd.DataFrame) -> pd.DataFrame:
    """The rendered frames among ``sim_rows`` (frame-table rows of sim episodes), with ``video`` and
    ``video_frame`` (the frame's index in its episode's mp4)."""
    every = dict(zip(vids["episode"], vids["every"]))
    df = sim_rows[sim_rows["episode"].isin(every)].copy()
    k = df["episode"].map(every).to_numpy()
    df = df[df["frame"].to_numpy() % k == 0].copy()
    df["video"] = df["episode"].map(dict(zip(vids["episode"], vids["video"])))
    df["video_frame"] = (df["frame"] // df["episode"].map(every)).astype(int)
    return df

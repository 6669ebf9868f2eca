"""The closed loop's supervisors: open loop, the oracle, and a stored classifier as the knot FSM's sensor
(the policy is in :mod:`rugbot.closed_loop`'s docstring)."""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot.closed_loop.robot import A, SENSORS, Cell, ClosedLoopError, Instance, SensorError, instance_verdict
from rugbot.features import FEATURE_NAMES, ablation_mask
from rugbot.params import Params
from rugbot.windows import Windows, window_index


# ------------------------------------------------------------------------------------- supervisors
class Supervisor:
    """Decides, after each instance's motion, whether the next may start (see the module docstring)."""

    name = "supervisor"

    def begin_episode(self, cell: Cell) -> None:
        pass

    def begin(self, inst: Instance) -> None:
        """A new instance is commanded (a redo when ``inst.attempt`` > 0)."""

    def redo_from_grasp(self, inst: Instance) -> bool:
        """Whether a redo of ``inst`` starts the knot again from GRASP: a PULL that failed may have lost its yarn."""
        return inst.label == A.PULL

    def judge(self, cell: Cell, inst: Instance) -> tuple[bool, int]:
        """(redo?, decision frame) for ``inst``, whose motion is recorded (to wait, it holds the arm: ``cell.hold``)."""
        raise NotImplementedError


class OpenLoop(Supervisor):
    name = "open loop"

    def judge(self, cell, inst):
        return False, inst.motion_end - 1


class Oracle(Supervisor):
    """Ground truth at the end of the motion: redo exactly the instances done wrong."""

    name = "oracle"

    def judge(self, cell, inst):
        inst.end = inst.motion_end - 1
        ok, _, _ = instance_verdict(cell, inst)
        return (not ok), inst.motion_end - 1

    def redo_from_grasp(self, inst):
        return inst.dropped


class Classifier(Supervisor):
    """A stored model's causal classes (raw or FSM-filtered) as the sensor of the knot FSM."""

    def __init__(self, model, width: int, ablation: str, name: str, decoder=None, threshold: float | None = None,
                 wait_frames: int = 10):
        self.model, self.width, self.k = model, int(width), int(width) // 2
        self.mask = ablation_mask(ablation)
        self.name, self.decoder, self.threshold = name, decoder, threshold
        self.wait = self.k + int(wait_frames)
        self.filtered = decoder is not None

    def begin_episode(self, cell):
        self.fed = 0                     # frames whose class is known (fed to the filter)
        self.read = 0                    # frames read so far (checked finite)
        self.alpha = None
        self.reset_at = -1
        self._redo_pending = False
        self.cls = np.zeros(0, np.int64)         # the class of every fed frame
        self.belief = np.zeros((0, 7))           # filter posterior (raw: the model's probabilities)

    def begin(self, inst):
        if self._redo_pending:           # the first frame after a redo decision: the filter starts afresh
            self.reset_at = inst.start
        self._redo_pending = False

    def _read(self, x: np.ndarray, t: int) -> None:
        """Read frames up to t (inclusive), refusing a non-finite one by name."""
        if t < self.read:
            return
        seg = x[self.read:t + 1]
        bad = ~np.isfinite(seg)
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise SensorError(f"{self.name}: frame {self.read + r}: non-finite {FEATURE_NAMES[c]}")
        self.read = t + 1

    def _proba(self, x: np.ndarray, lo: int, hi: int) -> np.ndarray:
        """Model probabilities of the windows centred on frames lo..hi-1, each from frames <= centre + k."""
        n_avail = hi + self.k                    # frames these windows may read
        idx = window_index(np.zeros(n_avail, np.int64), self.width)[lo:hi]
        xs = np.ascontiguousarray(x[:n_avail] * self.mask[None, :], dtype=np.float32)
        ok = np.isfinite(xs[idx]).all(axis=(1, 2))
        out = np.full((hi - lo, 7), np.nan)
        if ok.any():
            out[ok] = self.model.predict_proba(Windows(xs, idx[ok]))
        return out

    def _feed(self, proba: np.ndarray) -> None:
        """Feed the classes of the next frames (in order), restarting the filter at a redo's first frame."""
        if not len(proba):
            return
        start = self.fed
        if self.filtered:
            parts, at = [], 0
            if start <= self.reset_at < start + len(proba):
                cut = self.reset_at - start
                if cut:
                    post, self.alpha = self.decoder.forward(proba[:cut], self.alpha)
                    parts.append(post)
                self.alpha, at = None, cut
            post, self.alpha = self.decoder.forward(proba[at:], self.alpha)
            parts.append(post)
            post = np.vstack(parts)
        else:
            post = proba
        self.belief = np.vstack([self.belief, post])
        self.cls = np.concatenate([self.cls, post.argmax(axis=1)])
        self.fed += len(proba)

    def score(self, inst: Instance, t: int) -> float:
        """Share of the instance's motion frames recognised as its sub-action, known at frame t."""
        known = self.cls[inst.start:min(inst.motion_end, t - self.k + 1)]
        return float((known == int(inst.label)).sum()) / (inst.motion_end - inst.start)

    def judge(self, cell, inst):
        first = inst.motion_end - 1                          # the motion's last frame: the first decision
        x = cell.features()
        self._read(x, first)
        self._feed(self._proba(x, self.fed, first - self.k + 1))
        s = inst.score = self.score(inst, first)
        if self.threshold is not None and s >= self.threshold:
            return False, first
        cell.hold(self.wait)                                 # the arm holds still while the supervisor looks
        x = cell.features()
        last = len(x) - 1
        lo = self.fed
        proba = self._proba(x, lo, last - self.k + 1)
        for t in range(first + 1, last + 1):
            self._read(x, t)
            u = t - self.k                                   # the frame whose class becomes known at t
            if u >= self.fed:
                self._feed(proba[self.fed - lo:u + 1 - lo])
            s = inst.score = self.score(inst, t)
            if self.threshold is not None and s >= self.threshold:
                return False, t
        # not recognised in time: redo (with no threshold -- while one is chosen -- it only keeps the score)
        self._redo_pending = self.threshold is not None
        return self._redo_pending, last


def stored_run(params: Params, frame_table: pd.DataFrame, model: str, sensor: str):
    """The stored mixed ``model`` trained on ``sensor``'s features; ClosedLoopError naming the run if it is not stored."""
    from rugbot import runs

    if sensor not in SENSORS:
        raise ClosedLoopError(f"closed loop: sensor {sensor!r} (allowed: {', '.join(SENSORS)})")
    spec = runs.make_spec(params, frame_table, model, "mixed", SENSORS[sensor])
    r = runs.load(spec)
    if r is None:
        raise ClosedLoopError(f"closed loop: run {spec.label()} ({spec.key}) is not in the run store: "
                              "train it first (grid.run_section(params, frame_table, 'closed_loop'))")
    return r


def classifier(params: Params, frame_table: pd.DataFrame, model: str, sensor: str, filtered: bool,
               decoder=None, threshold: float | None = None) -> Classifier:
    """The classifier supervisor of the mixed ``model`` trained on ``sensor``'s features, from the run
    store; ClosedLoopError naming the run and the features if it is not stored or reads other features."""
    return from_run(stored_run(params, frame_table, model, sensor), sensor, params, decoder if filtered else None, threshold)


def from_run(r, sensor: str, params: Params, decoder=None, threshold: float | None = None) -> Classifier:
    """A classifier supervisor from stored run ``r``, refused when ``r`` reads other features than ``sensor`` gives."""
    from rugbot.annotate import run_label

    s, label = r.spec, run_label(r)
    want = SENSORS.get(sensor)
    if want is None:
        raise ClosedLoopError(f"closed loop: sensor {sensor!r} (allowed: {', '.join(SENSORS)})")
    if s["ablation"] != want:
        have = [f for f, on in zip(FEATURE_NAMES, ablation_mask(s["ablation"])) if on]
        give = [f for f, on in zip(FEATURE_NAMES, ablation_mask(want)) if on]
        raise ClosedLoopError(f"closed loop: run {label} ({r.key[:12]}) was trained on {', '.join(have)}; "
                              f"the {sensor} sensor gives {', '.join(give)}")
    name = f"{s['model']} {'FSM' if decoder is not None else 'raw'} ({sensor})"
    return Classifier(r.model(params.train.eval_batch_size), max(s["width"], 1), s["ablation"], name, decoder,
                      threshold, params.closed_loop.wait_frames)



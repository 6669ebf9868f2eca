"""The surrogate person: the choreography of :mod:`rugbot.knot`, executed by a human hand.

Where the hook goes is the knot's (every point, its phase, its tolerance); this module adds
only how a person moves through it:

* **timing** -- each sub-action lasts a lognormal draw around the person's median (``Human.median_s``),
  scaled by a per-clip tempo; within it the hand reaches each point at the knot's phase of that
  duration along the minimum-jerk path through the points (Flash & Hogan 1985: a quintic
  spline, at rest at both ends) -- the robot follows the same timing in joint space;
* **scatter** -- each point is aimed at and missed by a Gaussian offset of half the point's
  tolerance per axis (a practised hand lands inside the tolerance most of the time; vertical
  scatter is halved because the threads and the board stop the hook);
* **tremor** -- two 8-12 Hz components of 0.3 mm at the tip (physiological tremor);
* **hesitations** and **redone loops** (``recordings.surrogate``): a pause at a point, and a
  loop that missed its thread tied again (the label then repeats);
* the hook's **roll, tilt and azimuth** and the finger that slides over the fins: a right
  hand's grip, never the robot's.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import make_interp_spline

from rugbot.knot import KNOT, Knot, start_pair
from rugbot.params import RecordingsParams, WarpParams
from rugbot.recordings.surrogate.scene import Scene
from rugbot.taxonomy import SubAction, row_sequence
from rugbot.warp import Warp


@dataclass(frozen=True)
class Human:
    """How the demonstrator moves (the person's execution style; the path is the knot's)."""

    # Median duration (s) of each sub-action for a practised weaver (loops slowest: the hook goes
    # around and under a thread; ADVANCE and BEAT quickest). Their scale is set by one fact of
    # §3.2: a clip of 3 knots, with its hesitations and redone loops, lasts about 335 frames at 20 fps.
    # The robot covers the same paths 2.2-3.6x slower (sim.durations_s): a person's hand is faster.
    median_s: tuple[float, ...] = (0.8, 1.05, 1.05, 0.7, 0.6, 0.6, 1.0)  # GR LR LL PL BT AD RS
    duration_sigma: float = 0.25   # lognormal spread of one sub-action (human timing CV ~25%)
    via_scatter: float = 0.5       # sd of the miss at each point, as a fraction of its tolerance (per axis)
    tremor_hz: tuple[float, float] = (8.0, 12.0)  # physiological tremor band
    tremor_amp_m: float = 0.0003   # sub-millimetre tremor amplitude at the tip
    elevation_deg: tuple[float, float] = (30.0, 6.0)   # shaft tilt above the table: mean, sd
    azimuth_deg: tuple[float, float] = (-50.0, 8.0)    # tip-to-handle direction (right hand, near side)
    loop_roll_deg: tuple[float, float] = (70.0, 25.0)  # the hook is twisted to catch the yarn in a loop
    hesitation_s: float = 0.35     # median length of a pause
    occlusion_s: float = 0.8       # median time the index finger rests over the fins
    left_hand_tape_cover: float = 0.5  # fraction of PULL/BEAT time the left hand pinches the tufts near the tip


def min_jerk(t):
    """Minimum-jerk progress 0..1 over normalised time 0..1."""
    t = np.clip(t, 0.0, 1.0)
    return t ** 3 * (10 - 15 * t + 6 * t ** 2)


@dataclass
class Move:
    """One continuous movement from ``points[0]`` through the rest: point i at time t0 + phases[i] (t1 - t0)."""

    t0: float
    t1: float
    points: np.ndarray       # (k, 3) world metres
    phases: np.ndarray       # (k,) 0 = points[0] ... 1 = points[-1]
    roll0: float
    roll1: float

    def __post_init__(self):
        # The minimum-jerk path through via points reached at given times is the quintic spline
        # with zero velocity and acceleration at both ends (Flash & Hogan 1985).
        times = self.t0 + np.asarray(self.phases, dtype=np.float64) * max(self.t1 - self.t0, 1e-6)
        zero = [(1, np.zeros(3)), (2, np.zeros(3))]
        self._spline = make_interp_spline(times, np.asarray(self.points, dtype=np.float64), k=5, bc_type=(zero, zero))

    def at(self, t: float) -> np.ndarray:
        return self._spline(min(max(t, self.t0), self.t1))


@dataclass
class Segment:
    label: SubAction
    t0: float
    t1: float
    pair: int
    moves: list = field(default_factory=list)   # Move


class Demonstrator:
    """Generates one clip's timeline and per-frame poses from a random generator."""

    def __init__(self, rp: RecordingsParams, wp: WarpParams, rng: np.random.Generator,
                 human: Human = Human(), scene: Scene = Scene(), knot: Knot = KNOT, index: int = 0,
                 start: int | str = "cycle"):
        knot.check(wp)
        self.start = start          # params assumptions.start_pair: cycle, or every clip's first pair
        self.rp, self.wp, self.rng, self.h, self.scene, self.knot = rp, wp, rng, human, scene, knot
        self.index = index          # the clip's place in the recording plan (its start pair, rugbot.knot.start_pair)
        self.warp = Warp(wp)
        sp = rp.surrogate
        self.tempo = float(np.exp(rng.normal(0, sp.tempo_sigma)))   # < 1: a quick day, > 1: a slow one

    def _aim(self, via, pair: int) -> np.ndarray:
        """Where the hand actually passes a point: the knot's point plus the person's miss."""
        p = self.knot.world(via, self.wp, pair, self.scene.thread_z)
        sd = self.h.via_scatter * via.tol_m
        p = p + self.rng.normal(0, 1, 3) * np.array([sd, sd, 0.5 * sd])
        p[2] = max(p[2], 0.001)   # the board stops the hook
        return p

    def rest(self) -> np.ndarray:
        return self.knot.world(self.knot.rest(self.wp), self.wp, 0, self.scene.thread_z)

    def n_knots(self) -> int:
        """As many whole knots as fit in ``recordings.frames_per_clip`` at the person's median pace."""
        med = np.array(self.h.median_s)
        knot = med[:5].sum() + med[5]
        n = max(1, int(round((self.rp.frames_per_clip / self.rp.fps - med[6] + med[5]) / knot)))
        return min(n, self.wp.n_pairs)

    def timeline(self) -> tuple[list[Segment], int]:
        """Sub-action segments (seconds), each with its pair and movements, and the number of knots."""
        rng, h, sp = self.rng, self.h, self.rp.surrogate
        med = np.array(h.median_s)
        n_knots = self.n_knots()
        pair = start_pair(self.index, self.wp.n_pairs, n_knots, self.start)
        seq = row_sequence(n_knots)
        t = float(rng.uniform(0.0, 0.3))  # the clip starts a moment before the hand reaches the hook
        cur, roll = self.rest(), float(rng.uniform(0, 2 * np.pi))
        segs, first = [], True
        i = 0
        while i < len(seq):
            a = seq[i]
            dur = self.tempo * med[a] * float(np.exp(rng.normal(0, h.duration_sigma)))
            seg = Segment(a, t if not first else 0.0, 0.0, pair)
            vias = self.knot.vias(a, self.wp)
            pts = np.vstack([cur] + [self._aim(v, pair) for v in vias])
            ph = np.array([0.0] + [v.phase for v in vias])
            if a in (SubAction.LOOP_R, SubAction.LOOP_L):
                roll_to = roll + math.radians(rng.normal(*h.loop_roll_deg)) * rng.choice([-1, 1])
            else:
                roll_to = roll + rng.normal(0, 0.25)
            if rng.random() < sp.hesitation_prob and len(vias) >= 2:  # stop at a point, then go on
                k = int(rng.integers(1, len(vias)))                   # pause on reaching point k (of pts)
                pause = h.hesitation_s * float(np.exp(rng.normal(0, 0.4)))
                frac = float(ph[k])
                mid_roll = roll + frac * (roll_to - roll)
                seg.moves.append(Move(t, t + frac * dur, pts[:k + 1], ph[:k + 1] / frac, roll, mid_roll))
                seg.moves.append(Move(t + frac * dur + pause, t + dur + pause, pts[k:], (ph[k:] - frac) / (1 - frac),
                                      mid_roll, roll_to))
                dur += pause
            else:
                seg.moves.append(Move(t, t + dur, pts, ph, roll, roll_to))
            t += dur
            seg.t1 = t
            segs.append(seg)
            cur, roll, first = pts[-1], roll_to, False
            redo = a in (SubAction.LOOP_R, SubAction.LOOP_L) and rng.random() < sp.redo_loop_prob
            if a == SubAction.ADVANCE:
                pair = min(pair + 1, self.wp.n_pairs - 1)
            if not redo:
                i += 1  # a missed loop is tied again: the same sub-action once more
        return segs, n_knots

    def poses(self, segs: list[Segment], n_samples: int, rate: float | None = None):
        """Per-sample tip position (n, 3), roll (n,), azimuth, elevation and label, sampled at ``rate`` Hz (default fps)."""
        fps = int(rate or self.rp.fps)
        t = np.arange(n_samples) / fps
        tip = np.zeros((n_samples, 3))
        roll = np.zeros(n_samples)
        bounds = np.array([s.t1 for s in segs])
        label = np.array([int(segs[min(int(i), len(segs) - 1)].label) for i in np.searchsorted(bounds, t, side="right")])
        # piecewise: hold the end of the last move until the next one starts
        moves = [m for s in segs for m in s.moves]
        p_hold, r_hold = moves[0].points[0], moves[0].roll0
        mi = 0
        for k in range(n_samples):
            while mi < len(moves) and t[k] >= moves[mi].t1:
                p_hold, r_hold = moves[mi].points[-1], moves[mi].roll1
                mi += 1
            if mi < len(moves) and t[k] >= moves[mi].t0:
                m = moves[mi]
                tip[k] = m.at(t[k])
                roll[k] = m.roll0 + float(min_jerk((t[k] - m.t0) / max(m.t1 - m.t0, 1e-6))) * (m.roll1 - m.roll0)
            else:
                tip[k], roll[k] = p_hold, r_hold
        h, rng = self.h, self.rng
        for ax in range(3):  # physiological tremor: two components in the 8-12 Hz band
            for _ in range(2):
                f = rng.uniform(*h.tremor_hz)
                tip[:, ax] += h.tremor_amp_m / math.sqrt(2) * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
        tip[:, 2] = np.maximum(tip[:, 2], 0.001)

        def drift(mean, sd):  # slow drift of the grip angles (a random walk smoothed over ~1 s)
            x = np.cumsum(rng.normal(0, 1, n_samples))
            x = np.convolve(x - x.mean(), np.ones(fps) / fps, mode="same")
            return math.radians(mean) + math.radians(sd) * x / (x.std() + 1e-9)
        az, el = drift(*h.azimuth_deg), drift(*h.elevation_deg)
        return tip, roll, az, el, label

    def occlusion(self, n_samples: int, rate: float | None = None) -> np.ndarray:
        """1 while the index finger lies over the fins (a Poisson process of grip shifts), sampled at ``rate`` Hz."""
        fps, sp = int(rate or self.rp.fps), self.rp.surrogate
        occ = np.zeros(n_samples)
        t = self.rng.exponential(1 / sp.finger_occlusion_rate_hz)
        while t * fps < n_samples:
            d = self.h.occlusion_s * float(np.exp(self.rng.normal(0, 0.5)))
            occ[int(t * fps):int((t + d) * fps) + 1] = 1
            t += d + self.rng.exponential(1 / sp.finger_occlusion_rate_hz)
        k = max(1, int(0.15 * fps))   # ease the finger in and out over ~0.15 s
        return np.convolve(occ, np.ones(2 * k + 1) / (2 * k + 1), mode="same")

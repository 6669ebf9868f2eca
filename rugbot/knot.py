"""The knot: the one choreography of a Turkish (Ghiordes) knot that both performers execute.

The paper's seven sub-actions (§3.1, after Eiland & Eiland 2003) are a *task*: where the hook
tip goes relative to the warp pair being knotted. This module states that task once. The
simulated SO-101 (:mod:`rugbot.sim.primitives`) executes it as a robot -- inverse kinematics
on these points, joint splines tracked by position servos under ``mj_step``, the paper's joint
noise -- and the surrogate demonstrator (:mod:`rugbot.recordings.surrogate.motion`) executes it
as a person -- minimum-jerk timing, scatter about each point, tremor, hesitations, redone loops.
Neither keeps a second copy of any point. How each performs (speed, noise, posture, the
gripper or fingers that hold the yarn, the hook's roll and tilt) stays its own: that difference
is the domain gap worth studying. What is done is the same.

**Frames.** A via point is given in one of three frames, all in metres, axes as in
:mod:`rugbot.warp` (u along the knot row to the right = image right, v away from the weaver =
image up, w up from the plane of the warp threads):

* ``pair`` -- origin at the active pair's centre on the knot row;
* ``next_pair`` -- the same at the next pair to the right (ADVANCE ends there);
* ``workstation`` -- origin at the warp-frame centre (the hook rest is part of the bench, not
  of a pair).

**Phases.** Each point carries the phase (fraction of the sub-action, 0 < phase <= 1) at which
it is reached; a sub-action starts wherever the previous one ended (phase 0). Both performers
reach point i at time phase_i x duration: the robot along clamped joint splines through the IK
solutions of the points (with IK points added on the straight line between them), the person
along the minimum-jerk path through the points (a quintic spline, at rest at both ends).

**Durations.** The task fixes each sub-action's path (its points, hence its length, see
:func:`path_length_m`) and its events (catching the yarn at the feeder, two beat strokes).
How long a performer takes to cover that path is the performer's speed, not the task:

* the robot: ``sim.durations_s`` (reasons in :class:`rugbot.params.SimDurations`) -- one
  episode is one run of three knots in the paper's ~950 frames (283,968 frames / 299
  episodes), so the SO-101 covers the knot's paths at 1.2-2.4 cm/s (BEAT's strokes and RESET's
  long move at 6-7 cm/s): slowly enough to carry the yarn, and the STS3215 servos
  track their joint splines to the knot's millimetre tolerances at that pace;
* the person: ``Human.median_s`` (reasons in :mod:`rugbot.recordings.surrogate.motion`) -- a
  practised weaver's sub-action lasts under a second, set by one fact of §3.2 (a clip of three
  knots is ~335 frames at 20 fps): 3.7-6.6 cm/s along the same paths (BEAT's strokes and
  RESET's return ~22 cm/s).

The robot is 2.2-3.6x slower than the person, sub-action by sub-action (2.8x over a run: ~950
against ~335 frames). That is a fact of execution, and it is left in the data, not hidden.

**Rest.** The hook's rest is a place of the workstation -- a cradle beside the frame's
near-right corner, where a right-handed weaver lays the hook down and where the arm parks it --
so RESET is a task like the others and is not exempt from the domain comparison. (An arm could
rest anywhere its base allows, and a person's hand rests where their body does; choosing one
rest for both is a choice of the bench, and it is stated here.)

**Where a row starts.** Both performers tie one run of knots on consecutive pairs, from a
start pair chosen by :func:`start_pair` (recordings cycle through the possible starts), start
at the rest and end with RESET. The run has the same length in both domains -- the robot ties
``sim.knots_per_episode`` knots an episode and the person as many as fit in a clip of
``recordings.frames_per_clip`` frames at their pace; the profiles make these equal (paper: 3,
quick: 2; checked by the tests). With runs of different lengths the two domains would end
their rows (RESET) and start them (the first GRASP) on different pairs on average, and the
pairs knotted would not come from one distribution.

**Bad edits.** :meth:`Knot.check` refuses a point outside the warp-frame box (or a phase out
of order) with one line naming the sub-action and the point; the robot refuses a point out of
its reach when its primitives are solved (:class:`rugbot.sim.primitives.Library`), naming the
same. Both run before any episode or clip is generated.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

from rugbot.errors import RugbotError
from rugbot.params import WarpParams, stable_hash
from rugbot.taxonomy import SubAction
from rugbot.warp import Warp

FRAMES = ("pair", "next_pair", "workstation")
LOOPS = ("mirrored", "same_turn")


class ChoreographyError(RugbotError, ValueError):
    """A choreography that cannot be executed; ``str()`` names the sub-action and the point."""


@dataclass(frozen=True)
class Via:
    """One point of a sub-action's path."""

    name: str        # what happens there, e.g. "under the thread"
    phase: float     # 0 < phase <= 1: when it is reached, as a fraction of the sub-action
    u: float         # metres in ``frame``
    v: float
    w: float
    tol_m: float     # how far a performer may pass from it and still do the task
    why: str         # the reason for the point and its tolerance
    frame: str = "pair"
    event: str = ""  # a task event that happens here: "catch yarn" (GRASP), "release yarn" (BEAT)


@dataclass(frozen=True)
class Knot:
    """The geometry of the knot (metres). Each number carries its reason.

    The warp itself (thread gap, pair pitch, knot row) comes from :class:`rugbot.params.WarpParams`.
    """

    # GRASP: the yarn piece is laid across the pair at the feeder, half a tuft (15 mm) beyond the
    # knot row, so that after both wraps its tails reach back down to the row.
    feeder_v: float = 0.016
    feeder_w: float = 0.004          # the yarn lies on the threads: 2 mm yarn on 2 mm thread
    approach_w: float = 0.025        # come down onto the yarn from above so as not to drag it
    # LOOP_R / LOOP_L: around one thread of the pair, close to the knot row.
    loop_v: float = 0.004            # the wrap starts just beyond the row; PULL then slides it down onto it
    loop_over_w: float = 0.006       # over the thread: its radius (1 mm) + the yarn (2 mm) + the barb (3 mm)
    loop_out: float = 0.005          # outside the thread: thread radius + yarn + the 3 mm hook shaft, so it clears
    loop_under_w: float = -0.003     # under the thread: the barb passes just below it (the warp stands clear of the board)
    loop_in: float = 0.004           # between the threads: 1 mm short of the pair centre, clear of the other thread
    # PULL: both tails drawn toward the weaver between the threads, until the knot is tight.
    pull_length: float = 0.040       # the tails pass 4 cm beyond the row: a tuft (3 cm) plus the slack of two wraps
    pull_w: float = 0.022            # the hook rises as it draws the tails up out of the shed
    # BEAT: two strokes pressing the new knot down against the previous row.
    beat_v: float = -0.012           # the beat line: the previous row's top edge, one knot height (12 mm) below the row
    beat_w: float = 0.003            # the stroke presses on the knot, a yarn's thickness above the threads
    beat_lift_w: float = 0.016       # lift between strokes, clear of the tufts (pile height ~15 mm)
    # ADVANCE: hop to the next pair, lifted clear of the tufts.
    hop_w: float = 0.035
    # RESET: the hook rest, a cradle beside the frame's near-right corner.
    rest_beyond_threads: float = 0.020   # 2 cm right of the last thread: never read as engaged, inside the frame box
    rest_v: float = -0.070               # 7 cm toward the weaver from the knot row: over the woven part, out of the way
    rest_w: float = 0.006                # the cradle holds the tip just above the thread plane
    lift_w: float = 0.040                # RESET first lifts off the row, clear of the pile
    # How the two wraps turn (params assumptions.loops): mirrored, as the Ghiordes knot ties them -- the
    # right tail goes down outside the right thread, under it and up between the threads, the left tail the
    # same on the left, so both tails come up between the pair's threads. same_turn turns LOOP_L the way
    # LOOP_R turns (down between the threads, under the left thread, up outside it): its tail then comes up
    # outside the pair, which is not a Ghiordes knot; it is a counterfactual path for notebook 10, the
    # cleanest test of what the mirror symmetry alone costs a classifier.
    loops: str = "mirrored"

    def key(self, warp: WarpParams) -> str:
        """Stable hash of every point of every sub-action on ``warp`` (caches of both domains key on it)."""
        return stable_hash([asdict(v) for a in SubAction for v in self.vias(a, warp)])

    # -----------------------------------------------------------------------------------------
    def vias(self, action: SubAction, warp: WarpParams) -> tuple[Via, ...]:
        """The points of one sub-action, in order."""
        a = SubAction(action)
        g2 = warp.thread_gap_m / 2
        fv = self.feeder_v
        if a == SubAction.GRASP:
            return (
                Via("above the feeder", 0.45, 0.0, fv, self.approach_w, 0.005,
                    "come down onto the yarn from above; anywhere over the pair's centre within 5 mm will do"),
                Via("at the feeder", 0.70, 0.0, fv, self.feeder_w, 0.003,
                    "the hook must reach the yarn lying across the pair: within about a yarn's width"),
                Via("yarn caught", 0.85, 0.0, fv, self.feeder_w, 0.003,
                    "held while the yarn is caught (the robot's jaw closes, the person's barb takes it)",
                    event="catch yarn"),
                Via("yarn lifted", 1.00, 0.0, fv - 0.004, 0.012, 0.004,
                    "lifted with the yarn and turned toward the knot row"),
            )
        if a in (SubAction.LOOP_R, SubAction.LOOP_L):
            s = 1 if a == SubAction.LOOP_R else -1
            xt, v0 = s * g2, self.loop_v
            side = "right" if s > 0 else "left"
            # the wrap's turning sense: the Ghiordes knot's two wraps are mirror images (both tails come up
            # between the threads); same_turn turns LOOP_L like LOOP_R (its tail comes up outside the thread)
            turn = s if self.loops == "mirrored" else 1
            down, up = ((f"down outside the {side} thread", "up between the threads") if turn == s else
                        ("down between the threads", f"up outside the {side} thread"))
            return (
                Via("in from the pair centre", 0.12, 0.0, v0 + 0.004, 0.010, 0.004,
                    "start the wrap from between the threads, carrying the yarn"),
                Via(f"over the {side} thread", 0.28, xt, v0, self.loop_over_w, 0.003,
                    "over the thread: within 3 mm or the yarn does not go around it"),
                Via(down, 0.42, xt + turn * self.loop_out, v0 - 0.001, 0.0, 0.003,
                    "down its outside, clear of the thread by the hook's radius" if turn == s else
                    "down its inner side, between the threads, clear of the thread by the hook's radius"),
                Via(f"under the {side} thread", 0.56, xt, v0 - 0.002, self.loop_under_w, 0.003,
                    "under it: the barb turns the yarn around the thread"),
                Via(up, 0.70, xt - turn * self.loop_in, v0 - 0.003, 0.0, 0.003,
                    "up between the pair's two threads, not past the centre (the other thread is 5 mm beyond)" if turn == s else
                    "up its other side, outside the pair: the tail is left outside the thread (not a Ghiordes knot)"),
                Via(f"over the {side} thread again", 0.84, xt, v0 - 0.004, self.loop_over_w, 0.003,
                    "over again: the wrap is closed"),
                Via("out to the pair centre", 1.00, 0.0, v0 - 0.004, 0.012, 0.004,
                    "back between the threads, the half-knot laid"),
            )
        if a == SubAction.PULL:
            L = self.pull_length
            return (
                Via("tails in the hook", 0.25, 0.0, 0.0, 0.008, 0.003,
                    "both tails gathered at the knot's centre, on the row"),
                Via("tails drawn between the threads", 0.65, 0.0, -0.5 * L, 0.5 * (0.008 + self.pull_w), 0.004,
                    "drawn straight toward the weaver between the threads (off that line the knot twists)"),
                Via("knot tight", 1.00, 0.0, -L, self.pull_w, 0.006,
                    "the tails 4 cm beyond the row; how far exactly depends on the tail left, so 6 mm"),
            )
        if a == SubAction.BEAT:
            bv = self.beat_v
            return (
                Via("above the new knot", 0.20, 0.0, 0.006, self.beat_lift_w, 0.004,
                    "the tails released, the hook over the new knot", event="release yarn"),
                Via("first stroke on the beat line", 0.40, 0.0, bv, self.beat_w, 0.003,
                    "press the knot down onto the previous row's top edge"),
                Via("lifted between strokes", 0.60, 0.0, 0.004, self.beat_lift_w, 0.004,
                    "back up over the knot, clear of the tufts"),
                Via("second stroke on the beat line", 0.80, 0.0, bv, self.beat_w, 0.003,
                    "the second stroke settles it"),
                Via("clear of the row", 1.00, 0.0, 0.004, 0.028, 0.005,
                    "lifted off the finished knot"),
            )
        if a == SubAction.ADVANCE:
            return (
                Via("lifted off the row", 0.35, 0.0, 0.004, self.hop_w, 0.005,
                    "clear of the tufts before moving sideways"),
                Via("over the next pair's feeder", 1.00, 0.0, fv, self.approach_w, 0.005,
                    "above where the next knot's yarn is presented", frame="next_pair"),
            )
        if a == SubAction.RESET:
            x_rest = float(Warp(warp).thread_x_m.max()) + self.rest_beyond_threads
            y_rest = Warp(warp).knot_row_y_m + self.rest_v
            return (
                Via("lifted off the row", 0.30, 0.0, 0.004, self.lift_w, 0.006,
                    "clear of the pile before the long move"),
                Via("at the hook rest", 1.00, x_rest, y_rest, self.rest_w, 0.008,
                    "the rest is a cradle: anywhere within 8 mm holds the hook", frame="workstation"),
            )
        raise ValueError(f"no choreography for {action!r}")

    def rest(self, warp: WarpParams) -> Via:
        """The hook rest (where every row starts and ends)."""
        return self.vias(SubAction.RESET, warp)[-1]

    # -----------------------------------------------------------------------------------------
    def world(self, via: Via, warp: WarpParams, pair: int, plane_z: float) -> np.ndarray:
        """A point in world metres (frame centre at x = y = 0, threads at z = ``plane_z``)."""
        w = Warp(warp)
        if via.frame == "workstation":
            return np.array([via.u, via.v, plane_z + via.w])
        n = pair + 1 if via.frame == "next_pair" else pair
        if not 0 <= n < warp.n_pairs:
            raise ChoreographyError(f"knot: '{via.name}' at pair {n}: the warp has pairs 0..{warp.n_pairs - 1}")
        return np.array([float(w.pair_centres_m[n]) + via.u, w.knot_row_y_m + via.v, plane_z + via.w])

    def check(self, warp: WarpParams) -> None:
        """Refuse a choreography that cannot be executed on this warp (one line naming the sub-action and point)."""
        w = Warp(warp)
        if self.loops not in LOOPS:
            raise ChoreographyError(f"knot: loops {self.loops!r} (allowed: {', '.join(LOOPS)})")
        for a in SubAction:
            vs = self.vias(a, warp)
            last = 0.0
            for i, v in enumerate(vs):
                where = f"knot: {a.name} point {i} '{v.name}'"
                if v.frame not in FRAMES:
                    raise ChoreographyError(f"{where}: frame {v.frame!r} (allowed: {', '.join(FRAMES)})")
                if not last < v.phase <= 1.0:
                    raise ChoreographyError(f"{where}: phase {v.phase} must be after the previous point's ({last}) and <= 1")
                if not v.tol_m > 0:
                    raise ChoreographyError(f"{where}: tolerance must be > 0 (got {v.tol_m})")
                last = v.phase
                pairs = range(warp.n_pairs - (1 if v.frame == "next_pair" else 0)) if v.frame != "workstation" else [0]
                for k in pairs:
                    p = self.world(v, warp, k, 0.0)
                    x, y = float(w.to_norm_x(p[0])), float(w.to_norm_y(p[1]))
                    if not (0.0 <= x <= 1.0 and 0.0 <= y <= 1.0):
                        at = "" if v.frame == "workstation" else f" at pair {k + (v.frame == 'next_pair')}"
                        raise ChoreographyError(f"{where}{at} lies outside the warp-frame box: normalised ({x:.3f}, {y:.3f}), "
                                                f"world ({p[0]:+.3f}, {p[1]:+.3f}) m")
            if vs[-1].phase != 1.0:
                raise ChoreographyError(f"knot: {a.name}: the last point must be reached at phase 1 (got {vs[-1].phase})")

    def table(self, warp: WarpParams):
        """Every point of every sub-action as a DataFrame (for the notebooks)."""
        import pandas as pd

        rows = []
        for a in SubAction:
            for i, v in enumerate(self.vias(a, warp)):
                rows.append({"sub-action": a.name, "point": i, "name": v.name, "phase": v.phase, "frame": v.frame, "event": v.event,
                             "u mm": round(v.u * 1000, 1), "v mm": round(v.v * 1000, 1), "w mm": round(v.w * 1000, 1),
                             "tolerance mm": round(v.tol_m * 1000, 1), "why": v.why})
        return pd.DataFrame(rows)


KNOT = Knot()


def start_pair(index: int, n_pairs: int, n_knots: int, fixed: int | str = "cycle") -> int:
    """The first pair of recording ``index``'s run of ``n_knots`` consecutive knots.

    ``cycle`` (params ``assumptions.start_pair``, the default): recordings cycle through the start
    pairs that leave room for the run, in turn (a balanced plan: the demonstrator, or the script,
    covers the warp evenly): recording i starts at pair i mod (n_pairs - n_knots + 1). Over the
    recordings every start is equally common, and the real split's 50 clips cannot all fall at one
    end of the warp by chance. An integer: every recording starts there (one place on the frame).
    """
    if not 1 <= n_knots <= n_pairs:
        raise ChoreographyError(f"knot: a run of {n_knots} knots does not fit on {n_pairs} pairs")
    if fixed != "cycle":
        if not 0 <= int(fixed) <= n_pairs - n_knots:
            raise ChoreographyError(f"knot: start pair {fixed} leaves no room for {n_knots} knots on {n_pairs} pairs")
        return int(fixed)
    return int(index) % (n_pairs - n_knots + 1)


def knot_of(params) -> Knot:
    """The knot both performers tie under ``params.assumptions`` (:data:`KNOT` at the defaults)."""
    loops = params.assumptions.loops
    return KNOT if loops == KNOT.loops else replace(KNOT, loops=loops)


def path_length_m(action: SubAction, warp: WarpParams, knot: Knot = KNOT, pair: int = 1) -> float:
    """Length of a sub-action's polyline through its points, from where it starts in a knot cycle.

    GRASP starts where ADVANCE ended (the next pair's feeder, from above); every other sub-action
    starts at the last point of the one before it in the cycle; RESET ends at the rest.
    """
    from rugbot.taxonomy import KNOT_CYCLE

    a = SubAction(action)
    before = {SubAction.GRASP: SubAction.ADVANCE, SubAction.ADVANCE: SubAction.BEAT, SubAction.RESET: SubAction.BEAT}
    prev = before.get(a) or KNOT_CYCLE[KNOT_CYCLE.index(a) - 1]
    p_pair = pair - 1 if a == SubAction.GRASP else pair   # GRASP follows the ADVANCE from the pair before
    start = knot.world(knot.vias(prev, warp)[-1], warp, p_pair, 0.0)
    pts = [start] + [knot.world(v, warp, pair, 0.0) for v in knot.vias(a, warp)]
    return float(np.linalg.norm(np.diff(np.array(pts), axis=0), axis=1).sum())

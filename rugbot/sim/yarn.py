"""The scripted yarn: a visual chain whose control points follow the FSM (no rope physics).

One Ghiordes knot seen from above: the yarn lies across the pair, each half goes over its
thread, down the outside, under it and comes up between the two threads; both tails are then
pulled toward the weaver between the threads. LOOP_R lays the right half (the chain follows the
hook tip around the right thread), LOOP_L the left half, PULL draws both tails down to the
gripper that holds them and tightens the wraps; from BEAT on the knot is finished and its cut
tails lie on the pile. The chain is only drawn in rendered images (:mod:`rugbot.sim.render`);
it never enters the features.
"""
from __future__ import annotations

import numpy as np

from rugbot.knot import KNOT
from rugbot.taxonomy import SubAction

YARN_RADIUS = 0.0011       # m (a 2 mm pile yarn)
WRAP_R = 0.0026            # wrap radius around a thread: thread radius + yarn radius + slack
TAIL_LAID = 0.016          # finished knot: tail length lying on the pile (m)


def _half(c, xt, side, yk, zw, r, n=14):
    """Bridge centre -> over the thread -> outside -> under -> up between the threads -> exit."""
    th = np.radians(np.linspace(90, -180, n))
    wrap = np.column_stack([xt + side * r * np.cos(th), np.full(n, yk), zw + r * np.sin(th)])
    start = np.array([[c, yk + 0.0005, zw + r + 0.0004]])
    exit_ = np.array([[c + side * 0.0016, yk - 0.003, zw + 0.0006]])
    return np.vstack([start, wrap, exit_])


def _truncate(points, frac):
    """The first ``frac`` of a polyline by arc length."""
    if frac >= 1:
        return points
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    L = frac * s[-1]
    k = int(np.searchsorted(s, L, side="right"))
    if k >= len(points):
        return points
    a = (L - s[k - 1]) / max(seg[k - 1], 1e-12)
    return np.vstack([points[:k], points[k - 1] + a * (points[k] - points[k - 1])])


def knot(c, g2, yk, zw, tail=TAIL_LAID, tight=1.0):
    """Polylines of a finished knot at the pair centred on x = ``c``."""
    r = WRAP_R * tight
    out = []
    for side in (+1, -1):
        h = _half(c, c + side * g2, side, yk, zw, r)
        end = h[-1] + np.array([0.0, -tail, 0.0005])
        out.append(np.vstack([h, end]))
    return out


def polylines(label: SubAction, phase: float, c: float, g2: float, yk: float, zw: float,
              tip: np.ndarray, jaw: np.ndarray) -> list[np.ndarray]:
    """The active knot's yarn at ``phase`` (0..1) of sub-action ``label`` at the pair centred on ``c``."""
    label = SubAction(label)
    held = lambda *pts: np.vstack([*pts, tip, jaw])       # noqa: E731 (the free end runs over the hook to the jaw)
    if label == SubAction.GRASP:
        if phase < 0.85:                                   # presented at the knot's feeder, across the pair
            z, yf = zw + 0.0024, yk + KNOT.feeder_v
            return [np.array([[c - 0.022, yf, z], [c + 0.022, yf, z]])]
        return [np.vstack([tip + [0.0, 0.012, -0.002], tip, jaw])]
    if label == SubAction.LOOP_R:
        f = np.clip((phase - 0.15) / 0.72, 0, 1)
        return [held(_truncate(_half(c, c + g2, +1, yk, zw, WRAP_R), f))]
    if label == SubAction.LOOP_L:
        right = _half(c, c + g2, +1, yk, zw, WRAP_R)
        f = np.clip((phase - 0.15) / 0.72, 0, 1)
        left = _truncate(_half(c, c - g2, -1, yk, zw, WRAP_R), f)
        return [right[::-1], held(left)]
    if label == SubAction.PULL:                            # tails drawn to the gripper, wraps tighten
        r = WRAP_R * (1 - 0.3 * phase)
        return [np.vstack([_half(c, c + s * g2, s, yk, zw, r), jaw]) for s in (+1, -1)]
    return knot(c, g2, yk, zw)

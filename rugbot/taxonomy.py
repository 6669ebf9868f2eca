"""The seven sub-actions of one Turkish (Ghiordes) knot cycle and their cyclic FSM (paper §3.1, Figure 3).

Ids are fixed: they are the integer labels of every frame table, model output and figure.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class SubAction(IntEnum):
    GRASP = 0    # pick up the hook
    LOOP_R = 1   # loop the yarn right, around the right warp thread
    LOOP_L = 2   # loop the yarn left, around the left warp thread
    PULL = 3     # pull both yarn tails downward between the threads
    BEAT = 4     # the comb presses the knot against the previous row
    ADVANCE = 5  # reposition to the next knot (next warp pair)
    RESET = 6    # return the hook to rest


@dataclass(frozen=True)
class ClassInfo:
    id: int
    name: str
    abbrev: str
    colour: str
    description: str


_INFO = {
    SubAction.GRASP: ("GR", "#4C72B0", "pick up the hook"),
    SubAction.LOOP_R: ("LR", "#DD8452", "loop the yarn right, around the right warp thread"),
    SubAction.LOOP_L: ("LL", "#55A868", "loop the yarn left, around the left warp thread"),
    SubAction.PULL: ("PL", "#C44E52", "pull both yarn tails downward between the threads"),
    SubAction.BEAT: ("BT", "#8172B3", "press the knot down against the previous row"),
    SubAction.ADVANCE: ("AD", "#937860", "move to the next pair of warp threads"),
    SubAction.RESET: ("RS", "#DA8BC3", "return the hook to its resting place"),
}

CLASSES: tuple[ClassInfo, ...] = tuple(
    ClassInfo(int(a), a.name, *_INFO[a]) for a in SubAction
)
N_CLASSES = len(CLASSES)
NAMES: tuple[str, ...] = tuple(c.name for c in CLASSES)
ABBREVS: tuple[str, ...] = tuple(c.abbrev for c in CLASSES)
COLOURS: tuple[str, ...] = tuple(c.colour for c in CLASSES)
# the same colours as OpenCV draws them (blue, green, red), for frames, strips and filmstrips
COLOURS_BGR: tuple[tuple[int, int, int], ...] = tuple(
    (int(c[5:7], 16), int(c[3:5], 16), int(c[1:3], 16)) for c in COLOURS)

# The cyclic FSM of Figure 3: one knot is GR -> LR -> LL -> PL -> BT, then AD to the next pair
# (and GR again) or, at the end of a row, RS back to rest before the next GRASP.
TRANSITIONS: dict[SubAction, tuple[SubAction, ...]] = {
    SubAction.GRASP: (SubAction.LOOP_R,),
    SubAction.LOOP_R: (SubAction.LOOP_L,),
    SubAction.LOOP_L: (SubAction.PULL,),
    SubAction.PULL: (SubAction.BEAT,),
    SubAction.BEAT: (SubAction.ADVANCE, SubAction.RESET),
    SubAction.ADVANCE: (SubAction.GRASP,),
    SubAction.RESET: (SubAction.GRASP,),
}
KNOT_CYCLE: tuple[SubAction, ...] = (
    SubAction.GRASP, SubAction.LOOP_R, SubAction.LOOP_L, SubAction.PULL, SubAction.BEAT,
)


def label_of(name_or_abbrev: str) -> SubAction:
    """``"LOOP_R"``, ``"loop_r"``, ``"LR"`` or ``"1"`` -> SubAction.LOOP_R; ValueError otherwise."""
    s = str(name_or_abbrev).strip().upper().replace("-", "_").replace(" ", "_")
    if s.isascii() and s.isdigit() and int(s) < N_CLASSES:
        return SubAction(int(s))
    for c in CLASSES:
        if s in (c.name, c.abbrev):
            return SubAction(c.id)
    raise ValueError(f"unknown sub-action {name_or_abbrev!r} (allowed: {', '.join(NAMES)} or {', '.join(ABBREVS)})")


def is_allowed(a: SubAction, b: SubAction) -> bool:
    """Whether the FSM allows the transition a -> b (staying in a state is always allowed)."""
    return a == b or b in TRANSITIONS[SubAction(a)]


def row_sequence(n_knots: int) -> list[SubAction]:
    """The FSM state sequence for tying one row of ``n_knots`` knots, ending at rest."""
    seq: list[SubAction] = []
    for i in range(n_knots):
        seq += KNOT_CYCLE
        seq.append(SubAction.ADVANCE if i < n_knots - 1 else SubAction.RESET)
    return seq


def draw_fsm(ax=None):
    """Draw the cyclic FSM of Figure 3 on a matplotlib axis (created when not given); return the figure."""
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.patches import Circle, FancyArrowPatch

    if ax is None:
        _, ax = plt.subplots(figsize=(7.5, 6.2))
    # Knot cycle on a circle, clockwise from the top; ADVANCE and RESET on the return path.
    order = [SubAction.GRASP, SubAction.LOOP_R, SubAction.LOOP_L, SubAction.PULL, SubAction.BEAT,
             SubAction.RESET, SubAction.ADVANCE]
    ang = np.pi / 2 - 2 * np.pi * np.arange(len(order)) / len(order)
    pos = {s: (np.cos(a), np.sin(a)) for s, a in zip(order, ang)}
    pos[SubAction.ADVANCE] = (-0.35, 0.05)   # inner shortcut: next knot in the same row
    pos[SubAction.RESET] = (-0.95, -0.45)    # outer path: end of row, back to rest
    r = 0.2
    for s, (x, y) in pos.items():
        c = CLASSES[s]
        ax.add_patch(Circle((x, y), r, facecolor=c.colour, edgecolor="black", lw=1.2, alpha=0.9, zorder=3))
        ax.text(x, y + 0.03, c.abbrev, ha="center", va="center", fontsize=14, weight="bold", color="white", zorder=4)
        ax.text(x, y - 0.08, c.name, ha="center", va="center", fontsize=7, color="white", zorder=4)
    for a, nexts in TRANSITIONS.items():
        for b in nexts:
            p0, p1 = np.array(pos[a]), np.array(pos[b])
            u = (p1 - p0) / np.linalg.norm(p1 - p0)
            ax.add_patch(FancyArrowPatch(tuple(p0 + 1.05 * r * u), tuple(p1 - 1.1 * r * u), arrowstyle="-|>",
                                         mutation_scale=18, lw=1.6, connectionstyle="arc3,rad=-0.15",
                                         shrinkA=0, shrinkB=0, color="#333333", zorder=5))
    ax.annotate("next knot", xy=(-0.18, -0.28), ha="left", fontsize=8, style="italic", color="#555555")
    ax.annotate("end of row", xy=(-0.95, -0.75), ha="center", fontsize=8, style="italic", color="#555555")
    ax.set_xlim(-1.35, 1.35)
    ax.set_ylim(-1.3, 1.3)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title("Turkish knot cycle FSM (Figure 3)")
    return ax.figure

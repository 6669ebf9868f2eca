"""One closed-loop episode shown: its timeline figure, its rendered video, and the paragraph that closes
notebook 11."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.closed_loop.experiment import Config, EpisodeResult, Outcome, context, run_episode, supervisor_of
from rugbot.closed_loop.robot import FAULT_KINDS, ClosedLoopError
from rugbot.closed_loop.supervisors import Supervisor
from rugbot.params import Params
from rugbot.progress import bar
from rugbot.sim import episode as E
from rugbot.taxonomy import NAMES


# --------------------------------------------------------------------------- one episode, shown
@dataclass
class Example:
    """One test episode under one supervisor, kept whole for the timeline figure and the video."""

    config: Config
    result: EpisodeResult
    supervisor: Supervisor


def example(out: Outcome, params: Params, decoder, summary_table: pd.DataFrame) -> Example | None:
    """The best classifier supervisor (most knots tied, then recall) on its first test episode
    with a detected fault, run again with everything kept (None: no classifier detected one)."""
    clf = summary_table[summary_table["Supervisor"].isin([c.name for c in out.configs if c.kind == "classifier"])]
    inst = out.instances[(out.instances["split"] == "test") & out.instances["judged"]]
    for name in clf.sort_values(["tied", "recall"], ascending=False)["Supervisor"]:
        hits = inst[(inst["supervisor"] == name) & ~inst["ok"] & inst["redo"] & (inst["fault"] != "")]
        if len(hits):
            cfg = next(c for c in out.configs if c.name == name)
            sup = supervisor_of(cfg, params, decoder)
            res = run_episode(context(params), int(hits["episode"].iloc[0]), sup, keep_cell=True)
            return Example(cfg, res, sup)
    return None


def commanded(res: EpisodeResult) -> np.ndarray:
    """(frames,) the commanded sub-action of every frame (the held frames belong to their instance)."""
    out = np.zeros(res.frames, np.int64)
    for i in res.instances:
        out[i.start:i.end + 1] = int(i.label)
    return out


def plot_timeline(ex: Example):
    """The episode's timeline: commanded primitive, recognised sub-action, the belief in the commanded
    one, the injected faults and the supervisor's redos."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from rugbot.sequences import runs_of
    from rugbot.taxonomy import ABBREVS, COLOURS

    res, sup = ex.result, ex.supervisor
    cmd = commanded(res)
    n_known = len(sup.cls)
    fig, axes = plt.subplots(3, 1, figsize=(13.5, 5.2), sharex=True, gridspec_kw={"height_ratios": [0.5, 0.5, 1.4]})
    for ax, lab, title in ((axes[0], cmd, "commanded"), (axes[1], sup.cls, "recognised")):
        for a, b, c in zip(*runs_of(lab)):
            ax.axvspan(a - 0.5, b - 0.5, color=COLOURS[c], lw=0)
            if b - a > 14:
                ax.text((a + b) / 2, 0.5, ABBREVS[c], ha="center", va="center", fontsize=7, color="white")
        ax.set_yticks([])
        ax.set_ylabel(title, rotation=0, ha="right", va="center", fontsize=9)
    belief = sup.belief[np.arange(n_known), cmd[:n_known]]
    axes[2].plot(np.arange(n_known), belief, lw=0.9, color="0.2",
                 label=("FSM filter's" if sup.filtered else "model's") + " belief in the commanded sub-action")
    for i in res.instances:
        if i.fault is not None:
            for ax in axes:
                ax.axvline(i.onset, color="red", lw=1.2, ls="--")
            axes[2].text(i.onset, 1.02, i.fault.kind.replace("_", " "), color="red", fontsize=7, ha="left", va="bottom")
        if i.redo:
            for ax in axes:
                ax.axvline(i.end, color="black", lw=1.2)
            axes[2].text(i.end, -0.08, "redo", fontsize=7, ha="center", va="top")
    axes[2].set_ylim(-0.15, 1.12)
    axes[2].set_ylabel("belief", fontsize=9)
    axes[2].set_xlabel("frame (20 fps)")
    axes[2].set_xlim(-0.5, res.frames - 0.5)
    axes[2].legend(loc="lower left", fontsize=7, frameon=False)
    handles = [Patch(color=COLOURS[i], label=NAMES[i]) for i in range(len(NAMES))]
    handles += [plt.Line2D([], [], color="red", ls="--", label="fault injected"),
                plt.Line2D([], [], color="black", label="detected: redo")]
    fig.legend(handles=handles, loc="upper center", ncol=9, fontsize=8, frameon=False, bbox_to_anchor=(0.5, 1.02))
    fig.suptitle(f"Closed loop, test episode {res.index}: {ex.config.name} supervising; "
                 f"{res.knots_tied} of {res.n_knots} knots tied", y=1.08, fontsize=11)
    fig.tight_layout()
    return fig


def write_video(ex: Example, path, params: Params, n_frames: int | None = None, width: int | None = None,
                progress: bool = True) -> Path | None:
    """A rendered mp4 (20 fps, mp4v, written atomically) of ``n_frames`` frames of the example episode from
    a little before its first detected fault: the arm from the wide camera, the commanded and the recognised
    sub-action drawn on each frame, and the fault and redo when they happen. The yarn is not drawn."""
    import cv2

    from rugbot.cache import atomic_path
    from rugbot.sim.render import Renderer
    from rugbot.taxonomy import COLOURS_BGR

    cp = params.closed_loop
    n_frames = cp.video_frames if n_frames is None else n_frames
    width = cp.video_width if width is None else width
    if n_frames <= 0:
        return None
    res, sup, cell = ex.result, ex.supervisor, ex.result.cell
    cmd = commanded(res)
    first = min((i.onset for i in res.instances if i.redo and i.fault is not None), default=0)
    a = max(0, min(first - n_frames // 4, res.frames - n_frames))
    b = min(res.frames, a + n_frames)
    h = int(round(width * 3 / 4)) // 2 * 2
    ep = E.Episode(res.index, 0, pd.DataFrame(), cell.qpos, cell.tip, cell.jaw, cell.segments, cell.start_pair)
    marks = {}
    for i in res.instances:
        if i.fault is not None:
            for f in range(i.onset, min(i.onset + 20, res.frames)):
                marks[f] = (f"fault: {i.fault.kind.replace('_', ' ')}", (0, 0, 230))
        if i.redo:
            for f in range(i.end, min(i.end + 20, res.frames)):
                marks[f] = ("detected: redo", (0, 0, 0))
    path = Path(path)
    rend = Renderer(cell.ctx, width, h)
    try:
        with atomic_path(path) as tmp:
            name = str(tmp) + ".mp4"
            writer = cv2.VideoWriter(name, cv2.VideoWriter_fourcc(*"mp4v"), float(params.sim.fps), (width, h))
            if not writer.isOpened():
                raise ClosedLoopError(f"{path}: cv2.VideoWriter could not open an mp4v writer")
            z = width / 480                              # text scaled with the frame
            put = lambda img, text, org, colour, size=0.45: cv2.putText(   # noqa: E731
                img, text, (int(org[0] * z), int(org[1] * z)), cv2.FONT_HERSHEY_SIMPLEX, size * z, colour,
                max(1, int(round(z))), cv2.LINE_AA)
            try:
                for f in bar(range(a, b), desc=f"render {path.name}", unit="frame", disable=not progress):
                    img = cv2.cvtColor(rend.frame(ep, f, "wide", yarn_on=False), cv2.COLOR_RGB2BGR)
                    c = int(cmd[f])
                    put(img, f"commanded {NAMES[c]}", (8, 20), COLOURS_BGR[c])
                    if f < len(sup.cls):
                        put(img, f"recognised {NAMES[int(sup.cls[f])]}", (8, 40), COLOURS_BGR[int(sup.cls[f])])
                    if f in marks:
                        put(img, marks[f][0], (8, 350), marks[f][1], 0.55)
                    put(img, f"frame {f}", (390, 20), (40, 40, 40), 0.4)
                    writer.write(img)
            finally:
                writer.release()
            Path(name).replace(tmp)
    finally:
        rend.close()
    return path


def describe(table: pd.DataFrame, faults: pd.DataFrame) -> str:
    """The plain-words paragraph that closes notebook 11, read from its tables (``summary``, ``by_fault``)."""
    t = table.set_index("Supervisor")
    o, ora = t.loc["open loop"], t.loc["oracle"]
    clf = t[~t.index.isin(["open loop", "oracle"])]
    best = clf.sort_values(["tied", "recall"], ascending=False).iloc[0]
    pct = lambda v: f"{v:.0%}" if np.isfinite(v) else "n/a"   # noqa: E731
    parts = [f"Over {t['episodes'].iloc[0]} test episodes, open loop ties "
             f"{o['tied']:.2f} knots an episode and the oracle {ora['tied']:.2f}. The classifier supervisor that ties the "
             f"most, {best.name}, ties {best['tied']:.2f}: it redoes {pct(best['recall'])} of the instances done wrong and "
             f"{pct(best['false_redo_rate'])} of those done right, and takes {best['time_ratio']:.1f}x the oracle's "
             "time per tied knot."]
    if np.isfinite(best["false_redo_rate"]) and best["recall"] - best["false_redo_rate"] < 0.1:
        parts.append("Redoing at random at that rate would catch as many: its redos tie more knots only by doing "
                     "more attempts.")
    worse = clf[clf["tied"] < o["tied"] - 1e-9]
    parts.append(f"{len(worse)} of the {len(clf)} classifier supervisors tie fewer knots than open loop"
                 + (f" ({', '.join(worse.index)})." if len(worse) else "."))
    f = faults.set_index("supervisor")
    for sensor in ("robot", "observer"):
        rows = clf[clf["Sensor"] == sensor]
        if rows.empty:
            continue
        name = rows.sort_values(["tied", "recall"], ascending=False).index[0]
        kinds = [k for k in FAULT_KINDS if k in f.columns and str(f.loc[name, k])]
        if kinds:
            parts.append(f"With the {sensor}'s features ({name}), the failed instances redone by fault kind: " +
                         "; ".join(f"{k.replace('_', ' ')} {f.loc[name, k]}" for k in kinds) +
                         f", against {pct(t.loc[name, 'false_redo_rate'])} of the instances done right.")
    return " ".join(parts)

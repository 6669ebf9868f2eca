"""Tables and Figure 4 of section 02 (tracking): coverage per clip, tracker error, detections drawn."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from rugbot.params import Params
from rugbot.tracking import HookTracker, load_calibration

# Paper §3.2, the representative clip (its four parts add up to 102.7%, as printed).
PAPER_CLIP = {"frames": 335, "aruco": 43.6, "tape": 40.9, "interp": 2.7, "untracked": 15.5, "coverage": 87.2}


def clips_label(cl: pd.DataFrame) -> str:
    """What the clips are: "real (surrogate)", "real (recorded)", or "real" for a mix."""
    src = set(cl["source"].astype(str)) if "source" in cl else set()
    return f"real ({src.pop()})" if len(src) == 1 else "real"


def coverage_table(cl: pd.DataFrame, label: str | None = None) -> pd.DataFrame:
    """One row per clip (percentages), then our pooled and median clip, then the paper's representative clip."""
    label = label or clips_label(cl)
    pct = lambda v: round(100 * float(v), 1) if pd.notna(v) else np.nan
    rows = [{"clip": r.clip, "split": r.split, "frames": int(r.frames), "aruco_%": pct(r.aruco), "tape_%": pct(r.tape),
             "interp_%": pct(r.interp), "untracked_%": pct(r.untracked), "coverage_%": pct(r.coverage),
             "excluded": "yes" if r.excluded else "no", "reason": r.reason} for r in cl.itertuples()]
    ok = cl[cl["frames"] > 0]
    if len(ok):
        w = ok["frames"].to_numpy(float)
        pooled = {k: 100 * float(np.average(ok[k], weights=w)) for k in ("aruco", "tape", "interp", "untracked", "coverage")}
        rows.append({"clip": f"ours: all {len(ok)} clips (pooled)", "split": "", "frames": int(w.sum()),
                     **{f"{k}_%": round(v, 1) for k, v in pooled.items()}, "excluded": f"{int(cl['excluded'].sum())} excluded", "reason": label})
        med = ok.iloc[int(np.argsort(ok["coverage"].to_numpy())[len(ok) // 2])]
        rows.append({"clip": f"ours: median clip ({med['clip']})", "split": med["split"], "frames": int(med["frames"]),
                     **{f"{k}_%": pct(med[k]) for k in ("aruco", "tape", "interp", "untracked", "coverage")},
                     "excluded": "yes" if med["excluded"] else "no", "reason": label})
    rows.append({"clip": "paper: representative clip (§3.2)", "split": "", "frames": PAPER_CLIP["frames"],
                 **{f"{k}_%": PAPER_CLIP[k] for k in ("aruco", "tape", "interp", "untracked", "coverage")},
                 "excluded": "", "reason": "as printed; its parts sum to 102.7%"})
    return pd.DataFrame(rows)


NO_TRUTH = ("no tracker-error figures: they need the renderer's true tip, which only surrogate clips have "
            "(recorded clips carry no ground truth)")


def error_table(err: pd.DataFrame, px_per_mm: float | None = None) -> pd.DataFrame:
    """Tracker error against the rendered tip: median and 95th percentile, per source and overall.

    Without ground truth (recorded clips) every figure is NaN and :data:`NO_TRUTH` says why.
    """
    rows = []
    for name, e in [*((s, err[err["source"] == s]) for s in ("aruco", "tape", "interp")), ("all tracked", err[err["source"] != "none"])]:
        v = e["error_px"].to_numpy(float)
        row = {"source": name, "frames": int(len(v)),
               "median_px": round(float(np.median(v)), 2) if len(v) else np.nan,
               "p95_px": round(float(np.percentile(v, 95)), 2) if len(v) else np.nan}
        if px_per_mm:
            row["median_mm"] = round(row["median_px"] / px_per_mm, 2) if len(v) else np.nan
            row["p95_mm"] = round(row["p95_px"] / px_per_mm, 2) if len(v) else np.nan
        rows.append(row)
    return pd.DataFrame(rows)


def px_per_mm(calib_path: str | Path, frame_width_m: float) -> float:
    c = load_calibration(calib_path)
    b = c.warp_box_px
    return float(np.linalg.norm(b[1] - b[0])) / (1000 * frame_width_m)


def _read(video: str, i: int) -> np.ndarray:
    cap = cv2.VideoCapture(video)
    cap.set(cv2.CAP_PROP_POS_FRAMES, int(i))
    ok, f = cap.read()
    cap.release()
    if not ok:
        raise ValueError(f"{video}: cannot decode frame {i}")
    return f


def draw_detections(frame: np.ndarray, tracker: HookTracker, est, truth=None, box=None) -> np.ndarray:
    """RGB copy of a BGR frame with marker outlines + ids, the tape blob, estimated (+) and true (o) tip."""
    img = frame.copy()
    if box is not None:
        cv2.polylines(img, [np.round(box).astype(np.int32)], True, (255, 255, 255), 1, cv2.LINE_AA)
    for mid, c in tracker.markers(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)):
        cv2.polylines(img, [np.round(c).astype(np.int32)], True, (0, 220, 0), 2, cv2.LINE_AA)
        cv2.circle(img, tuple(np.round(c[0]).astype(int)), 3, (0, 0, 255), -1)
        cv2.putText(img, f"id {mid}", tuple(np.round(c.mean(0) + [14, -14]).astype(int)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 160, 0), 2, cv2.LINE_AA)
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, np.array(tracker.tp.tape_hsv_low, np.uint8), np.array(tracker.tp.tape_hsv_high, np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    cnts, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cnts = [c for c in cnts if cv2.contourArea(c) >= tracker.tp.tape_min_area_px / 2]
    cv2.drawContours(img, cnts, -1, (255, 255, 0), 1, cv2.LINE_AA)
    if truth is not None and np.isfinite(truth).all():
        cv2.circle(img, tuple(np.round(truth).astype(int)), 7, (0, 255, 255), 2, cv2.LINE_AA)
    if est is not None and np.isfinite(est).all():
        u, v = np.round(est).astype(int)
        cv2.line(img, (u - 8, v), (u + 8, v), (255, 0, 255), 2, cv2.LINE_AA)
        cv2.line(img, (u, v - 8), (u, v + 8), (255, 0, 255), 2, cv2.LINE_AA)
    return img[:, :, ::-1]


def pick_frames(cl: pd.DataFrame) -> list[tuple[str, int, str]]:
    """(clip, frame, caption): one ArUco, one tape, one interpolated and one untracked frame, from the median clip first."""
    ok = cl[(cl["frames"] > 0) & cl["track"].notna()].copy()
    if not len(ok):
        return []
    order = np.argsort(np.abs(ok["coverage"].to_numpy() - ok["coverage"].median()))
    ok = ok.iloc[order]
    want = [("aruco", "ArUco fin"), ("tape", "orange-tape fallback (fins hidden or edge-on)"), ("interp", "interpolated (gap <= 5 frames)"), ("none", "untracked")]
    picks = []
    for src, cap in want:
        for r in ok.itertuples():
            tr = pd.read_parquet(r.track)
            idx = np.where(tr["source"].astype(str).to_numpy() == src)[0]
            if src == "aruco":
                idx = idx[tr["n_markers"].to_numpy()[idx] > 0]
            if len(idx):
                picks.append((r.clip, int(idx[len(idx) // 2]), cap))
                break
    return picks


def fig4(cl: pd.DataFrame, params: Params, crop: tuple[int, int] = (240, 180)):
    """Figure 4: one whole frame for context, then crops of the picked frames with the detections drawn."""
    import matplotlib.pyplot as plt

    picks = pick_frames(cl)
    if not picks:
        raise ValueError("fig4: no tracked clip to draw")
    by = cl.set_index("clip")
    calib = load_calibration(by.loc[picks[0][0], "calibration"])
    fig = plt.figure(figsize=(13, 6.2))
    gs = fig.add_gridspec(2, 4, width_ratios=[1.35, 1.35, 1, 1])
    ax0 = fig.add_subplot(gs[:, :2])
    panels = [fig.add_subplot(gs[i // 2, 2 + i % 2]) for i in range(4)]
    for j, (clip, i, cap) in enumerate(picks):
        row = by.loc[clip]
        tr = pd.read_parquet(row["track"])
        f = _read(row["video"], i)
        tracker = HookTracker(calib, params.tracking)
        est = tr.loc[i, ["tip_u", "tip_v"]].to_numpy(float)
        truth = None
        if isinstance(row["truth"], str) and Path(row["truth"]).exists():
            truth = pd.read_csv(row["truth"]).loc[i, ["tip_u", "tip_v"]].to_numpy(float)
        img = draw_detections(f, tracker, est, truth, calib.warp_box_px)
        if j == 0:
            ax0.imshow(img)
            ax0.set_title(f"{clip} frame {i}: {cap}", fontsize=10)
            ax0.axis("off")
        c = truth if truth is not None else est
        if c is None or not np.isfinite(c).all():
            c = np.array([img.shape[1] / 2, img.shape[0] / 2])
        x0 = int(np.clip(c[0] - crop[0] / 2, 0, img.shape[1] - crop[0]))
        y0 = int(np.clip(c[1] - crop[1] / 2, 0, img.shape[0] - crop[1]))
        ax = panels[j]
        ax.imshow(img[y0:y0 + crop[1], x0:x0 + crop[0]])
        err = "" if truth is None or not np.isfinite(est).all() else f", error {np.hypot(*(est - truth)):.1f} px"
        ax.set_title(f"{cap}\n{clip} frame {i}{err}", fontsize=8.5)
        ax.axis("off")
    for ax in panels[len(picks):]:
        ax.axis("off")
    from matplotlib.lines import Line2D
    handles = [Line2D([], [], color=(0, .86, 0), lw=2, label="ArUco marker (id, corner 0 red)"),
               Line2D([], [], color=(0, 1, 1), lw=1, label="tape blob (HSV)"),
               Line2D([], [], color=(1, 0, 1), marker="+", ls="", ms=10, mew=2, label="estimated tip"),
               Line2D([], [], color=(1, 1, 0), marker="o", ls="", ms=8, mfc="none", mew=2, label="rendered tip (truth)"),
               Line2D([], [], color="0.85", lw=1, label="warp-frame box (calibration)")]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=8.5, frameon=False)
    src = "surrogate" if (cl["source"] == "surrogate").all() else "recorded"
    fig.suptitle(f"Figure 4 (real, {src}): hook tracking rig - three ArUco fins, orange tape, red yarn on white warp",
                 fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))
    return fig

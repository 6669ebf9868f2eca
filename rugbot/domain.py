"""The sim-to-real domain gap, measured on what both domains have (paper §4.3, §5.5).

Real clips carry five of the thirteen features (Table 1): hook position, hook velocity and the
engagement flag. Everything here compares the two domains on exactly those columns:

* :func:`gap_table` -- per class and feature, mean and sd in each domain;
* :func:`segment_durations` -- how long each sub-action lasts in each domain (frames);
* :func:`domain_classifier` -- how well a classifier tells a sim window from a real one using
  only the shared columns: gradient-boosted trees on W-frame windows, cross-validated with
  folds grouped by episode / clip (a window never shares a fold with its own recording), the
  area under the ROC curve with a 95% bootstrap interval over recordings. 0.5 means the
  domains cannot be told apart on these columns; 1.0 means every window gives itself away;
* :func:`plot_gap` -- the duration distributions and the position clouds, per class.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot.grouped_cv import out_of_fold
from rugbot.sequences import runs_of
from rugbot.taxonomy import NAMES
from rugbot.windows import episode_keys, window_index

SHARED = ("hook_x", "hook_y", "hook_vx", "hook_vy", "hook_engaged")   # the columns real clips carry
FEATURE_SETS = {
    "position (hook_x, hook_y)": ("hook_x", "hook_y"),
    "velocity (hook_vx, hook_vy)": ("hook_vx", "hook_vy"),
    "engagement (hook_engaged)": ("hook_engaged",),
    "all real-available (x, y, vx, vy, engaged)": SHARED,
}


def _by_domain(df: pd.DataFrame, keys: list[str], values) -> pd.DataFrame:
    """Mean and sd (ddof 1) of ``values`` per ``keys`` and domain, as columns sim_mean, sim_sd, real_mean, real_sd."""
    g = df.groupby(keys + ["domain"])[values].agg(["mean", "std"])
    return g.unstack("domain").reindex(columns=pd.MultiIndex.from_product([g.columns.get_level_values(0).unique(),
                                                                           ["mean", "std"], ["sim", "real"]]))


def gap_table(ft: pd.DataFrame, features=SHARED) -> pd.DataFrame:
    """``class, feature, sim_mean, sim_sd, real_mean, real_sd`` (and the difference) over every frame of each domain."""
    g = _by_domain(ft, ["label"], list(features)).reindex(range(len(NAMES)))
    rows = [{"class": NAMES[c], "feature": f,
             "sim_mean": g.loc[c, (f, "mean", "sim")], "sim_sd": g.loc[c, (f, "std", "sim")],
             "real_mean": g.loc[c, (f, "mean", "real")], "real_sd": g.loc[c, (f, "std", "real")]}
            for c in range(len(NAMES)) for f in features]
    df = pd.DataFrame(rows)
    df["diff"] = df["sim_mean"] - df["real_mean"]
    return df


def segment_durations(ft: pd.DataFrame) -> pd.DataFrame:
    """One row per labelled segment: ``domain, episode, class, frames`` (runs of one label within a recording)."""
    starts, ends, lab = runs_of(ft["label"].to_numpy(), episode_keys(ft))
    return pd.DataFrame({"domain": ft["domain"].to_numpy()[starts], "episode": ft["episode"].to_numpy()[starts],
                         "class": [NAMES[i] for i in lab], "frames": ends - starts})


def duration_table(ft: pd.DataFrame) -> pd.DataFrame:
    """Per class: mean and sd of segment length in frames in each domain, and their ratio."""
    g = _by_domain(segment_durations(ft), ["class"], ["frames"]).reindex(NAMES)["frames"]
    out = pd.DataFrame({"class": NAMES})
    for dom in ("sim", "real"):
        out[f"{dom}_mean"] = g[("mean", dom)].to_numpy()
        out[f"{dom}_sd"] = g[("std", dom)].to_numpy()
    out["sim / real"] = out["sim_mean"] / out["real_mean"]
    return out


# ---------------------------------------------------------------------------------------------
# Domain classifier
# ---------------------------------------------------------------------------------------------
def domain_windows(ft: pd.DataFrame, columns, width: int, per_domain: int, seed: int = 0):
    """(X, y, groups): up to ``per_domain`` W-frame windows of ``columns`` from each domain, flattened.

    Windows are edge-padded inside each recording (as the models' windows are); y is 1 for real;
    groups name the recording each window comes from.
    """
    rng = np.random.default_rng(seed)
    keys = episode_keys(ft)
    idx = window_index(keys, width)
    feats = ft[list(columns)].to_numpy(dtype=np.float32)
    dom = ft["domain"].to_numpy()
    take = []
    for d in ("sim", "real"):
        rows = np.flatnonzero(dom == d)
        if len(rows) > per_domain:
            rows = np.sort(rng.choice(rows, per_domain, replace=False))
        take.append(rows)
    rows = np.concatenate(take)
    X = feats[idx[rows]].reshape(len(rows), -1)
    return X, (dom[rows] == "real").astype(np.int64), keys[rows]


def _auc_ci(y: np.ndarray, score: np.ndarray, groups: np.ndarray, n_boot: int, seed: int) -> tuple[float, float, float]:
    """ROC AUC and its 95% interval from resampling recordings (groups) with replacement."""
    from sklearn.metrics import roc_auc_score

    auc = float(roc_auc_score(y, score))
    if not n_boot:
        return auc, np.nan, np.nan
    rng = np.random.default_rng(seed)
    ug, inv = np.unique(groups, return_inverse=True)
    members = [np.flatnonzero(inv == g) for g in range(len(ug))]
    gdom = np.array([y[m[0]] for m in members])
    sims, reals = np.flatnonzero(gdom == 0), np.flatnonzero(gdom == 1)
    boots = []
    for _ in range(n_boot):   # resample each domain's recordings separately, so both are always present
        pick = np.concatenate([rng.choice(sims, len(sims)), rng.choice(reals, len(reals))])
        rows = np.concatenate([members[g] for g in pick])
        boots.append(roc_auc_score(y[rows], score[rows]))
    lo, hi = np.percentile(boots, [2.5, 97.5])
    return auc, float(lo), float(hi)


def grouped_auc(X: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5, n_boot: int = 1000,
                seed: int = 0, max_iter: int = 200, workers: int = 1) -> tuple[float, float, float]:
    """Out-of-fold ROC AUC of gradient-boosted trees (folds grouped by ``groups``) and its 95% bootstrap interval.

    The interval resamples recordings (groups) with replacement, keeping every window of a
    drawn recording, so it reflects how many independent recordings the score rests on.
    ``workers`` > 1 fits the folds in that many one-thread processes (the same result).
    """
    (score,) = out_of_fold([(X, y, groups, folds, seed, max_iter, "domain classifier")], workers)
    score = score[:, 1]
    return _auc_ci(y, score, groups, n_boot, seed)


def domain_classifier(ft: pd.DataFrame, width: int = 11, per_domain: int = 20_000, feature_sets=None,
                      folds: int = 5, n_boot: int = 200, seed: int = 0, max_iter: int = 200,
                      single_frames: bool = True, workers: int = 1) -> pd.DataFrame:
    """``features, auc, auc_ci_low, auc_ci_high``: how separable the domains are on each set of shared columns.

    One row per feature set on W-frame windows (what the models see), and one on single frames.
    ``workers`` > 1: every fold of every set in one pool of that many one-thread processes (the
    same numbers; a toy table's five sets took 31.7 s in one process, 22.4 s with two workers).
    """
    sets = [(f"{name}, {width}-frame windows", cols, width) for name, cols in (feature_sets or FEATURE_SETS).items()]
    if single_frames:     # the same on single frames: what one frame alone gives away
        sets.append(("all real-available (x, y, vx, vy, engaged), single frames", SHARED, 1))
    data = [domain_windows(ft, cols, w, per_domain, seed) for _, cols, w in sets]
    scores = [p[:, 1] for p in out_of_fold([(X, y, g, folds, seed, max_iter, "domain classifier") for X, y, g in data],
                                           workers)]
    rows = []
    for (name, _, _), (X, y, g), score in zip(sets, data, scores):
        auc, lo, hi = _auc_ci(y, score, g, n_boot, seed)
        rows.append({"features": name, "auc": auc, "auc_ci_low": lo, "auc_ci_high": hi,
                     "windows (sim, real)": f"{int((y == 0).sum()):,}, {int((y == 1).sum()):,}"})
    return pd.DataFrame(rows)


# ---------------------------------------------------------------------------------------------
# Figure
# ---------------------------------------------------------------------------------------------
def real_label(ft: pd.DataFrame) -> str:
    """What the real rows are: "real (surrogate)", "real (recorded)" or, for a mix, "real"."""
    src = set(ft.loc[ft["domain"] == "real", "source"].astype(str))
    return f"real ({src.pop()})" if len(src) == 1 else "real"


def plot_gap(ft: pd.DataFrame, points_per_class: int = 1500, seed: int = 0):
    """Per-class segment-length distributions (top) and hook-position clouds (bottom), both domains."""
    import matplotlib.pyplot as plt

    real = real_label(ft)
    colours = {"sim": "#4C72B0", "real": "#DD8452"}
    fig = plt.figure(figsize=(15, 6.6))
    gs = fig.add_gridspec(2, len(NAMES), height_ratios=[1.0, 1.25], hspace=0.28, wspace=0.08,
                          top=0.88, bottom=0.1, left=0.05, right=0.99)
    ax = fig.add_subplot(gs[0, :])
    d = segment_durations(ft)
    pos = np.arange(len(NAMES))
    for off, dom in ((-0.2, "sim"), (0.2, "real")):
        data = [d.loc[(d["domain"] == dom) & (d["class"] == c), "frames"].to_numpy() for c in NAMES]
        keep = [i for i, x in enumerate(data) if len(x)]
        if not keep:
            continue
        bp = ax.boxplot([data[i] for i in keep], positions=pos[keep] + off, widths=0.34, patch_artist=True,
                        showfliers=False, manage_ticks=False)
        for b in bp["boxes"]:
            b.set(facecolor=colours[dom], alpha=0.75)
        for m in bp["medians"]:
            m.set(color="black")
        ax.plot([], [], color=colours[dom], lw=8, alpha=0.75, label=real if dom == "real" else "sim")
    ax.set_xticks(pos, NAMES)
    ax.set_ylabel("segment length (frames at 20 fps)")
    ax.set_title("How long each sub-action lasts (boxes: quartiles; whiskers 1.5 IQR)", loc="left", fontsize=10)
    ax.legend(loc="lower right", bbox_to_anchor=(1.0, 1.0), ncols=2, fontsize=9, frameon=False)
    rng = np.random.default_rng(seed)
    lab, dom = ft["label"].to_numpy(), ft["domain"].to_numpy()
    x, y = ft["hook_x"].to_numpy(), ft["hook_y"].to_numpy()
    for c, name in enumerate(NAMES):
        bx = fig.add_subplot(gs[1, c])
        for dname in ("sim", "real"):
            rows = np.flatnonzero((lab == c) & (dom == dname))
            if len(rows) > points_per_class:
                rows = rng.choice(rows, points_per_class, replace=False)
            bx.scatter(x[rows], y[rows], s=2, alpha=0.25, color=colours[dname], rasterized=True)
            if len(rows):
                bx.scatter([x[rows].mean()], [y[rows].mean()], s=60, marker="X", color=colours[dname],
                           edgecolor="black", linewidth=0.8, zorder=3)
        bx.plot([0, 1, 1, 0, 0], [0, 0, 1, 1, 0], color="grey", lw=0.8)
        bx.set(xlim=(-0.05, 1.12), ylim=(1.12, -0.05), aspect="equal", title=name)
        bx.tick_params(labelsize=7)
        if c:
            bx.set_yticklabels([])
    fig.text(0.5, 0.025, "hook position, normalised to the warp-frame box (x right, y toward the weaver); "
             f"X = class mean; blue sim, orange {real}", ha="center", fontsize=9)
    fig.suptitle("Domain gap on the shared features: durations and positions per sub-action", fontsize=12)
    return fig


def position_check(gap: pd.DataFrame, bound: float = 0.05) -> pd.DataFrame:
    """Per class: |sim mean - real mean| of hook_x and hook_y, and whether both are within ``bound``."""
    g = gap[gap["feature"].isin(["hook_x", "hook_y"])].pivot(index="class", columns="feature", values="diff").reindex(NAMES)
    out = pd.DataFrame({"class": NAMES, "|Δ hook_x|": g["hook_x"].abs().to_numpy(), "|Δ hook_y|": g["hook_y"].abs().to_numpy()})
    out["within"] = (out[["|Δ hook_x|", "|Δ hook_y|"]].max(axis=1) <= bound).map({True: f"yes (≤ {bound})", False: f"no (> {bound})"})
    return out


def describe(gap: pd.DataFrame, durations: pd.DataFrame, clf: pd.DataFrame, bound: float = 0.05) -> str:
    """Plain sentences on the measured gap (every number from the tables above)."""
    pc = position_check(gap, bound)
    worst = pc.assign(m=pc[["|Δ hook_x|", "|Δ hook_y|"]].max(axis=1)).sort_values("m", ascending=False).iloc[0]
    n_ok = int(pc["within"].str.startswith("yes").sum())
    v = gap[gap["feature"].isin(["hook_vx", "hook_vy"])]
    sd_ratio = float((v["sim_sd"] / v["real_sd"]).median())
    allr = clf[clf["features"].str.startswith("all") & clf["features"].str.contains("windows")]
    text = [f"Class-mean hook positions agree within {bound} normalised units in {n_ok} of {len(pc)} classes; the largest "
            f"difference is {worst['class']} ({worst['m']:.3f}).",
            f"Segments last {durations['sim / real'].min():.1f}–{durations['sim / real'].max():.1f}× longer in the simulator "
            f"(the robot's pace), and the per-class velocity spread in sim is {sd_ratio:.2f}× the real one (median over "
            "classes and axes).",
            ]
    if len(allr):
        r = allr.iloc[0]
        text.append(f"On all five shared columns a gradient-boosted classifier tells sim windows from real ones with AUC "
                    f"{r['auc']:.3f} (95% CI {r['auc_ci_low']:.3f}–{r['auc_ci_high']:.3f}, folds grouped by recording).")
    one = clf[clf["features"].str.contains("single frames")]
    if len(one):
        text.append(f"From single frames alone: AUC {one['auc'].iloc[0]:.3f}.")
    per = clf[~clf["features"].str.startswith("all")].sort_values("auc", ascending=False)
    if len(per):
        text.append("By channel (windows): " + "; ".join(f"{f.rsplit(', ', 1)[0]} {a:.3f}" for f, a in zip(per["features"], per["auc"])) + ".")
    return " ".join(text)

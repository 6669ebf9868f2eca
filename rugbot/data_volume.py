"""Kinematics against appearance on equal data: the paper's third future direction (§5.4 limitation 3, §5.5).

The paper's vision rows learn from about 3,500 real frames and its kinematic rows from 295,000
windows, and its third limitation says this confounds the comparison. Here every model learns from
the *same* frames at each training size, and is scored on *every* real test frame:

* **Kinematic rows** (``data_volume.models``): each trains through the run store on the windows
  centred on the chosen frames (a :class:`~rugbot.runs.RunSpec` with ``train_subset``); the rest
  of the clip is still there as the windows' context.
* **Appearance rows**: HOG + Linear (the offline row of Table 2) on the chosen frames' images --
  real frames from the clips' videos, sim frames from the rendered sim episodes
  (:mod:`rugbot.sim.video`). SigLIP + Linear the same way where its weights are present.

**Which frames** (:func:`training_rows`). The real pool is every real training frame, the sim pool
every rendered sim frame. Each pool is put in one seeded order -- first one frame of each class,
then the rest in a random permutation -- and a size takes its first frames, so a larger set holds
every smaller one and every class is present. ``real_only`` at size n: the first n real frames.
``mixed`` at size n: the first ``n * sim_share`` sim frames and the first ``n - n * sim_share``
real ones -- real_only's frames at the smaller size, plus sim frames. So the curves answer two
questions: at equal data, does kinematics still beat appearance (real_only against real_only);
and does sim data help appearance as it helps kinematics (mixed(n) against real_only at its real
part, the same real frames with sim frames added).

The sizes and the render budget are chosen for time, not for the result; the curve is reported
whole. The appearance domain gap (a robot arm against a hand-held hook) is measured as notebook 06
measures the kinematic one: a domain classifier, grouped by recording, on the HOG features.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot.errors import RugbotError
from rugbot.features import FrameTableError
from rugbot.params import Params
from rugbot.taxonomy import N_CLASSES

REGIMES = ("real_only", "mixed")
APPEARANCE = {"hog": "HOG + Linear", "siglip": "SigLIP + Linear"}
COLUMNS = ("Model", "kind", "Regime", "Size", "Real frames", "Sim frames", "Steps", "Test macro-F1", "CI low", "CI high", "Status")


class DataVolumeError(RugbotError, ValueError):
    """A data-volume comparison that cannot be made; ``str()`` says why in one line."""


# ---------------------------------------------------------------------------------- the frames
def _order(labels: np.ndarray, seed: int) -> np.ndarray:
    """A seeded order of positions 0..n-1: the first position of each class (in permutation order), then the rest."""
    perm = np.random.default_rng(seed).permutation(len(labels))
    _, first = np.unique(labels[perm], return_index=True)
    lead = perm[np.sort(first)]
    return np.concatenate([lead, perm[~np.isin(perm, lead)]])


def pools(frame_table: pd.DataFrame, train: np.ndarray, subset: dict) -> tuple[np.ndarray, np.ndarray]:
    """Row positions of the real pool and the sim pool among ``train`` rows, each in its seeded order."""
    dom, ep = frame_table["domain"].to_numpy(), frame_table["episode"].astype(str).to_numpy()
    lab, fr = frame_table["label"].to_numpy(), frame_table["frame"].to_numpy()
    real = np.flatnonzero(train & (dom == "real"))
    sim = np.flatnonzero(train & (dom == "sim") & np.isin(ep, list(subset["sim_episodes"])) & (fr % subset["every"] == 0))
    seed = int(subset["seed"])
    return real[_order(lab[real], seed)], sim[_order(lab[sim], seed + 1)]


def training_rows(frame_table: pd.DataFrame, train: np.ndarray, subset: dict, name: str = "frame table") -> np.ndarray:
    """The training rows a ``train_subset`` names (sorted): the first ``real`` of the real pool and the
    first ``sim`` of the sim pool (see the module docstring)."""
    real, sim = pools(frame_table, train, subset)
    for what, pool, n in (("real", real, subset["real"]), ("sim", sim, subset["sim"])):
        if n > len(pool):
            raise FrameTableError(f"{name}: data_volume asks for {n} {what} training frames, the pool has {len(pool)}")
    rows = np.sort(np.concatenate([real[:subset["real"]], sim[:subset["sim"]]]))
    if len(np.unique(frame_table["label"].to_numpy()[rows])) < N_CLASSES:
        raise FrameTableError(f"{name}: data_volume's {len(rows)} training frames leave a class without a frame")
    return rows


def composition(size: int, regime: str, sim_share: float) -> tuple[int, int]:
    """(real frames, sim frames) of one point of the curves."""
    if regime == "real_only":
        return size, 0
    n_sim = int(round(size * sim_share))
    return size - n_sim, n_sim


def _subset(params: Params, n_real: int, n_sim: int) -> dict:
    from rugbot.sim.table import episode_id
    from rugbot.sim.video import episode_indices

    return {"real": int(n_real), "sim": int(n_sim), "sim_episodes": [episode_id(int(i)) for i in episode_indices(params)],
            "every": params.data_volume.render_every, "seed": params.seed}


def plan(params: Params, frame_table: pd.DataFrame) -> pd.DataFrame:
    """Every point of the curves: ``Regime, Size, Real frames, Sim frames, subset, Status`` ("" = can run)."""
    from rugbot.runs import regime_rows

    dv = params.data_volume
    real, sim = pools(frame_table, regime_rows(frame_table, "mixed")["train"], _subset(params, 0, 0))   # the same for every point
    rows = []
    for regime in REGIMES:
        for size in dv.sizes:
            n_real, n_sim = composition(size, regime, dv.sim_share)
            sub = _subset(params, n_real, n_sim)
            status = ""
            if n_real > len(real):
                status = f"not run (only {len(real):,} real training frames)"
            elif n_sim > len(sim):
                status = f"not run (only {len(sim):,} rendered sim frames: data_volume.render_episodes, render_every)"
            rows.append({"Regime": regime, "Size": size, "Real frames": n_real, "Sim frames": n_sim, "subset": sub, "Status": status})
    return pd.DataFrame(rows)


def specs(params: Params, frame_table: pd.DataFrame) -> dict:
    """The kinematic runs of the curves, keyed (model, regime, size); points that cannot run are left out (:func:`plan` says why)."""
    from dataclasses import replace

    from rugbot.runs import make_spec

    out = {}
    for _, pt in plan(params, frame_table).iterrows():
        if pt["Status"]:
            continue
        for m in params.data_volume.models:
            spec = make_spec(params, frame_table, m, pt["Regime"])
            out[(m, pt["Regime"], int(pt["Size"]))] = replace(spec, train_subset=pt["subset"])
    return out


# ---------------------------------------------------------------------------------- appearance
def frames(params: Params, frame_table: pd.DataFrame, clips, sim_videos: pd.DataFrame) -> pd.DataFrame:
    """Every frame an appearance row reads, with ``video`` (and ``video_frame`` for sim rows) and ``use``:
    ``train`` (in some training set; ``order`` is its place in its pool's order) or ``test``."""
    from rugbot.runs import regime_rows
    from rugbot.sim.video import frame_rows
    from rugbot.vision.frames import real_pool

    pl = plan(params, frame_table)
    ok = pl[pl["Status"] == ""]
    if ok.empty:
        raise DataVolumeError("data_volume: no size of the curves can run (" + "; ".join(sorted(set(pl["Status"]))) + ")")
    train = regime_rows(frame_table, "mixed")["train"]
    real, sim = pools(frame_table, train, ok["subset"].iloc[0])
    n_real, n_sim = int(ok["Real frames"].max()), int(ok["Sim frames"].max())
    parts = []
    for pool, n in ((real, n_real), (sim, n_sim)):
        t = frame_table.iloc[pool[:n]].copy()
        t["order"] = np.arange(len(t))
        parts.append(t)
    videos = real_pool(frame_table, clips)[["episode", "frame", "video"]]
    real_rows = parts[0].merge(videos, on=["episode", "frame"], how="inner")
    test = frame_table[(frame_table["domain"] == "real") & (frame_table["split"] == "test")].merge(videos, on=["episode", "frame"], how="inner")
    return pd.concat([real_rows.assign(use="train", video_frame=real_rows["frame"]),
                      frame_rows(parts[1], sim_videos).assign(use="train"),
                      test.assign(use="test", order=-1, video_frame=test["frame"])], ignore_index=True)


def _fit_predict(X, train: np.ndarray, y: np.ndarray, test: np.ndarray, vp, seed: int) -> tuple[np.ndarray, bool]:
    """One appearance head (Table 2's HOG row's: ``vision.probe_C``, ``probe_max_iter``, balanced) fitted
    on rows ``train`` of ``X`` (an array, or the path of one saved with ``np.save``) and its test predictions."""
    from threadpoolctl import threadpool_limits

    from rugbot.vision import heads as H

    if not isinstance(X, np.ndarray):
        X = np.load(X, mmap_mode="r")
    head, converged = H.fit(H.head_from_params("linear", vp, seed), np.asarray(X[train]), y, balanced=vp.balanced)
    with threadpool_limits(1):
        return head.predict(np.asarray(X[test], np.float32)), converged


def appearance_rows(params: Params, fr: pd.DataFrame, X: np.ndarray, ok: np.ndarray, model: str) -> list[dict]:
    """One row per point of the curves for an appearance head on features ``X`` of ``fr`` (``ok``: decoded).

    Each head is fitted in one thread; with ``experiments.workers`` > 1 the heads are fitted in that
    many spawned processes, largest first, reading ``X`` from a memory-mapped copy (the same fits)."""
    from rugbot.metrics import bootstrap_ci, macro_f1

    dv, vp, workers = params.data_volume, params.vision, params.experiments.workers
    y, dom, order = fr["label"].to_numpy(), fr["domain"].to_numpy(), fr["order"].to_numpy()
    test = np.flatnonzero((fr["use"] == "test").to_numpy() & ok)
    clips = fr["episode"].to_numpy()[test]
    rows, jobs = [], {}
    for regime in REGIMES:
        for size in dv.sizes:
            n_real, n_sim = composition(size, regime, dv.sim_share)
            tr = (fr["use"] == "train").to_numpy() & ok & (((dom == "real") & (order < n_real)) | ((dom == "sim") & (order < n_sim)))
            rows.append({"Model": APPEARANCE[model], "kind": "appearance", "Regime": regime, "Size": size,
                         "Real frames": n_real, "Sim frames": n_sim})
            if int(((dom == "real") & tr).sum()) < n_real or int(((dom == "sim") & tr).sum()) < n_sim:
                rows[-1]["Status"] = "not run (fewer decoded frames than the size)"
            else:
                jobs[len(rows) - 1] = np.flatnonzero(tr)
    order_ = sorted(jobs, key=lambda i: -len(jobs[i]))
    if workers > 1 and len(jobs) > 1:
        import os
        import tempfile
        from concurrent.futures import ProcessPoolExecutor

        from rugbot.workers import pool_options
        with tempfile.TemporaryDirectory(prefix="rugbot-dv-") as d:
            path = os.path.join(d, "X.npy")
            np.save(path, np.asarray(X, np.float32))
            with ProcessPoolExecutor(min(workers, len(jobs)), **pool_options(kind="scikit-learn")) as ex:
                got = list(ex.map(_fit_predict, *zip(*[(path, jobs[i], y[jobs[i]], test, vp, params.seed) for i in order_])))
    else:
        got = [_fit_predict(X, jobs[i], y[jobs[i]], test, vp, params.seed) for i in order_]
    for i, (pred, converged) in zip(order_, got):
        lo, hi = bootstrap_ci(y[test], pred, clips, n_boot=dv.bootstrap, seed=params.seed)
        rows[i].update({"Test macro-F1": macro_f1(y[test], pred), "CI low": lo, "CI high": hi,
                        "Status": "run" if converged else "run (solver did not converge)"})
    return rows


def _not_run_rows(params: Params, model: str, status: str) -> list[dict]:
    dv = params.data_volume
    return [{"Model": APPEARANCE[model], "kind": "appearance", "Regime": r, "Size": s,
             "Real frames": composition(s, r, dv.sim_share)[0], "Sim frames": composition(s, r, dv.sim_share)[1], "Status": status}
            for r in REGIMES for s in dv.sizes]


# ---------------------------------------------------------------------------------- the table
def kinematic_rows(params: Params, frame_table: pd.DataFrame, results: dict) -> list[dict]:
    """One row per point of the curves for each kinematic model (its stored run, or why it did not run)."""
    from rugbot.models import label as model_label

    rows = []
    for _, pt in plan(params, frame_table).iterrows():
        for m in params.data_volume.models:
            row = {"Model": model_label(m, params.windows.width), "kind": "kinematic", "Regime": pt["Regime"],
                   "Size": int(pt["Size"]), "Real frames": int(pt["Real frames"]), "Sim frames": int(pt["Sim frames"])}
            r = results.get((m, pt["Regime"], int(pt["Size"])))
            if r is None:
                rows.append({**row, "Status": pt["Status"] or "not run"})
                continue
            lo, hi = r.ci(params.data_volume.bootstrap, params.seed)
            eng = r.spec["train"]   # the engine the run trained with ({} for logistic regression)
            # the paper's epochs at every size: a small set is also few optimiser steps
            steps = eng["epochs"] * -(-r.train_windows // eng["batch_size"]) if eng else None
            rows.append({**row, "Steps": steps, "Test macro-F1": r.macro_f1, "CI low": lo, "CI high": hi, "Status": "run"})
    return rows


def run(params: Params, frame_table: pd.DataFrame, clips, results: dict, progress: bool = True):
    """The curves' table (:data:`COLUMNS`), the appearance frames and their HOG features, and notes."""
    from rugbot.sim.video import videos
    from rugbot.vision import appearance, siglip
    from rugbot.vision.frames import resolve
    from rugbot.vision.table import _rel
    from rugbot.vision.weights import HUB_REPOS, WeightsError, WeightsMissing, locate

    vids = videos(params, progress=progress)
    fr = frames(params, frame_table, clips, vids)
    hog = appearance.hog_features(fr, size=params.vision.hog_size, progress=progress)
    rows = kinematic_rows(params, frame_table, results) + appearance_rows(params, fr, hog.X, hog.ok, "hog")
    notes = [f"HOG of {len(fr):,} frames ({int((fr['domain'] == 'sim').sum()):,} rendered sim, "
             f"{int(((fr['domain'] == 'real') & (fr['use'] == 'train')).sum()):,} real training, "
             f"{int((fr['use'] == 'test').sum()):,} real test); {hog.report.line()}."]
    try:
        emb = siglip.embeddings(locate(resolve(params.vision.siglip_dir), HUB_REPOS["siglip"]), fr,
                                batch_size=params.vision.batch_size, progress=progress)
        rows += appearance_rows(params, fr, emb.X, emb.ok, "siglip")
    except (WeightsMissing, WeightsError) as e:
        rows += _not_run_rows(params, "siglip", "not run (weights)")
        notes.append(f"SigLIP + Linear not run: {_rel(e)}. See the README (vision weights) for how to place them.")
    table = pd.DataFrame(rows).reindex(columns=list(COLUMNS))
    table["Steps"] = pd.Series([None if pd.isna(v) else int(v) for v in table["Steps"]], dtype=object)   # blank where none
    return table, fr, hog, notes


def domain_gap(params: Params, fr: pd.DataFrame, X: np.ndarray, ok: np.ndarray, components: int = 64) -> pd.DataFrame:
    """How well HOG tells a rendered sim frame from a real one: gradient-boosted trees on the HOG's first
    ``components`` principal components (fitted on both domains' frames, without their domain), out of
    fold with folds grouped by recording, ROC AUC with its 95% interval over recordings (as notebook 06)."""
    from sklearn.decomposition import PCA

    from rugbot.domain import grouped_auc
    from rugbot.vision.frames import strided

    sp = params.sensitivity
    pick = []
    for d in ("sim", "real"):
        pos = np.flatnonzero((fr["domain"] == d).to_numpy() & ok)
        pick.append(pos[strided(len(pos), params.data_volume.domain_frames)])
    pos = np.concatenate(pick)
    recs = [fr["episode"].to_numpy()[p] for p in pick]
    if min(len(np.unique(r)) for r in recs) < 2:
        raise DataVolumeError("data_volume: the domain classifier needs decoded frames of at least two recordings of each "
                              f"domain (sim {len(np.unique(recs[0]))}, real {len(np.unique(recs[1]))}; data_volume.render_episodes)")
    Z = PCA(n_components=min(components, len(pos) - 1, X.shape[1]), random_state=params.seed).fit_transform(X[pos])
    y = (fr["domain"].to_numpy()[pos] == "real").astype(int)
    groups = fr["episode"].astype(str).to_numpy()[pos]
    auc, lo, hi = grouped_auc(Z, y, groups, folds=min(sp.folds, len(np.unique(groups[y == 0])), len(np.unique(groups[y == 1]))),
                              n_boot=params.data_volume.bootstrap, seed=params.seed, max_iter=sp.max_iter)
    return pd.DataFrame([{"features": f"HOG ({X.shape[1]}-d), first {Z.shape[1]} principal components, single frames",
                          "auc": auc, "auc_ci_low": lo, "auc_ci_high": hi,
                          "frames (sim, real)": f"{len(pick[0]):,}, {len(pick[1]):,}",
                          "recordings (sim, real)": f"{len(np.unique(groups[y == 0]))}, {len(np.unique(groups[y == 1]))}"}])


# ---------------------------------------------------------------------------------- figures, words
def plot(table: pd.DataFrame):
    """Test macro-F1 against training frames: one colour a model, solid real only, dashed mixed, 95% bands."""
    import matplotlib.pyplot as plt

    t = table[table["Status"].astype(str).str.startswith("run")]
    fig, ax = plt.subplots(figsize=(8.5, 5.2))
    colours = dict(zip(t["Model"].unique(), plt.get_cmap("tab10").colors))
    for (model, regime), g in t.groupby(["Model", "Regime"], sort=False):
        g = g.sort_values("Size")
        ls = "-" if regime == "real_only" else "--"
        ax.plot(g["Size"], g["Test macro-F1"], ls, marker="o" if regime == "real_only" else "s", ms=4,
                color=colours[model], label=f"{model}, {regime.replace('_', ' ')}")
        ax.fill_between(g["Size"], g["CI low"], g["CI high"], color=colours[model], alpha=0.08)
    ax.set_xscale("log")
    sizes = sorted(t["Size"].unique())
    ax.set_xticks(sizes, [f"{v:,}" for v in sizes])
    ax.minorticks_off()
    ax.set_xlabel("training frames (mixed: half of them rendered sim frames)")
    ax.set_ylabel("test macro-F1 (every real test frame)")
    ax.set_title("Kinematics against appearance on equal data (95% intervals over test clips)", fontsize=11)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7.5, ncol=2, loc="best")
    fig.tight_layout()
    return fig


def side_by_side(params: Params, fr: pd.DataFrame, label: int = 1):
    """A rendered sim frame and a real (surrogate) frame of the same sub-action, side by side; on the sim
    frame, where its feature row puts the hook tip (x, y back through the warp-frame box: a projection check)."""
    import matplotlib.pyplot as plt

    from rugbot.sim.episode import Context
    from rugbot.sim.video import box_px
    from rugbot.taxonomy import NAMES
    from rugbot.vision.frames import iter_frames

    u0, v0, u1, v1 = box_px(Context(params).scene, params.recordings.width, params.recordings.height)

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.3))
    for ax, dom in zip(axes, ("sim", "real")):
        cand = fr[(fr["domain"] == dom) & (fr["label"] == label)]
        if cand.empty:
            ax.set_axis_off()
            continue
        row = cand.iloc[[len(cand) // 2]]
        for _, img in iter_frames(row):
            ax.imshow(img)
        r = row.iloc[0]
        if dom == "sim":
            ax.plot([u0 + r["hook_x"] * (u1 - u0)], [v0 + r["hook_y"] * (v1 - v0)], marker="+", ms=16, mew=2, color="#00ff66")
        ax.set_title(f"{'rendered sim' if dom == 'sim' else 'real (surrogate)'}: {r['episode']} frame {int(r['frame'])}, "
                     f"{NAMES[label]}" + (" (green +: the feature row's hook tip)" if dom == "sim" else ""), fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    return fig


def _at(t: pd.DataFrame, model: str, regime: str, size: int, col: str = "Test macro-F1") -> float:
    v = t[(t["Model"] == model) & (t["Regime"] == regime) & (t["Size"] == size)][col]
    return float(v.iloc[0]) if len(v) and pd.notna(v.iloc[0]) else float("nan")


def describe(table: pd.DataFrame, gap: pd.DataFrame | None = None, sim_share: float = 0.5) -> str:
    """The answer to the paper's question at the sizes measured, read from the table."""
    t = table[table["Status"].astype(str).str.startswith("run")]
    if t.empty:
        return "No point of the curves ran."
    kin = t[t["kind"] == "kinematic"]["Model"].unique().tolist()
    hog = APPEARANCE["hog"]
    out = []
    sizes = sorted(set(t[(t["Model"] == hog) & (t["Regime"] == "real_only")]["Size"]))
    diffs = []
    for s in sizes:
        best = max(kin, key=lambda m: np.nan_to_num(_at(t, m, "real_only", s), nan=-1))
        clear = _at(t, best, "real_only", s, "CI low") > _at(t, hog, "real_only", s, "CI high")
        behind = _at(t, best, "real_only", s, "CI high") < _at(t, hog, "real_only", s, "CI low")
        diffs.append((s, best, _at(t, best, "real_only", s) - _at(t, hog, "real_only", s), clear, behind))
    if diffs:
        wins = sum(d > 0 for _, _, d, _, _ in diffs)
        clear = [f"{s:,}" for s, _, _, c, _ in diffs if c]
        behind = [f"{s:,}" for s, _, _, _, b in diffs if b]
        out.append(f"**At equal data, real frames only:** the best kinematic model scores above {hog} at {wins} of "
                   f"{len(sizes)} sizes ({'; '.join(f'{s:,}: {m} {d:+.3f}' for s, m, d, _, _ in diffs)}), with the 95% "
                   f"intervals apart at {', '.join(clear) if clear else 'none'}" + (f" and {hog} ahead at {', '.join(behind)}" if behind else "")
                   + ". Where they overlap, equal data leaves kinematics and appearance level.")
    lines = []
    for m in kin + [hog]:
        pairs = []
        for s in sorted(set(t[(t["Model"] == m) & (t["Regime"] == "mixed")]["Size"])):
            a, b = _at(t, m, "mixed", s), _at(t, m, "real_only", int(round(s * (1 - sim_share))))
            if np.isfinite(a) and np.isfinite(b):
                pairs.append(a - b)
        if pairs:
            lines.append(f"{m} {np.mean(pairs):+.3f} ({min(pairs):+.3f} to {max(pairs):+.3f} over {len(pairs)} sizes)")
    if lines:
        out.append("**Adding rendered sim frames** to the same real frames (mixed at n against real only at its real part) "
                   "changes test macro-F1 by, on average: " + "; ".join(lines) + ". The networks train the paper's fixed "
                   "epochs, so mixed at n also takes twice the optimiser steps of real only at its real part: their gain "
                   "mixes sim data with longer training. The linear heads (the windowed LogReg, HOG) are fitted until their "
                   "solver converges and have no such confound.")
    big = max(sizes) if sizes else None
    if big is not None:
        sub = [f"{m} {_at(t, m, 'mixed', big) - _at(t, m, 'real_only', big):+.3f}" for m in kin + [hog]
               if np.isfinite(_at(t, m, "mixed", big) - _at(t, m, "real_only", big))]
        if sub:
            out.append(f"**Replacing real frames by sim frames** at {big:,} (mixed against real only, the same size): "
                       + "; ".join(sub) + ".")
    if gap is not None and len(gap):
        g = gap.iloc[0]
        out.append(f"**The appearance gap:** a domain classifier on HOG tells a rendered sim frame from a real one at ROC AUC "
                   f"{g['auc']:.3f} ({g['auc_ci_low']:.3f}-{g['auc_ci_high']:.3f}); 0.5 would be indistinguishable.")
    return "\n\n".join(out)

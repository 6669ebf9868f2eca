"""The experiment sections' tables and figures (paper §4.2-4.4, §5.3; Tables 3-4, Figure 6).

Each builder takes the results of one section (:func:`rugbot.grid.run_section`) and returns a
DataFrame with our numbers beside the paper's. Intervals are 95% bootstrap intervals over test
clips (:meth:`rugbot.runs.RunResult.ci`).
"""
from __future__ import annotations

import textwrap

import numpy as np
import pandas as pd

from rugbot import metrics, paper
from rugbot.features import ABLATION_LABELS, FEATURE_NAMES, REAL_ZERO_MASK, ablation_mask
from rugbot.models import label as model_label
from rugbot.runs import RunResult
from rugbot.taxonomy import ABBREVS, NAMES

REGIME_LABELS = {"real_only": "Real only", "synthetic_only": "Synthetic only", "mixed": "Mixed"}
TABLE3_REGIMES = {"mixed": "Mixed", "real_only": "Real-only"}   # Table 3's two regimes and their column prefixes


def _ci(r: RunResult, n_boot: int) -> tuple[float, float]:
    return r.ci(n_boot) if n_boot else (float("nan"), float("nan"))


def table3_ablation(results: dict[tuple, RunResult], n_boot: int = 1000) -> pd.DataFrame:
    """Table 3: Transformer F1 per ablation and Δ against the full baseline of its regime, both regimes."""
    rows = []
    ablations = list(dict.fromkeys(a for _, a in results))
    for a in ablations:
        row = {"Ablation": ABLATION_LABELS[a], "ablation": a}
        for reg, tag in TABLE3_REGIMES.items():
            r, base = results.get((reg, a)), results.get((reg, "full"))
            if r is None:
                continue
            lo, hi = _ci(r, n_boot)
            row[f"{tag} F1"] = r.macro_f1
            row[f"{tag} 95% CI"] = f"{lo:.3f}–{hi:.3f}" if n_boot else ""
            row[f"{tag} Δ"] = np.nan if a == "full" or base is None else r.macro_f1 - base.macro_f1
            row[f"{tag} F1 (paper)"] = paper.TABLE3[reg].get(a, np.nan)
            row[f"{tag} Δ (paper)"] = np.nan if a == "full" else paper.TABLE3[reg][a] - paper.TABLE3[reg]["full"]
        rows.append(row)
    return pd.DataFrame(rows)


def table4_regimes(results: dict[tuple, RunResult], n_boot: int = 1000) -> pd.DataFrame:
    """Table 4: the Transformer by training regime, tested on the real test split.

    Keys ``(regime,)`` are the paper's rows; ``(regime, "shared_only")`` rows train on the
    domain-shared columns only (§5.5's future work) and are marked as not in the paper, with the
    paper's all-feature number for the same regime beside them.
    """
    rows = []
    for key, r in results.items():
        reg, abl = key[0], (key[1] if len(key) > 1 else "full")
        lo, hi = _ci(r, n_boot)
        shared = abl == "shared_only"
        rows.append({"Regime": REGIME_LABELS[reg] + (", shared features only (not in paper)" if shared else ""),
                     "regime": reg if not shared else f"{reg}/shared_only", "Train windows": r.train_windows,
                     "Test F1": r.macro_f1, "95% CI low": lo, "95% CI high": hi, "Val F1": r.val_macro_f1,
                     "Train windows (paper)": np.nan if shared else paper.TABLE4_TRAIN_WINDOWS[reg],
                     "Test F1 (paper)": np.nan if shared else paper.TABLE4[reg],
                     "Paper, same regime, all 13 features": paper.TABLE4[reg] if shared else np.nan})
    df = pd.DataFrame(rows)
    df["Train windows (paper)"] = df["Train windows (paper)"].astype("Int64")
    return df


def real_only_models(results: dict[tuple, RunResult], mixed: dict[tuple, RunResult] | None = None,
                     n_boot: int = 1000) -> pd.DataFrame:
    """§4.3: the real-only test F1 of every architecture (and its mixed score when given)."""
    rows = []
    for (m,), r in results.items():
        lo, hi = _ci(r, n_boot)
        row = {"Model": model_label(m, r.spec["width"]), "model": m, "Train windows": r.train_windows, "Real-only F1": r.macro_f1,
               "95% CI low": lo, "95% CI high": hi, "Real-only F1 (paper)": paper.REAL_ONLY_BY_MODEL.get(m, np.nan)}
        if mixed and (m,) in mixed:
            row["Mixed F1"] = mixed[(m,)].macro_f1
            row["Mixed F1 (paper)"] = paper.TABLE2[m]
        rows.append(row)
    return pd.DataFrame(rows)


def seeds_table(results: dict[tuple, RunResult], n_boot: int = 1000) -> pd.DataFrame:
    """§4.4: the mixed Transformer per seed: test F1, interval, weakest class; then mean ± std and range."""
    rows = []
    for (s,), r in results.items():
        pc = pd.DataFrame(r.test["per_class"])
        weakest = pc.loc[pc["f1"].idxmin()]
        lo, hi = _ci(r, n_boot)
        rows.append({"Seed": str(s), "Test F1": r.macro_f1, "95% CI low": lo, "95% CI high": hi,
                     "Weakest class": weakest["class"], "Weakest F1": float(weakest["f1"])})
    df = pd.DataFrame(rows)
    f1 = df["Test F1"].to_numpy()
    summary = {"Seed": "mean ± std", "Test F1": f1.mean(), "95% CI low": np.nan, "95% CI high": np.nan,
               "Weakest class": f"± {f1.std(ddof=1) if len(f1) > 1 else 0.0:.3f} (range {f1.min():.3f}–{f1.max():.3f})",
               "Weakest F1": np.nan}
    paper_row = {"Seed": "paper", "Test F1": paper.SEEDS["mean"], "95% CI low": np.nan, "95% CI high": np.nan,
                 "Weakest class": f"± {paper.SEEDS['spread']:.3f} (range {paper.SEEDS['min']:.3f}–{paper.SEEDS['max']:.3f}); "
                                  f"weakest {paper.SEEDS['weakest_class']}",
                 "Weakest F1": np.nan}
    return pd.concat([df, pd.DataFrame([summary, paper_row])], ignore_index=True)


def confusion_summary(r: RunResult) -> tuple[np.ndarray, pd.DataFrame, pd.DataFrame]:
    """Row-normalised confusion, per-class table (with the paper's values), and off-diagonals ranked."""
    cm = metrics.confusion(r.y_true, r.y_pred, normalize=True)
    pc = metrics.per_class(r.y_true, r.y_pred)
    pc["f1 (paper)"] = [paper.PER_CLASS_F1.get(n, np.nan) for n in NAMES]
    pc["recall (paper)"] = [paper.PER_CLASS_RECALL.get(n, np.nan) for n in NAMES]
    off = [(NAMES[i], NAMES[j], cm[i, j]) for i in range(len(NAMES)) for j in range(len(NAMES)) if i != j]
    off = pd.DataFrame(off, columns=["true", "predicted", "fraction of true row"])
    off = off.sort_values("fraction of true row", ascending=False, kind="stable").reset_index(drop=True)
    off["paper"] = [paper.TOP_CONFUSIONS.get((t, p), np.nan) for t, p in zip(off["true"], off["predicted"])]
    return cm, pc, off


def fig6_confusion(r: RunResult, title: str | None = None, real: str = "real"):
    """Figure 6: the row-normalised confusion matrix, with per-class F1 and recall beside it."""
    import matplotlib.pyplot as plt
    import seaborn as sns

    cm, pc, off = confusion_summary(r)
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1.25, 1]})
    sns.heatmap(cm * 100, annot=True, fmt=".1f", cmap="Blues", vmin=0, vmax=100, square=True, cbar_kws={"label": "% of true class"},
                xticklabels=ABBREVS, yticklabels=ABBREVS, ax=ax, annot_kws={"fontsize": 8})
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(f"Row-normalised confusion (diagonal = recall)\nmacro-F1 {r.macro_f1:.3f}")
    y = np.arange(len(NAMES))
    bx.barh(y - 0.2, pc["f1"], height=0.4, label="F1 (ours)", color="#4C72B0")
    bx.barh(y + 0.2, pc["recall"], height=0.4, label="recall (ours)", color="#DD8452")
    bx.scatter(pc["f1 (paper)"], y - 0.2, marker="|", s=200, color="black", label="paper", zorder=3)
    bx.scatter(pc["recall (paper)"], y + 0.2, marker="|", s=200, color="black", zorder=3)
    bx.set_yticks(y, NAMES)
    bx.invert_yaxis()
    bx.set_xlim(0, 1)
    bx.set_xlabel("score")
    bx.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncols=3, fontsize=8, frameon=False)  # below: bars reach 1.0
    top = off.head(2)
    bx.set_title("Per-class F1 and recall\nlargest confusions: " +
                 ", ".join(f"{t}→{p} {v:.1%}" for t, p, v in top[["true", "predicted", "fraction of true row"]].itertuples(index=False)),
                 fontsize=10)
    fig.suptitle(f"Figure 6 · {title or f'Transformer, mixed training, {real} test'}", fontsize=11)
    fig.tight_layout()
    return fig


def plot_ablation_deltas(t3: pd.DataFrame):
    """Δ F1 per ablation against its regime's baseline, ours beside the paper's, both regimes."""
    import matplotlib.pyplot as plt

    t = t3[t3["ablation"] != "full"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    y = np.arange(len(t))
    for ax, tag in zip(axes, TABLE3_REGIMES.values()):
        if f"{tag} Δ" not in t:
            ax.set_visible(False)
            continue
        ax.barh(y - 0.2, t[f"{tag} Δ"], height=0.4, color="#4C72B0", label="ours")
        ax.barh(y + 0.2, t[f"{tag} Δ (paper)"], height=0.4, color="#BBBBBB", label="paper")
        ax.axvline(0, color="black", lw=0.8)
        ax.set_yticks(y, t["Ablation"])
        ax.invert_yaxis()
        ax.set_xlabel("Δ macro-F1 vs full baseline")
        ax.set_title(f"{tag}: baseline F1 {t3.loc[t3['ablation'] == 'full', f'{tag} F1'].iloc[0]:.3f} "
                     f"(paper {t3.loc[t3['ablation'] == 'full', f'{tag} F1 (paper)'].iloc[0]:.3f})")
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle("Table 3 · feature ablations (Transformer, real test)")
    fig.tight_layout()
    return fig


def describe_ablation(t3: pd.DataFrame) -> str:
    """Plain sentences on which groups matter most in each regime, ours vs the paper's."""
    out = []
    singles = t3[~t3["ablation"].isin(["full", "no_hook_kin"])]
    for tag in TABLE3_REGIMES.values():
        if f"{tag} Δ" not in t3:
            continue
        ours = singles.sort_values(f"{tag} Δ")
        theirs = singles.sort_values(f"{tag} Δ (paper)")
        kin = t3.loc[t3["ablation"] == "no_hook_kin"]
        out.append(f"**{tag}.** Largest single-group drop here: *{ours['Ablation'].iloc[0]}* (Δ {ours[f'{tag} Δ'].iloc[0]:+.3f}); "
                   f"in the paper: *{theirs['Ablation'].iloc[0]}* (Δ {theirs[f'{tag} Δ (paper)'].iloc[0]:+.3f}). "
                   + (f"Without any hook kinematics: F1 {kin[f'{tag} F1'].iloc[0]:.3f} (paper {kin[f'{tag} F1 (paper)'].iloc[0]:.3f})."
                      if len(kin) else ""))
    out.append("In the real-only regime the orientation and arm-joint columns are zero in every training and test row, "
               "so zeroing them changes no input: with the same seed those runs are the baseline run, and their Δ is exactly 0. "
               "The paper's −0.002 and −0.017 for them are therefore run-to-run noise.")
    kept = ablation_mask("no_hook_kin").astype(bool)
    live = [n for n, k, z in zip(FEATURE_NAMES, kept, np.asarray(REAL_ZERO_MASK, bool)) if k and not z]
    if not live:
        out.append("Without hook kinematics the columns left (" + ", ".join(n for n, k in zip(FEATURE_NAMES, kept) if k)
                   + ") are exactly those written as zeros in real rows (Table 1), so every real test window is all zeros and "
                   "any model, mixed or real-only, predicts one constant class: macro-F1 is that class's F1 divided by 7. "
                   "The paper's mixed 0.829 for this row cannot come from the feature contract as its Table 1 states it.")
    return "\n\n".join(out)


def plot_regimes(t4: pd.DataFrame, ro: pd.DataFrame):
    """Table 4 and §4.3 as bars: ours with intervals, the paper's as markers."""
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 4))
    for a, t, label, f1, paper_col in ((ax, t4, "Regime", "Test F1", "Test F1 (paper)"),
                                      (bx, ro, "Model", "Real-only F1", "Real-only F1 (paper)")):
        x = np.arange(len(t))
        err = np.vstack([t[f1] - t["95% CI low"], t["95% CI high"] - t[f1]])
        a.bar(x, t[f1], yerr=np.nan_to_num(err), capsize=4, color="#4C72B0", label="ours (95% CI over test clips)")
        a.scatter(x, t[paper_col], marker="_", s=600, color="black", label="paper", zorder=3)
        ref = "Paper, same regime, all 13 features"
        if ref in t and t[ref].notna().any():     # rows not in the paper: the paper's all-feature number for comparison
            a.scatter(x, t[ref], marker="_", s=600, color="grey", label="paper, same regime, all 13 features", zorder=3)
        a.set_xticks(x, [textwrap.fill(str(s), 14) for s in t[label]], fontsize=8)
        a.set_ylim(0, 1.15)
        a.set_ylabel("real-test macro-F1")
        a.legend(fontsize=8, loc="upper right", framealpha=0.9)
    ax.set_title("Table 4 · Transformer by training regime")
    bx.set_title("§4.3 · every architecture, real-only training")
    fig.tight_layout()
    return fig


def describe_regimes(t4: pd.DataFrame, ro: pd.DataFrame) -> str:
    f = t4.set_index("regime")["Test F1"]
    paper_rows = [r for r in f.index if r in REGIME_LABELS]
    order = " > ".join(REGIME_LABELS[r] for r in f[paper_rows].sort_values(ascending=False).index)
    text = [f"Order here: {order} (paper: Mixed > Real only > Synthetic only)."]
    if {"mixed", "real_only"} <= set(f.index):
        text.append(f"Adding synthetic windows changes the real-only Transformer by {f['mixed'] - f['real_only']:+.3f} (paper +0.236).")
    if "synthetic_only" in f.index:
        text.append(f"Synthetic-only on real test: {f['synthetic_only']:.3f} (paper 0.112).")
    for reg in ("synthetic_only", "mixed"):
        k = f"{reg}/shared_only"
        if k in f.index and reg in f.index:
            text.append(f"{REGIME_LABELS[reg]} on the domain-shared columns only (not in the paper): {f[k]:.3f}, "
                        f"{f[k] - f[reg]:+.3f} against all 13 features.")
    return " ".join(text)

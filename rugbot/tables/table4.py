"""Section 06, paper §4.3 and Table 4: the Transformer by training regime (and on the
domain-shared columns only, not in the paper), and every architecture trained on real clips only."""
from __future__ import annotations

import textwrap

import numpy as np
import pandas as pd

from rugbot import paper
from rugbot.models import label as model_label
from rugbot.runs import RunResult
from rugbot.tables import ci

REGIME_LABELS = {"real_only": "Real only", "synthetic_only": "Synthetic only", "mixed": "Mixed"}


def table4_regimes(results: dict[tuple, RunResult], n_boot: int = 1000) -> pd.DataFrame:
    """Table 4: the Transformer by training regime, tested on the real test split.

    Keys ``(regime,)`` are the paper's rows; ``(regime, "shared_only")`` rows train on the
    domain-shared columns only (§5.5's future work) and are marked as not in the paper, with the
    paper's all-feature number for the same regime beside them.
    """
    rows = []
    for key, r in results.items():
        reg, abl = key[0], (key[1] if len(key) > 1 else "full")
        lo, hi = ci(r, n_boot)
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
        lo, hi = ci(r, n_boot)
        row = {"Model": model_label(m, r.spec["width"]), "model": m, "Train windows": r.train_windows, "Real-only F1": r.macro_f1,
               "95% CI low": lo, "95% CI high": hi, "Real-only F1 (paper)": paper.REAL_ONLY_BY_MODEL.get(m, np.nan)}
        if mixed and (m,) in mixed:
            row["Mixed F1"] = mixed[(m,)].macro_f1
            row["Mixed F1 (paper)"] = paper.TABLE2[m]
        rows.append(row)
    return pd.DataFrame(rows)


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
    """Plain sentences on the order of the regimes and what synthetic windows add, ours vs the paper's."""
    f = t4.set_index("regime")["Test F1"]
    paper_rows = [r for r in f.index if r in REGIME_LABELS]
    order = " > ".join(REGIME_LABELS[r] for r in f[paper_rows].sort_values(ascending=False).index)
    theirs = " > ".join(REGIME_LABELS[r] for r in sorted(paper.TABLE4, key=paper.TABLE4.get, reverse=True))
    text = [f"Order here: {order} (paper: {theirs})."]
    if {"mixed", "real_only"} <= set(f.index):
        text.append(f"Adding synthetic windows changes the real-only Transformer by {f['mixed'] - f['real_only']:+.3f} "
                    f"(paper {paper.TABLE4['mixed'] - paper.TABLE4['real_only']:+.3f}).")
    if "synthetic_only" in f.index:
        text.append(f"Synthetic-only on real test: {f['synthetic_only']:.3f} (paper {paper.TABLE4['synthetic_only']:.3f}).")
    for reg in ("synthetic_only", "mixed"):
        k = f"{reg}/shared_only"
        if k in f.index and reg in f.index:
            text.append(f"{REGIME_LABELS[reg]} on the domain-shared columns only (not in the paper): {f[k]:.3f}, "
                        f"{f[k] - f[reg]:+.3f} against all 13 features.")
    return " ".join(text)

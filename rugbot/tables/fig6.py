"""Section 08, paper §4.1 / §5.3 and Figure 6: the row-normalised confusion matrix of the mixed
Transformer, its per-class scores and its off-diagonal cells ranked, the paper's beside ours."""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot import metrics, paper
from rugbot.runs import RunResult
from rugbot.taxonomy import ABBREVS, NAMES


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

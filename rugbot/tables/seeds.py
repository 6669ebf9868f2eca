"""Section 07, paper §4.4: the mixed Transformer at every seed of ``train.seeds``."""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot import paper
from rugbot.runs import RunResult
from rugbot.tables import ci


def seeds_table(results: dict[tuple, RunResult], n_boot: int = 1000) -> pd.DataFrame:
    """§4.4: the mixed Transformer per seed: test F1, interval, weakest class; then mean ± std and range."""
    rows = []
    for (s,), r in results.items():
        pc = pd.DataFrame(r.test["per_class"])
        weakest = pc.loc[pc["f1"].idxmin()]
        lo, hi = ci(r, n_boot)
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

"""Section 05, paper §4.2 and Table 3: the Transformer with one feature group zeroed at a time,
in the mixed and the real-only regime; Δ against the full baseline of the same regime."""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot import paper
from rugbot.features import ABLATION_LABELS, FEATURE_NAMES, REAL_ZERO_MASK, ablation_mask
from rugbot.runs import RunResult
from rugbot.tables import ci, signed

TABLE3_REGIMES = {"mixed": "Mixed", "real_only": "Real-only"}   # Table 3's two regimes and their column prefixes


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
            lo, hi = ci(r, n_boot)
            row[f"{tag} F1"] = r.macro_f1
            row[f"{tag} 95% CI"] = f"{lo:.3f}–{hi:.3f}" if n_boot else ""
            row[f"{tag} Δ"] = np.nan if a == "full" or base is None else r.macro_f1 - base.macro_f1
            row[f"{tag} F1 (paper)"] = paper.TABLE3[reg].get(a, np.nan)
            row[f"{tag} Δ (paper)"] = np.nan if a == "full" else paper.TABLE3[reg][a] - paper.TABLE3[reg]["full"]
        rows.append(row)
    return pd.DataFrame(rows)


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
               f"The paper's {signed(paper.TABLE3_DELTA['real_only']['no_hook_orient'])} and "
               f"{signed(paper.TABLE3_DELTA['real_only']['no_arm_joints'])} for them are therefore run-to-run noise.")
    kept = ablation_mask("no_hook_kin").astype(bool)
    live = [n for n, k, z in zip(FEATURE_NAMES, kept, np.asarray(REAL_ZERO_MASK, bool)) if k and not z]
    if not live:
        out.append("Without hook kinematics the columns left (" + ", ".join(n for n, k in zip(FEATURE_NAMES, kept) if k)
                   + ") are exactly those written as zeros in real rows (Table 1), so every real test window is all zeros and "
                   "any model, mixed or real-only, predicts one constant class: macro-F1 is that class's F1 divided by 7. "
                   f"The paper's mixed {paper.TABLE3['mixed']['no_hook_kin']:.3f} for this row cannot come from the feature "
                   "contract as its Table 1 states it.")
    return "\n\n".join(out)

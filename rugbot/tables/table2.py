"""Section 04, paper §4.1 and Table 2: the kinematic rows, the vision rows merged in, the runs'
summary and their training curves."""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot import models, paper
from rugbot.features import FEATURE_NAMES
from rugbot.runs import RunResult
from rugbot.tables import ci, train_windows_column

KINEMATIC, VISION, SIM_TO_REAL = (paper.TABLE2_GROUPS[g] for g in ("kinematic", "vision", "sim_to_real"))


def summary(results: list[RunResult], n_boot: int = 1000) -> pd.DataFrame:
    """One row per result: model, regime, ablation, seed, train windows, test / val macro-F1, CI, wall."""
    rows = []
    for r in results:
        lo, hi = r.ci(n_boot)
        s = r.spec
        rows.append({"model": s["model"], "regime": s["regime"], "ablation": s["ablation"], "seed": s["seed"],
                     "train_windows": r.train_windows, "test_f1": r.macro_f1, "ci_low": lo, "ci_high": hi,
                     "val_f1": r.val_macro_f1, "wall_s": r.wall_s, "cached": r.cached, "key": r.key})
    return pd.DataFrame(rows)


def input_shape(model: str, width: int = paper.WINDOW, n_features: int = len(FEATURE_NAMES)) -> str:
    """Table 2's "Input" column: 13-d, 143-d or [11,13]."""
    if model == "logreg_frame":
        return f"{n_features}-d"
    if model == "logreg_window":
        return f"{width * n_features}-d"
    return f"[{width},{n_features}]"


def table2_kinematic(results: dict, sim_only: RunResult | None = None, n_boot: int = 1000) -> pd.DataFrame:
    """Table 2 (paper §4.1): the kinematic rows (mixed training, real test), the paper's value beside
    ours; the vision rows' place is kept (:func:`merge_table2` fills them); the sim-only
    Transformer (Group E) when given. ``results`` maps ``(model,)`` to its mixed-regime result."""
    rows = []

    def row(group, label, model, r):
        lo, hi = ci(r, n_boot)
        rows.append({"Group": group, "Model": label,
                     "Input": input_shape(model, r.spec["width"] if model != "logreg_frame" else paper.WINDOW),
                     "Train windows": r.train_windows, "Test macro-F1": r.macro_f1,
                     "95% CI": f"{lo:.3f}–{hi:.3f}" if n_boot else "", "Val macro-F1": r.val_macro_f1,
                     "Paper F1": paper.TABLE2[model if group != SIM_TO_REAL else "transformer_sim_only"]})

    for (m,), r in results.items():
        row(KINEMATIC, models.label(m, r.spec["width"]), m, r)
    for label, key in paper.VISION_ROWS.items():
        rows.append({"Group": VISION, "Model": label, "Input": "", "Train windows": None,
                     "Test macro-F1": float("nan"), "95% CI": "see the vision section (not run here)",
                     "Val macro-F1": float("nan"), "Paper F1": paper.TABLE2[key]})
    if sim_only is not None:
        row(SIM_TO_REAL, "Transformer (sim-only)", "transformer", sim_only)
    t = pd.DataFrame(rows)
    t["Train windows"] = train_windows_column(t["Train windows"])
    return t


def merge_table2(table2: pd.DataFrame, vis) -> pd.DataFrame:
    """Fill the vision rows of the kinematic Table 2 (:func:`table2_kinematic`) with ours.

    ``vis`` is a :class:`rugbot.vision.VisionResults` (or its ``table``, without intervals). The
    kinematic table has one row per model with ``Test macro-F1``, ``95% CI`` and ``Val macro-F1``
    columns and keeps a placeholder row for each of the paper's four vision rows. Each placeholder
    gets our Input, train-frame count, validation macro-F1 (the paper's ``*`` metric; SmolVLM: its
    smoke-test macro-F1), test macro-F1 and its 95% interval over test clips (``train.bootstrap``
    resamples, as the kinematic rows); the HOG row (not in the paper) is inserted after them. A
    ``Status`` column is added: "run" for the kinematic rows, ours for the vision rows (e.g.
    ``not run (weights not present: weights/siglip-base-patch16-224)``).
    """
    vt, cis = (vis, {}) if isinstance(vis, pd.DataFrame) else (vis.table, vis.ci)
    out = table2.copy()
    if "Status" not in out.columns:
        out["Status"] = "run"
    val = {m: r for m, r in zip(vt["Model"], vt.to_dict("records")) if r["Split"] != "test"}
    test = {m: r for m, r in zip(vt["Model"], vt.to_dict("records")) if r["Split"] == "test"}

    def filled(model: str, base: dict) -> dict:
        r = dict(base)
        v = val[model]
        t = test.get(model)
        r.update({"Group": VISION, "Model": model, "Input": v["Input"], "Train windows": v["Train windows"],
                  "Val macro-F1": v["F1"], "Test macro-F1": t["F1"] if t is not None else np.nan,
                  "Paper F1": v["Paper F1"], "Status": v["Status"]})
        if "95% CI" in r:
            lo_hi = cis.get(model)
            r["95% CI"] = (f"{lo_hi[0]:.3f}–{lo_hi[1]:.3f}" if lo_hi is not None and np.isfinite(lo_hi).all() else "") \
                if v["Status"].startswith("run") else "not run"
        if paper.VISION_ROWS.get(model) == "smolvlm" and v["Status"].startswith("run"):
            r["Status"] = f"run; {v['Split']}"
        return r

    rows, last_vision = [], None
    for r in out.to_dict("records"):
        if r.get("Group") == VISION and r["Model"] in val:
            rows.append(filled(r["Model"], r))
            last_vision = len(rows)
        else:
            rows.append(r)
    extra = [m for m in val if m not in {r["Model"] for r in rows}]
    template = {c: (np.nan if c.endswith("F1") else "") for c in out.columns}
    new = [filled(m, template) for m in extra]
    at = last_vision if last_vision is not None else len(rows)
    rows = rows[:at] + new + rows[at:]
    merged = pd.DataFrame(rows, columns=list(out.columns))
    merged["Train windows"] = train_windows_column(merged["Train windows"])
    return merged


def plot_curves(results: dict):
    """Training loss and validation macro-F1 per epoch of every neural run in ``results``."""
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 3.6))
    for key, r in results.items():
        h = r.history
        if not h.get("loss"):
            continue                                   # logistic regression: no epochs
        name = models.label(r.spec["model"], r.spec["width"])
        ep = np.arange(1, len(h["loss"]) + 1)
        ax.plot(ep, h["loss"], marker="o", label=name)
        bx.plot(ep[:len(h["val_f1"])], h["val_f1"], marker="o", label=f"{name} (test {r.macro_f1:.3f})")
    ax.set(xlabel="epoch", ylabel="weighted cross-entropy (eq. 2)", title="training loss")
    bx.set(xlabel="epoch", ylabel="macro-F1", title="validation macro-F1 (real val clips)", ylim=(0, 1))
    for a in (ax, bx):
        a.legend(fontsize=8)
        a.xaxis.get_major_locator().set_params(integer=True)
    fig.tight_layout()
    return fig

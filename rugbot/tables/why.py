"""``REPRODUCTION.md``'s "why" column: for a claim that does not hold, the diagnostic that the code
computes and its number, read from the tables notebooks 06, 07 and 10 wrote -- or "unexplained".

Each claim row names its explanation by a key of :data:`EXPLAIN` (:class:`rugbot.tables.claims.Claim`'s
``why``); an explanation turns the tables into one sentence with its numbers and the table they
come from. It states what was measured beside the disagreement; it never states a cause that no
diagnostic measured. A claim whose diagnostic's table is missing says which notebook writes it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

UNEXPLAINED = "unexplained"
TABLES = {"why_pairs": "10", "why_position": "10", "why_bound": "10", "why_channels": "10", "why_zero_columns": "10",
          "why_lstm": "10", "domain_classifier": "06", "seeds_epochs": "07"}


class Missing(LookupError):
    """A diagnostic's table is not there (its notebook has not run)."""


class Diagnostics:
    """The tables the explanations read, from one output folder (each read once, on first use)."""

    def __init__(self, out_dir: str | Path):
        self.out_dir, self._t = Path(out_dir), {}

    def __getitem__(self, name: str) -> pd.DataFrame:
        if name not in self._t:
            p = self.out_dir / f"{name}.csv"
            if not p.exists():
                raise Missing(f"not measured here: notebook {TABLES[name]} writes `{name}`")
            self._t[name] = pd.read_csv(p)
        return self._t[name]


def _ci(row) -> str:
    lo, hi = row.get("ci_low", np.nan), row.get("ci_high", np.nan)
    return "" if pd.isna(lo) else f" [{lo:.3f}–{hi:.3f}]"


def _bound(d: Diagnostics, which: str) -> tuple[str, pd.Series]:
    t = d["why_bound"]
    rows = t[t["features"].str.startswith(which)]
    return rows.iloc[0]["features"], rows.iloc[0]


def frame_bound(d: Diagnostics) -> str:
    _, r = _bound(d, "single frames")
    return (f"trees on single frames of x, y, vx, vy, engaged (real train clips → real test) reach "
            f"{r['test macro-F1']:.3f}{_ci(r)} (`why_bound`)")


def window_bound(d: Diagnostics) -> str:
    t = d["why_bound"]
    absolute = t[t["features"].str.endswith("-frame windows")].iloc[0]
    rel = t[t["features"].str.contains("relative")].iloc[0]
    return (f"trees on windows of x, y, vx, vy, engaged (real train clips → real test) reach "
            f"{absolute['test macro-F1']:.3f}{_ci(absolute)}, and {rel['test macro-F1']:.3f}{_ci(rel)} with positions "
            "relative to the centre frame (`why_bound`)")


def loops(d: Diagnostics) -> str:
    t = d["why_pairs"]
    win = t[t["features"].str.endswith("-frame windows")]
    lo = win[win["pair"] == "LOOP_R / LOOP_L"].iloc[0]
    others = win[win["pair"] != "LOOP_R / LOOP_L"]["balanced accuracy"]
    return (f"windows of x, y, vx, vy, engaged tell LOOP_R from LOOP_L with {lo['balanced accuracy']:.2f}{_ci(lo)} "
            f"balanced accuracy at best, every other pair with {others.min():.2f}–{others.max():.2f} (`why_pairs`)")


def lstm(d: Diagnostics) -> str:
    t = d["why_lstm"]
    parts = "; ".join(f"{r['candidate']} {r['test macro-F1']:.3f}" for _, r in t.iterrows())
    collapsing = [r["candidate"] for _, r in t.iterrows() if str(r["collapses"]) == "True"]
    verdict = f"{', '.join(collapsing)} collapses" if collapsing else "none collapses"
    return f"at {int(t['train windows'].iloc[0]):,} training windows: {parts}; {verdict} (`why_lstm`)"


def channels(d: Diagnostics) -> str:
    t = d["why_channels"].set_index(["domain", "channels"])["macro-F1"]
    return (f"single frames, seven classes: in sim the sim-only channels give {t[('sim', 'sim-only (orientation, arm joints)')]:.3f} "
            f"macro-F1 and hook position {t[('sim', 'hook position (x, y)')]:.3f}; in real the sim-only channels are zero "
            f"and hook position gives {t[('real', 'hook position (x, y)')]:.3f} (`why_channels`)")


def position(d: Diagnostics) -> str:
    t = d["why_position"]
    a = t[t["features"].str.startswith("absolute")]["auc"]
    r = t[t["features"].str.startswith("relative")]["auc"]
    return (f"on real frames the hook's position tells a class from the rest with AUC {a.min():.2f}–{a.max():.2f} "
            f"absolute, {r.min():.2f}–{r.max():.2f} relative to the pair being knotted (`why_position`); " + channels(d))


def zero(d: Diagnostics) -> str:
    t = d["why_zero_columns"].set_index("ablation")
    share = t.loc["no_hook_kin", "real test rows all zero"]
    return (f"{share:.1%} of the real test rows are all zero in what this ablation leaves "
            f"({t.loc['no_hook_kin', 'groups left']}): one constant input (`why_zero_columns`)")


def domains(d: Diagnostics) -> str:
    t = d["domain_classifier"]
    r = t[t["features"].str.startswith("all real-available") & t["features"].str.contains("windows")].iloc[0]
    return (f"trees tell sim windows from real ones on the five shared columns with AUC {r['auc']:.3f} "
            f"[{r['auc_ci_low']:.3f}–{r['auc_ci_high']:.3f}] (`domain_classifier`)")


def seeds(d: Diagnostics) -> str:
    last = d["seeds_epochs"].iloc[-1]
    return (f"at the last epoch the test macro-F1 still moves by {last['|Δ test| from previous epoch']:.3f} from the epoch "
            f"before, on average over seeds, and the seeds span {last['test range']:.3f} (`seeds_epochs`)")


EXPLAIN = {"frame_bound": frame_bound, "window_bound": window_bound, "loops": loops, "lstm": lstm, "channels": channels,
           "position": position, "zero": zero, "domains": domains, "seeds": seeds}


def explain(key: str | None, d: Diagnostics) -> str:
    """The why cell of a claim that does not hold: its explanation's sentence, or "unexplained"."""
    if key is None:
        return UNEXPLAINED
    try:
        return EXPLAIN[key](d)
    except Missing as e:
        return str(e)
    except (KeyError, IndexError, ValueError) as e:        # a table there but without the rows the sentence reads
        return f"{UNEXPLAINED} (its diagnostic's table lacks {e})"


def plot_diagnostics(pairs: pd.DataFrame, position: pd.DataFrame):
    """Notebook 10's figure: how far windows of the real-available features tell each pair of
    classes apart (left; the pairs the paper and ours disagree on marked), and per class how much
    the hook's position tells, absolute against relative to the pair being knotted (right)."""
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(12, 5.2), gridspec_kw={"width_ratios": [1.4, 1]})
    win = pairs[pairs["features"].str.endswith("-frame windows")].sort_values("balanced accuracy")
    one = pairs[pairs["features"] == "single frames"].set_index("pair")["balanced accuracy"]
    y = np.arange(len(win))
    err = np.vstack([win["balanced accuracy"] - win["ci_low"], win["ci_high"] - win["balanced accuracy"]])
    named = win["pair"].isin(["LOOP_R / LOOP_L", "GRASP / RESET", "PULL / BEAT"]).to_numpy()
    ax.barh(y, win["balanced accuracy"], xerr=np.nan_to_num(err), color=np.where(named, "#c0392b", "#7f8c8d"),
            error_kw={"lw": 0.8})
    ax.plot(one.reindex(win["pair"]).to_numpy(), y, "k|", ms=9, label="single frames")
    ax.set(yticks=y, yticklabels=win["pair"], xlim=(0.4, 1.0), xlabel="balanced accuracy (folds grouped by clip)",
           title="class pairs, windows of x, y, vx, vy, engaged (real clips)")
    ax.axvline(0.5, color="k", lw=0.6, ls=":")
    ax.legend(loc="lower right", fontsize=8)
    classes = list(dict.fromkeys(position["class"]))
    x = np.arange(len(classes))
    for k, (label, colour) in enumerate((("absolute", "#2c3e50"), ("relative", "#27ae60"))):
        rows = position[position["features"].str.startswith(label)].set_index("class").reindex(classes)
        e = np.vstack([rows["auc"] - rows["ci_low"], rows["ci_high"] - rows["auc"]])
        bx.bar(x + (k - 0.5) * 0.38, rows["auc"], 0.38, yerr=np.nan_to_num(e), color=colour, label=rows["features"].iloc[0],
               error_kw={"lw": 0.8})
    bx.set(xticks=x, ylim=(0.4, 1.0), ylabel="AUC, one class against the rest", title="the hook's position, single real frames")
    bx.set_xticklabels(classes, rotation=30, ha="right")
    bx.axhline(0.5, color="k", lw=0.6, ls=":")
    bx.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return fig

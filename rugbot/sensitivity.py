"""Sensitivity: which of the paper's conclusions depend on what the surrogate assumes (notebook 10).

The surrogate demonstrator and the simulated robot tie one knot in one way, and some of that way
is the companion's choice where the paper is silent. Three choices are parameters
(:class:`rugbot.params.AssumptionParams`, section ``assumptions``), each defaulting to what the
companion does:

* ``start_pair`` -- where a run of knots starts on the warp (``cycle``: over every start; an
  integer: always there);
* ``loops`` -- whether LOOP_L is LOOP_R's mirror image (``mirrored``, the Ghiordes knot) or turns
  the same way (``same_turn``: a counterfactual path, not a knot; :class:`rugbot.knot.Knot`);
* ``tracker_noise_mm`` -- extra noise on every tracked hook position of a real clip.

A *variant* (``sensitivity.variants``: a name, the assumptions it changes and why) regenerates
the data it touches -- both domains' episodes and clips for the knot's place and loops, only the
real features for the tracker's noise -- and trains a reduced grid on them (:func:`variant_params`):
``sensitivity.clips`` clips split ``sensitivity.split``, ``sensitivity.sim_episodes`` episodes,
at most ``sensitivity.train_windows`` training windows a run, the first seed, the models of
``sensitivity.models`` (Table 2 mixed, and real-only), Table 4's regimes, Figure 6, and Table 3's
single-group ablations (the ones §4.2's statements compare) in ``sensitivity.ablation_regimes``. The *baseline* is the same grid at the assumptions
as they stand, so a verdict that moves between the baseline and a variant moved because of the
assumption, not because of the smaller grid. Clip i is the same clip in a render set of any size,
so the baseline's clips are the main run's first ones (no new render).

Every claim the grid can judge is judged by the report's own rule (:mod:`rugbot.tables.claims`;
one seed, so a number's interval is its clip interval) under each variant (:func:`run`). Over the
baseline and the variants a claim is then *robust* (holds under all), *fails everywhere* (holds
under none) or *assumption-dependent* (:func:`summary`); :func:`flips` lists which variant moves
which verdict. This asks what the verdicts depend on. It does not search for settings that agree
with the paper: no default moves because a variant agrees better, and every variant is reported.
"""
from __future__ import annotations

import logging

import numpy as np
import pandas as pd

from rugbot import grid
from rugbot.params import Params
from rugbot.tables.claims import COMPARED, NO, NOT_RUN, SINGLES, YES, Stored, claim_rows, evaluate

log = logging.getLogger("rugbot.sensitivity")
BASELINE = "baseline"
ROBUST, DEPENDENT, FAILS = "robust", "assumption-dependent", "fails everywhere"
GRID_SECTIONS = ("table2", "table3", "table4", "real_only_models", "confusion")


def applies(params: Params) -> str | None:
    """None when the grid can run at ``params``, else the one-line reason it cannot."""
    if params.recordings.clips_dir is not None:
        return ("recordings.clips_dir names recorded clips: the surrogate's assumptions do not describe them, so the "
                "sensitivity grid is not run")
    if not params.sensitivity.variants:
        return "sensitivity.variants is empty: no variant to compare with the baseline"
    return None


def variants(params: Params) -> pd.DataFrame:
    """The baseline and every variant: what each sets and why (the table the notebook shows first)."""
    rows = [{"variant": BASELINE, "assumptions": _described(params.assumptions.model_dump()),
             "why": "the companion's assumptions as they stand (its defaults; see rugbot/params/data.py)"}]
    for name, v in params.sensitivity.variants.items():
        rows.append({"variant": name, "assumptions": _described(v.changes()), "why": v.why})
    return pd.DataFrame(rows)


def _described(d: dict) -> str:
    return ", ".join(f"{k} {v}" for k, v in d.items())


def variant_params(params: Params, name: str) -> Params:
    """The reduced grid's params of variant ``name`` (:data:`BASELINE`: the assumptions as they stand)."""
    s, t = params.sensitivity, params.train
    cap = min(s.train_windows, t.max_train_windows or s.train_windows)
    d = params.model_dump(mode="json")
    d["assumptions"] = params.variant_assumptions(name).model_dump(mode="json")
    d["sim"]["episodes"] = s.sim_episodes
    d["recordings"].update(n_clips=s.clips, split=s.split.model_dump(mode="json"),
                           train_files=None, val_files=None, test_files=None)
    d["train"].update(seeds=[t.seeds[0]], max_train_windows=cap)
    d["experiments"]["models"] = list(s.models)
    return Params.model_validate(d)


def specs(pv: Params, frame_table: pd.DataFrame) -> dict[str, dict]:
    """The reduced grid's runs, keyed like :func:`rugbot.grid.section_specs` (a subset of each section)."""
    regimes = pv.sensitivity.ablation_regimes
    out = {}
    for sec in GRID_SECTIONS:
        sp = grid.section_specs(pv, frame_table, sec)
        if sec == "table3":       # the single-group ablations the statements read, and each regime's baseline
            sp = {k: v for k, v in sp.items() if (k[0] in regimes and k[1] in SINGLES) or k[1] == "full"}
        elif sec == "table4":
            sp = {k: v for k, v in sp.items() if len(k) == 1}       # the paper's regimes (not shared-only)
        out[sec] = sp
    return out


def judge(pv: Params, frame_table: pd.DataFrame, progress: bool = True) -> pd.DataFrame:
    """Train (or read from the run store) variant params ``pv``'s grid and judge every claim it reads."""
    sp = specs(pv, frame_table)
    unique = {}
    for sec in sp.values():
        for spec in sec.values():
            unique.setdefault(spec.key, spec)
    done = dict(zip(unique, grid.execute(list(unique.values()), frame_table, pv, progress=progress)))
    res = {sec: {k: done[spec.key] for k, spec in sp[sec].items()} for sec in sp}
    res["seeds"] = {}
    stored = Stored(pv, res, vision={}, coverage=None, n_boot=pv.sensitivity.bootstrap, diagnostics=None)
    c = evaluate(claim_rows(pv), stored)
    return c[c["holds"] != NOT_RUN][["section", "claim", "paper", "ours", "holds"]].reset_index(drop=True)


def run(params: Params, progress: bool = True) -> pd.DataFrame:
    """The long sensitivity table: one row per variant and claim (variant, section, claim, paper, ours,
    holds). Each variant's data are generated (cached) and its grid trained (stored) in turn."""
    from rugbot.data import frame_table

    why_not = applies(params)
    if why_not:
        raise ValueError(f"sensitivity: {why_not}")
    parts = []
    for name in (BASELINE, *params.sensitivity.variants):
        pv = variant_params(params, name)
        if progress:
            print(f"sensitivity · {name}: {_described(pv.assumptions.model_dump())}", flush=True)
        ft = frame_table(pv, progress=progress)
        parts.append(judge(pv, ft, progress).assign(variant=name))
    long = pd.concat(parts, ignore_index=True)
    return long[["variant", "section", "claim", "paper", "ours", "holds"]]


def _verdict(h: str) -> str:
    return "some seeds" if h.startswith("at ") else h


def wide(long: pd.DataFrame) -> pd.DataFrame:
    """One row per claim: the paper's value, each variant's "verdict (ours)", and the claim's category."""
    names = list(dict.fromkeys(long["variant"]))
    keyed = long.set_index(["section", "claim", "variant"])
    claims = long.drop_duplicates(["section", "claim"])[["section", "claim", "paper"]]
    rows = []
    for c in claims.itertuples(index=False):
        row = {"section": c.section, "claim": c.claim, "paper": c.paper}
        for n in names:
            r = keyed.loc[(c.section, c.claim, n)] if (c.section, c.claim, n) in keyed.index else None
            row[n] = "—" if r is None else f"{_verdict(r['holds'])} ({r['ours']})"
        row["category"] = category([keyed.loc[(c.section, c.claim, n), "holds"] for n in names
                                    if (c.section, c.claim, n) in keyed.index])
        rows.append(row)
    return pd.DataFrame(rows)


def category(verdicts: list[str]) -> str:
    """robust (holds under every variant), fails everywhere (under none), assumption-dependent (in
    between), or not judged (a claim shown for comparison only)."""
    v = [_verdict(h) for h in verdicts]
    if not v or all(h == COMPARED for h in v):
        return COMPARED
    if all(h == YES for h in v):
        return ROBUST
    if all(h == NO for h in v):
        return FAILS
    return DEPENDENT


def flips(long: pd.DataFrame) -> pd.DataFrame:
    """Every (variant, claim) whose verdict differs from the baseline's: baseline and variant side by side."""
    base = long[long["variant"] == BASELINE].set_index(["section", "claim"])
    rows = []
    for r in long[long["variant"] != BASELINE].itertuples(index=False):
        if (r.section, r.claim) not in base.index:
            continue
        b = base.loc[(r.section, r.claim)]
        if _verdict(b["holds"]) != _verdict(r.holds):
            rows.append({"variant": r.variant, "section": r.section, "claim": r.claim, "paper": r.paper,
                         "baseline": f"{b['holds']} ({b['ours']})", "varied": f"{r.holds} ({r.ours})"})
    return pd.DataFrame(rows, columns=["variant", "section", "claim", "paper", "baseline", "varied"])


GRID_DIFFERS = "the grid's baseline differs from the full run"


def summary(long: pd.DataFrame, full: dict[tuple[str, str], str] | None = None) -> dict[str, list[str]]:
    """Category -> the claims in it ("section: claim"), from the long table. With ``full``
    ((section, claim) -> the full run's verdict), a claim whose grid baseline has another verdict
    than the full run goes under :data:`GRID_DIFFERS`: the smaller grid cannot speak for it."""
    base = long[long["variant"] == BASELINE].set_index(["section", "claim"])["holds"]
    out: dict[str, list[str]] = {ROBUST: [], DEPENDENT: [], FAILS: [], **({GRID_DIFFERS: []} if full is not None else {})}
    for r in wide(long).itertuples(index=False):
        name, key = f"{r.section}: {r.claim}", (r.section, r.claim)
        grid = _verdict(base[key]) if key in base.index else None
        if full is not None and key in full and grid is not None and r.category != COMPARED \
                and _verdict(full[key]) != grid:
            out[GRID_DIFFERS].append(f"{name} (full run: {full[key]}; grid: {grid})")
        elif r.category in out:
            out[r.category].append(name)
    return out


def _number(ours: str) -> str:
    """The first number of an "ours" cell (a claim's value), or "" for a statement without one."""
    import re
    m = re.match(r"\s*([+-]?\d+\.\d+)", str(ours))
    return m.group(1) if m else ""


def plot(long: pd.DataFrame):
    """Verdicts as a grid: a row per claim, a column per variant, each cell coloured by its verdict
    (holds / fails / not judged) and showing our number, so a move without a flip shows too."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap

    t = wide(long)
    names = list(dict.fromkeys(long["variant"]))
    code = {YES: 2, NO: 0}
    keyed = long.set_index(["section", "claim", "variant"])
    m = np.ones((len(t), len(names)))
    fig, ax = plt.subplots(figsize=(4.0 + 1.2 * len(names), 1.0 + 0.26 * len(t)))
    for i, r in enumerate(t.itertuples(index=False)):
        for j, n in enumerate(names):
            if (r.section, r.claim, n) in keyed.index:
                row = keyed.loc[(r.section, r.claim, n)]
                m[i, j] = code.get(_verdict(row["holds"]), 1)
                ax.text(j, i, _number(row["ours"]) or _verdict(row["holds"]), ha="center", va="center", fontsize=7)
    ax.imshow(m, cmap=ListedColormap(["#e8a297", "#dddddd", "#9fcf9f"]), vmin=0, vmax=2, aspect="auto")
    ax.set_xticks(np.arange(len(names) + 1) - 0.5, minor=True)
    ax.set_yticks(np.arange(len(t) + 1) - 0.5, minor=True)
    ax.grid(which="minor", color="white", linewidth=1.5)
    ax.tick_params(which="minor", length=0)
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right")
    short = lambda x, n: x if len(x) <= n else x[:n - 1] + "…"    # noqa: E731
    ax.set_yticks(range(len(t)), [f"{short(f'{r.section}: {r.claim}', 46)} (paper {short(str(r.paper), 16)})"
                                  for r in t.itertuples(index=False)], fontsize=7)
    for i, r in enumerate(t.itertuples(index=False)):
        ax.text(len(names) - 0.4, i, r.category, va="center", fontsize=7)
    ax.set_xlim(-0.5, len(names) + 1.4)
    ax.set_title("Each claim under each assumption (reduced grid)\nour number; green: the claim holds, red: it fails",
                 fontsize=9)
    fig.tight_layout()
    return fig

"""``REPRODUCTION.md``'s claims table: one row per quantitative claim of the paper (:class:`Claim`:
its number from :mod:`rugbot.paper`, how ours is read from the stored runs, the criterion), and
the evaluator that turns the rows into the table's columns (:func:`evaluate`).

How "holds" is decided, stated once so every row reads the same way (:data:`RULE`). Two runs
that differ only in the seed -- or only in the machine, whose kernels round differently -- give
different numbers, so a verdict must know the run-to-run spread, not only the clip sampling:

* a number trained at every seed (the mixed Transformer: Table 2's row, Table 3's mixed "full",
  Table 4's mixed, the seeds): judged at each seed against that seed's 95% bootstrap interval
  over test clips -- "yes" when the paper's value is inside at every seed, "no" when at none,
  and "at k of n seeds" otherwise (:func:`seed_verdict`);
* a number trained at one seed: its clip interval widened on both sides by half the range of
  the mixed Transformer's seeds (the one model trained at every seed; logistic regression is
  deterministic, so its interval is the clip interval alone) -- "yes" or "no";
* a statement ("Conv1D ≈ Transformer", "mixed > real-only > synthetic-only", ...): the criterion
  in its row, evaluated with each seed's Transformer where the statement reads it -- "yes" at
  every seed, "no" at none, "at k of n seeds" otherwise (:func:`holds_over`).

A claim whose runs are not stored is "not run". Nothing here reads a file or trains:
:func:`rugbot.reproduction.claims` gathers what the rows read (:class:`Stored`).
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import pandas as pd

from rugbot import models, paper
from rugbot.features import ABLATION_LABELS
from rugbot.models import label as model_label
from rugbot.params import Params
from rugbot.tables import signed
from rugbot.tables.fig6 import confusion_summary
from rugbot.tables.why import Diagnostics, explain

YES, NO, NOT_RUN, COMPARED = "yes", "no", "not run", "not judged"

RULE = ("A number trained at every seed (the mixed Transformer) *holds* when the paper's value lies inside our 95% "
        "bootstrap interval over test clips at every seed, fails when it lies inside at none, and holds \"at k of n "
        "seeds\" otherwise. A number trained at one seed holds when the paper's value lies inside its clip interval "
        "widened on both sides by half the range of the mixed Transformer's seeds (logistic regression is deterministic: "
        "its clip interval alone). A statement holds when the criterion in its row is true, evaluated with each seed's "
        "Transformer where it reads the Transformer; \"at k of n seeds\" when only some seeds make it true.")


def holds_over(oks) -> str:
    """The verdict of a criterion evaluated once per seed: yes (every seed), no (none), or
    "at k of n seeds". A single bool is one seed."""
    oks = [bool(o) for o in (oks if isinstance(oks, (list, tuple, np.ndarray)) else [oks])]
    if not oks:
        raise ValueError("holds_over: no seeds to judge")
    k = sum(oks)
    return YES if k == len(oks) else NO if k == 0 else f"at {k} of {len(oks)} seeds"


def seed_verdict(paper_value: float, intervals) -> str:
    """The verdict of a single number from its per-seed (low, high) intervals (:data:`RULE`)."""
    return holds_over([lo <= paper_value <= hi for lo, hi in intervals])


def widened(lo: float, hi: float, seed_values) -> tuple[float, float]:
    """A one-seed clip interval widened by half the range of ``seed_values`` on both sides."""
    v = np.asarray(seed_values, dtype=float)
    h = (v.max() - v.min()) / 2 if len(v) > 1 else 0.0
    return lo - h, hi + h


def _num(r, n_boot):
    lo, hi = r.ci(n_boot) if n_boot else (np.nan, np.nan)
    return r.macro_f1, lo, hi


def _fmt(v, lo=np.nan, hi=np.nan) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "—"
    return f"{v:.3f}" + (f" [{lo:.3f}–{hi:.3f}]" if not np.isnan(lo) else "")


# --- the claims: one row each -------------------------------------------------------------------

@dataclass(frozen=True)
class Claim:
    """One claim of the paper. ``paper`` is its number (from :mod:`rugbot.paper`) or, for a statement,
    its text as the report prints it; ``ours`` reads our side from the stored runs (:class:`Stored`):
    a number's run (None: not run), or a statement's ``(our text, ok)`` (None: not run), ``ok`` being
    a bool, one bool per seed, or :data:`COMPARED`; ``criterion`` is a statement's (None: a number,
    judged by :data:`RULE` against our interval); ``why`` names the explanation
    (:data:`rugbot.tables.why.EXPLAIN`) quoted when the claim does not hold (None: "unexplained").
    A new column is a field here, a name in :data:`COLUMNS` and a key in :func:`evaluate`'s row."""
    section: str
    claim: str
    paper: float | str
    ours: Callable[["Stored"], object]
    criterion: str | None = None
    why: str | None = None


@dataclass
class Stored:
    """What the claims read: every section's stored runs, the vision rows and coverage the sections
    wrote, and the mixed Transformer at every seed (empty unless every seed is stored)."""
    params: Params
    res: dict[str, dict]
    vision: dict[str, float | None]
    coverage: str | None
    n_boot: int
    diagnostics: Diagnostics | None = None

    def __post_init__(self):
        sd = self.res["seeds"]
        self.all_seeds = len(sd) == len(self.params.train.seeds) and len(sd) > 1
        self.seed_runs = list(sd.values()) if self.all_seeds else []
        self.seed_f1 = [r.macro_f1 for r in self.seed_runs]
        self.base_key = self.seed_runs[0].key if self.seed_runs else None   # seed 0 = Table 2/3/4's row
        tf = self.f1("table2", ("transformer",))
        # the mixed Transformer at each seed, where a statement reads it (its seed-0 value otherwise)
        self.t_seeds = self.seed_f1 if self.seed_f1 and tf is not None and self.res["table2"][("transformer",)].key == \
            self.base_key else ([] if tf is None else [tf])

    def run(self, section: str, key: tuple):
        return self.res[section].get(key)

    def f1(self, section: str, key: tuple) -> float | None:
        r = self.run(section, key)
        return None if r is None else r.macro_f1

    def per_seed(self, crit):
        return None if not self.t_seeds else [crit(x) for x in self.t_seeds]

    @cached_property
    def deltas(self) -> dict[str, dict[str, float]]:
        """Table 3's Δ per regime and ablation, against the regime's full baseline."""
        t3 = self.res["table3"]
        return {reg: {a: t3[(reg, a)].macro_f1 - t3[(reg, "full")].macro_f1 for a in self.params.experiments.ablations
                      if (reg, a) in t3 and (reg, "full") in t3 and a != "full"} for reg in ("mixed", "real_only")}

    @cached_property
    def confusions(self) -> list | None:
        """Figure 6's summaries, at every seed where all were trained (the figure shows seed 0)."""
        base = self.run("confusion", ("transformer",))
        return None if base is None else [confusion_summary(r) for r in (self.seed_runs if base.key == self.base_key else [base])]


def _stored_run(section: str, key: tuple):
    return lambda s: s.run(section, key)


def _vision(label: str):
    def read(s):
        v = s.vision.get(label)
        return None if v is None else (_fmt(v), abs(v - paper.TABLE2[paper.VISION_ROWS[label]]) <= 0.05)
    return read


def _conv1d_vs_transformer(s):
    c = s.f1("table2", ("conv1d",))
    if c is None or s.f1("table2", ("transformer",)) is None:
        return None
    return f"{c:.3f} vs {'/'.join(f'{x:.3f}' for x in s.t_seeds)}", s.per_seed(lambda x: abs(c - x) <= 0.02)


def _lstm(s):
    lstm = s.f1("table2", ("lstm",))
    if lstm is None or s.f1("table2", ("transformer",)) is None:
        return None
    return _fmt(lstm), s.per_seed(lambda x: lstm < 0.5 * x)


def _window(s):
    a, b = s.f1("table2", ("logreg_frame",)), s.f1("table2", ("logreg_window",))
    return None if a is None or b is None else (f"{a:.3f} → {b:.3f} ({b - a:+.3f})", b > a)


def _kinematic_beats_vision(s):
    kin = [s.f1("table2", (m,)) for m in ("logreg_frame", "logreg_window", "conv1d", "transformer")]
    vis = {k: v for k, v in s.vision.items() if v is not None}
    if None in kin or not vis:
        return None
    return (f"min {min(kin):.3f} vs max {max(vis.values()):.3f} (vision rows run here: {', '.join(vis)})",
            s.per_seed(lambda x: min(kin[:3] + [x]) > max(vis.values())))


SINGLES = ("no_hook_pos", "no_hook_orient", "no_hook_engaged", "no_hook_vel", "no_arm_joints")   # one group each


def _ablation(reg: str, read):
    """A Table 3 statement, read once every single-group ablation of ``reg`` has its Δ."""
    return lambda s: read(s.deltas[reg]) if all(a in s.deltas[reg] for a in SINGLES) else None


def _arm_joints_mixed(d):
    worst = min(SINGLES, key=lambda a: d[a])
    return (f"largest drop: {ABLATION_LABELS[worst]} ({d[worst]:+.3f}); arm joints {d['no_arm_joints']:+.3f}",
            worst == "no_arm_joints")


def _velocity_over_position(d):
    return f"Δ {d['no_hook_vel']:+.3f} vs {d['no_hook_pos']:+.3f}", d["no_hook_vel"] < d["no_hook_pos"]


def _two_largest_drops(d):
    top2 = sorted(SINGLES, key=lambda a: d[a])[:2]
    return ", ".join(f"{ABLATION_LABELS[a]} {d[a]:+.3f}" for a in top2), set(top2) == {"no_hook_pos", "no_hook_vel"}


def _no_hook_kin_real_only(s):
    k = s.run("table3", ("real_only", "no_hook_kin"))
    return None if k is None else (_fmt(k.macro_f1), k.macro_f1 < 0.25)


def _arm_joints_real_only(s):
    v = s.deltas["real_only"].get("no_arm_joints")
    return None if v is None else (f"Δ {v:+.3f}", abs(v) <= 0.02)


def _regime(s, *regimes):
    return [s.f1("table4", (r,)) for r in regimes]


def _regime_order(s):
    m, r, syn = _regime(s, "mixed", "real_only", "synthetic_only")
    ok = None if None in (m, r, syn) else s.per_seed(lambda x: x > r > syn)
    return None if ok is None else (f"{'/'.join(f'{x:.3f}' for x in s.t_seeds)} / {r:.3f} / {syn:.3f}", ok)


def _synthetic_gain(s):
    m, r = _regime(s, "mixed", "real_only")
    ok = None if None in (m, r) else s.per_seed(lambda x: x - r >= 0.1)
    return None if ok is None else (" / ".join(f"{x - r:+.3f}" for x in s.t_seeds), ok)


def _synthetic_only(s):
    (syn,) = _regime(s, "synthetic_only")
    return None if syn is None else (_fmt(syn), syn < 0.3)


def _seed_spread(s):
    if not s.all_seeds:
        return None
    v = np.array(s.seed_f1)
    return f"{v.mean():.3f} ± {v.std(ddof=1):.3f}", v.std(ddof=1) <= 0.01


def _weakest_class(s):
    if not s.all_seeds:
        return None
    weakest = {pd.DataFrame(r.test["per_class"]).sort_values("f1")["class"].iloc[0] for r in s.seed_runs}
    return ", ".join(sorted(weakest)), weakest == {paper.SEEDS["weakest_class"]}


def _per_class(end: slice, classes):
    """Figure 6's per-class F1 at one end of the ranking (seed 0 shown), judged at every seed."""
    def read(s):
        if s.confusions is None:
            return None
        orders = [pc.sort_values("f1", ascending=False)["class"].tolist() for _, pc, _ in s.confusions]
        f1 = s.confusions[0][1].set_index("class")["f1"]
        return ", ".join(f"{c} {f1[c]:.2f}" for c in orders[0][end]), [set(o[end]) == set(classes) for o in orders]
    return read


def _top_confusions(s):
    if s.confusions is None:
        return None
    top = s.confusions[0][2].head(2)
    return (", ".join(f"{t}→{p} {v:.1%}" for t, p, v in top[["true", "predicted", "fraction of true row"]].itertuples(index=False)),
            [set(zip(o.head(2)["true"], o.head(2)["predicted"])) == set(paper.TOP_CONFUSIONS) for _, _, o in s.confusions])


def _coverage_shown(s):
    return None if s.coverage is None else (s.coverage, COMPARED)


# which explanation (rugbot.tables.why) a number quotes when it does not hold
NUMBER_WHY = {"logreg_frame": "frame_bound", "logreg_window": "window_bound", "lstm": "lstm", "conv1d": "window_bound",
              "transformer": "window_bound"}
ABLATION_WHY = {("mixed", "no_hook_pos"): "position", ("real_only", "no_hook_pos"): "position",
                ("mixed", "no_hook_kin"): "zero", ("real_only", "no_hook_kin"): "zero", ("mixed", "no_arm_joints"): "channels"}


def claim_rows(params: Params) -> list[Claim]:
    """Every claim at ``params`` (its models, ablations, regimes and window), in the report's order."""
    P, W, ex = paper, params.windows.width, params.experiments
    d3, cov = P.TABLE3_DELTA, P.COVERAGE
    kinematic = ("logreg_frame", "logreg_window", "conv1d", "transformer")
    confusions = ", ".join(f"{t}→{p}" for t, p in P.TOP_CONFUSIONS)
    return [
        *(Claim("Table 2", f"{model_label(m, W)}, mixed, test macro-F1", P.TABLE2[m], _stored_run("table2", (m,)),
                why=NUMBER_WHY[m]) for m in ex.models),
        *(Claim("Table 2", f"{label}, macro-F1 (validation*; SmolVLM: 64-frame smoke test)", _fmt(P.TABLE2[key]),
                _vision(label), "within ±0.05 of the paper (no interval for vision rows)") for label, key in P.VISION_ROWS.items()),
        Claim("§4.1", "Conv1D ≈ Transformer", f"{P.TABLE2['conv1d']:.3f} vs {P.TABLE2['transformer']:.3f}",
              _conv1d_vs_transformer, "|Conv1D − Transformer| ≤ 0.02"),
        Claim("§4.1", "the LSTM collapses", _fmt(P.TABLE2["lstm"]), _lstm, "LSTM F1 < half the Transformer's", "lstm"),
        Claim("§4.1", f"a {W}-frame window raises LogReg (paper: {P.WINDOW} frames, "
                      f"{P.TABLE2['logreg_window'] - P.TABLE2['logreg_frame']:+.3f})",
              f"{P.TABLE2['logreg_frame']:.3f} → {P.TABLE2['logreg_window']:.3f}", _window, f"window-{W} F1 > per-frame F1"),
        Claim("§4.1", "every kinematic model but the LSTM beats every vision row",
              f"min {min(P.TABLE2[m] for m in kinematic):.3f} > max {max(P.TABLE2[k] for k in P.VISION_ROWS.values()):.3f}",
              _kinematic_beats_vision,
              "min(kinematic test F1, LSTM aside) > max(vision val F1), over the vision rows that ran (the offline HOG row included)",
              "frame_bound"),
        *(Claim("Table 3", f"{ABLATION_LABELS[abl]}, {tag}", P.TABLE3[reg][abl], _stored_run("table3", (reg, abl)),
                why=ABLATION_WHY.get((reg, abl), "window_bound"))
          for reg, tag in (("mixed", "mixed"), ("real_only", "real-only")) for abl in ex.ablations),
        Claim("§4.2", "mixed: arm joints are the most important group", f"Δ {signed(d3['mixed']['no_arm_joints'])} (largest drop)",
              _ablation("mixed", _arm_joints_mixed), "no_arm_joints has the largest single-group drop (mixed)", "channels"),
        Claim("§4.2", "mixed: hook velocity matters more than hook position",
              f"Δ {signed(d3['mixed']['no_hook_vel'])} vs {signed(d3['mixed']['no_hook_pos'])}",
              _ablation("mixed", _velocity_over_position), "Δ(no vel) < Δ(no pos), mixed", "position"),
        Claim("§4.2", "real-only: hook position and velocity are the dominant signals",
              f"Δ {signed(d3['real_only']['no_hook_pos'])}, {signed(d3['real_only']['no_hook_vel'])}",
              _ablation("real_only", _two_largest_drops), "the two largest single-group drops (real-only) are hook position and velocity"),
        Claim("§4.2", "real-only without hook kinematics collapses", _fmt(P.TABLE3["real_only"]["no_hook_kin"]),
              _no_hook_kin_real_only, "F1 < 0.25"),
        Claim("§4.2", "real-only: arm joints have negligible impact", f"Δ {signed(d3['real_only']['no_arm_joints'])}",
              _arm_joints_real_only, "|Δ| ≤ 0.02 (the joints are zero in real clips, so with the same seed the run is the same)"),
        *(Claim("Table 4", f"Transformer, {reg.replace('_', '-')}", P.TABLE4[reg], _stored_run("table4", (reg,)),
                why="domains" if reg == "synthetic_only" else "window_bound") for reg in ex.regimes),
        Claim("§4.3", "mixed > real-only > synthetic-only",
              " > ".join(f"{P.TABLE4[r]:.3f}" for r in ("mixed", "real_only", "synthetic_only")), _regime_order,
              "strict order of test F1"),
        Claim("§5.1", "synthetic data raises real-only by ≈ 0.24", f"{P.TABLE4['mixed'] - P.TABLE4['real_only']:+.3f}",
              _synthetic_gain, "mixed − real-only ≥ 0.10"),
        Claim("§4.3", "synthetic-only collapses on real test", _fmt(P.TABLE4["synthetic_only"]), _synthetic_only, "F1 < 0.30",
              "domains"),
        *(Claim("§4.3", f"{model_label(m, W)}, real-only", P.REAL_ONLY_BY_MODEL[m], _stored_run("real_only_models", (m,)),
                why=NUMBER_WHY[m]) for m in kinematic if m in ex.models),
        Claim("§4.4", "stable across seeds", f"{P.SEEDS['mean']:.3f} ± {P.SEEDS['spread']:.3f}", _seed_spread,
              "std over seeds ≤ 0.01", "seeds"),
        Claim("§4.4", f"{P.SEEDS['weakest_class']} is the weakest class for every seed", P.SEEDS["weakest_class"], _weakest_class,
              f"the lowest-F1 class is {P.SEEDS['weakest_class']} at every seed", "loops"),
        Claim("§4.1", f"highest per-class F1: {', '.join(P.PER_CLASS_HIGHEST)}",
              ", ".join(f"{P.PER_CLASS_F1[c]:.2f}" for c in P.PER_CLASS_HIGHEST), _per_class(slice(None, 3), P.PER_CLASS_HIGHEST),
              "the same three classes on top", "loops"),
        Claim("§4.1", f"lowest per-class F1: {', '.join(P.PER_CLASS_LOWEST)}",
              ", ".join(f"{P.PER_CLASS_F1[c]:.2f}" for c in P.PER_CLASS_LOWEST), _per_class(slice(-2, None), P.PER_CLASS_LOWEST),
              "the same two classes at the bottom", "loops"),
        Claim("§5.3", f"largest confusions: {confusions}", ", ".join(f"{v:.1%}" for v in P.TOP_CONFUSIONS.values()),
              _top_confusions, "the same two off-diagonal cells are the largest", "loops"),
        Claim("§3.2", "a representative clip is ≈87% tracked",
              f"{cov['covered']:.1%} ({cov['aruco']:.1%} ArUco, {cov['tape']:.1%} tape, {cov['interpolated']:.1%} interpolated)",
              _coverage_shown, "shown for comparison only: the surrogate's coverage is not tuned to it"),
    ]


# --- the evaluator ------------------------------------------------------------------------------

COLUMNS = ("section", "claim", "paper", "ours", "holds", "criterion", "why")


def judge_number(paper_v: float, r, s: Stored) -> dict:
    """A number's ours, holds and criterion (:data:`RULE`)."""
    if r is None:
        return dict(ours="—", holds=NOT_RUN, criterion="paper value inside our 95% CI")
    v, lo, hi = _num(r, s.n_boot)
    if np.isnan(lo):
        return dict(ours=_fmt(v), holds=NO, criterion="paper value inside our 95% CI (no interval: train.bootstrap is 0)")
    if r.key == s.base_key:
        cis = [_num(x, s.n_boot)[1:] for x in s.seed_runs]
        return dict(ours=_fmt(v, lo, hi) + "; seeds " + " / ".join(f"{x:.3f}" for x in s.seed_f1),
                    holds=seed_verdict(paper_v, cis), criterion=f"paper value inside the 95% clip CI at each of {len(cis)} seeds")
    if r.spec["model"] in models.NEURAL and len(s.seed_f1) > 1:
        wlo, whi = widened(lo, hi, s.seed_f1)
        crit = f"paper value inside our 95% clip CI widened by ±{(whi - hi):.3f} (half the Transformer's seed range)"
    else:
        wlo, whi = lo, hi
        crit = "paper value inside our 95% clip CI" + (" (deterministic model)" if r.spec["model"] not in models.NEURAL
                                                      else " (one seed; no seed range measured)")
    return dict(ours=_fmt(v, wlo, whi), holds=seed_verdict(paper_v, [(wlo, whi)]), criterion=crit)


def judge_statement(c: Claim, s: Stored) -> dict:
    """A statement's ours, holds and criterion: "not run" where its runs are not stored."""
    got = c.ours(s)
    if got is None:
        return dict(ours="—", holds=NOT_RUN, criterion=c.criterion)
    ours, ok = got
    return dict(ours=ours, holds=COMPARED if ok is COMPARED else holds_over(ok), criterion=c.criterion)


def evaluate(rows: list[Claim], s: Stored) -> pd.DataFrame:
    """The claims table: one row per claim, :data:`COLUMNS`."""
    out = []
    for c in rows:
        judged = judge_number(c.paper, c.ours(s), s) if c.criterion is None else judge_statement(c, s)
        fails = judged["holds"] not in (YES, NOT_RUN, COMPARED)
        why = (explain(c.why, s.diagnostics) if s.diagnostics is not None else "not measured") if fails else ""
        out.append({"section": c.section, "claim": c.claim, "paper": _fmt(c.paper) if c.criterion is None else c.paper,
                    **judged, "why": why})
    return pd.DataFrame(out, columns=list(COLUMNS))

"""``REPRODUCTION.md``: every quantitative claim of the paper, its number, ours, and whether it holds.

The report reads results only -- trained runs from the run store, and the vision rows and the
coverage from the tables their sections wrote -- it never trains. A claim whose runs are not
in the store is listed as "not run".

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
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from rugbot import grid, models, paper, runs
from rugbot.cache import write_text
from rugbot.experiments import confusion_summary
from rugbot.features import ABLATION_LABELS
from rugbot.models import label as model_label
from rugbot.params import Params, faithful_train
from rugbot.report import to_markdown

YES, NO, NOT_RUN, COMPARED = "yes", "no", "not run", "not judged"
SOME_SEEDS = "at some seeds only"      # the category of "at k of n seeds" verdicts, in the counts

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


def _category(holds: str) -> str:
    return SOME_SEEDS if holds.startswith("at ") and holds.endswith(" seeds") else holds


def _stored(params: Params, frame_table: pd.DataFrame) -> dict[str, dict]:
    """Each section's stored results (no training), keyed like :func:`rugbot.grid.section_specs`."""
    out = {}
    for s in grid.SECTIONS:
        out[s] = {k: r for k, spec in grid.section_specs(params, frame_table, s).items()
                  if (r := runs.load(spec)) is not None}
    return out


def _num(r, n_boot):
    lo, hi = r.ci(n_boot) if n_boot else (np.nan, np.nan)
    return r.macro_f1, lo, hi


def _fmt(v, lo=np.nan, hi=np.nan) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "—"
    return f"{v:.3f}" + (f" [{lo:.3f}–{hi:.3f}]" if not np.isnan(lo) else "")


def claims(params: Params, frame_table: pd.DataFrame, out_dir: str | Path, n_boot: int | None = None) -> pd.DataFrame:
    """One row per claim: section, claim, paper, ours, holds, criterion."""
    n_boot = params.train.bootstrap if n_boot is None else n_boot
    res = _stored(params, frame_table)
    rows: list[dict] = []
    W = params.windows.width
    t2, t3, t4, ro, sd = res["table2"], res["table3"], res["table4"], res["real_only_models"], res["seeds"]
    all_seeds = len(sd) == len(params.train.seeds) and len(sd) > 1
    seed_runs = list(sd.values()) if all_seeds else []
    seed_f1 = [r.macro_f1 for r in seed_runs]
    base_key = seed_runs[0].key if seed_runs else None      # the seed-0 mixed Transformer = Table 2/3/4's row

    def number(section, claim, paper_v, r):
        if r is None:
            rows.append(dict(section=section, claim=claim, paper=_fmt(paper_v), ours="—", holds=NOT_RUN,
                             criterion="paper value inside our 95% CI"))
            return
        v, lo, hi = _num(r, n_boot)
        if np.isnan(lo):
            rows.append(dict(section=section, claim=claim, paper=_fmt(paper_v), ours=_fmt(v), holds=NO,
                             criterion="paper value inside our 95% CI (no interval: train.bootstrap is 0)"))
            return
        if r.key == base_key:
            cis = [_num(x, n_boot)[1:] for x in seed_runs]
            ours = _fmt(v, lo, hi) + "; seeds " + " / ".join(f"{x:.3f}" for x in seed_f1)
            rows.append(dict(section=section, claim=claim, paper=_fmt(paper_v), ours=ours, holds=seed_verdict(paper_v, cis),
                             criterion=f"paper value inside the 95% clip CI at each of {len(cis)} seeds"))
            return
        if r.spec["model"] in models.NEURAL and len(seed_f1) > 1:
            wlo, whi = widened(lo, hi, seed_f1)
            crit = f"paper value inside our 95% clip CI widened by ±{(whi - hi):.3f} (half the Transformer's seed range)"
        else:
            wlo, whi = lo, hi
            crit = "paper value inside our 95% clip CI" + (" (deterministic model)" if r.spec["model"] not in models.NEURAL
                                                          else " (one seed; no seed range measured)")
        rows.append(dict(section=section, claim=claim, paper=_fmt(paper_v), ours=_fmt(v, wlo, whi),
                         holds=seed_verdict(paper_v, [(wlo, whi)]), criterion=crit))

    def statement(section, claim, paper_s, ours_s, ok, criterion):
        holds = NOT_RUN if ok is None else COMPARED if ok is COMPARED else holds_over(ok)
        rows.append(dict(section=section, claim=claim, paper=paper_s, ours=ours_s if ok is not None else "—",
                         holds=holds, criterion=criterion))

    f1 = lambda d, k: d[k].macro_f1 if k in d else None   # noqa: E731
    # the mixed Transformer at each seed, where a statement reads it (its seed-0 value otherwise)
    tf = f1(t2, ("transformer",))
    t_seeds = seed_f1 if seed_f1 and tf is not None and t2[("transformer",)].key == base_key else ([] if tf is None else [tf])
    per_seed = lambda crit: None if not t_seeds else [crit(x) for x in t_seeds]   # noqa: E731

    # Table 2, kinematic rows, and §4.1.
    for m in params.experiments.models:
        number("Table 2", f"{model_label(m, W)}, mixed, test macro-F1", paper.TABLE2[m], t2.get((m,)))
    vision = _vision_rows(out_dir)
    for key, label in zip(("siglip_linear", "siglip_mlp", "fusion", "smolvlm"), VISION_ROWS):
        v = vision.get(label)
        statement("Table 2", f"{label}, macro-F1 (validation*; SmolVLM: 64-frame smoke test)", _fmt(paper.TABLE2[key]),
                  _fmt(v) if v is not None else "—", None if v is None else abs(v - paper.TABLE2[key]) <= 0.05,
                  "within ±0.05 of the paper (no interval for vision rows)")
    c, t = f1(t2, ("conv1d",)), tf
    ts = "/".join(f"{x:.3f}" for x in t_seeds)
    statement("§4.1", "Conv1D ≈ Transformer", "0.878 vs 0.880", f"{c:.3f} vs {ts}" if c is not None and t is not None else "",
              None if c is None or t is None else per_seed(lambda x: abs(c - x) <= 0.02), "|Conv1D − Transformer| ≤ 0.02")
    l = f1(t2, ("lstm",))
    statement("§4.1", "the LSTM collapses", "0.134", _fmt(l), None if l is None or t is None else per_seed(lambda x: l < 0.5 * x),
              "LSTM F1 < half the Transformer's")
    a, b = f1(t2, ("logreg_frame",)), f1(t2, ("logreg_window",))
    statement("§4.1", f"a {W}-frame window raises LogReg (paper: 11 frames, +0.064)", "0.791 → 0.855",
              f"{a:.3f} → {b:.3f} ({b - a:+.3f})" if a is not None and b is not None else "",
              None if a is None or b is None else b > a, f"window-{W} F1 > per-frame F1")
    kin = [f1(t2, (m,)) for m in ("logreg_frame", "logreg_window", "conv1d", "transformer")]
    vis = {k: v for k, v in vision.items() if v is not None}
    ok = None if None in kin or not vis else per_seed(lambda x: min(kin[:3] + [x]) > max(vis.values()))
    statement("§4.1", "every kinematic model but the LSTM beats every vision row", "min 0.791 > max 0.709",
              f"min {min(kin):.3f} vs max {max(vis.values()):.3f} (vision rows run here: {', '.join(vis)})" if ok is not None else "",
              ok, "min(kinematic test F1, LSTM aside) > max(vision val F1), over the vision rows that ran (the offline HOG row included)")

    # Table 3 and §4.2.
    for reg, tag in (("mixed", "mixed"), ("real_only", "real-only")):
        for abl in params.experiments.ablations:
            number("Table 3", f"{ABLATION_LABELS[abl]}, {tag}", paper.TABLE3[reg][abl], t3.get((reg, abl)))
    d = {reg: {a: t3[(reg, a)].macro_f1 - t3[(reg, "full")].macro_f1 for a in params.experiments.ablations
               if (reg, a) in t3 and (reg, "full") in t3 and a != "full"} for reg in ("mixed", "real_only")}
    singles = [a for a in ("no_hook_pos", "no_hook_orient", "no_hook_engaged", "no_hook_vel", "no_arm_joints")]
    have = lambda reg: all(a in d[reg] for a in singles)   # noqa: E731
    worst = lambda reg: min(singles, key=lambda a: d[reg][a])   # noqa: E731
    statement("§4.2", "mixed: arm joints are the most important group", "Δ −0.132 (largest drop)",
              f"largest drop: {ABLATION_LABELS[worst('mixed')]} ({d['mixed'][worst('mixed')]:+.3f}); arm joints {d['mixed']['no_arm_joints']:+.3f}" if have("mixed") else "",
              worst("mixed") == "no_arm_joints" if have("mixed") else None, "no_arm_joints has the largest single-group drop (mixed)")
    statement("§4.2", "mixed: hook velocity matters more than hook position", "Δ −0.035 vs −0.005",
              f"Δ {d['mixed']['no_hook_vel']:+.3f} vs {d['mixed']['no_hook_pos']:+.3f}" if have("mixed") else "",
              d["mixed"]["no_hook_vel"] < d["mixed"]["no_hook_pos"] if have("mixed") else None, "Δ(no vel) < Δ(no pos), mixed")
    if have("real_only"):
        top2 = sorted(singles, key=lambda a: d["real_only"][a])[:2]
        ours = ", ".join(f"{ABLATION_LABELS[a]} {d['real_only'][a]:+.3f}" for a in top2)
    statement("§4.2", "real-only: hook position and velocity are the dominant signals", "Δ −0.069, −0.073",
              ours if have("real_only") else "", set(top2) == {"no_hook_pos", "no_hook_vel"} if have("real_only") else None,
              "the two largest single-group drops (real-only) are hook position and velocity")
    k = t3.get(("real_only", "no_hook_kin"))
    statement("§4.2", "real-only without hook kinematics collapses", "0.045", _fmt(k.macro_f1) if k else "",
              None if k is None else k.macro_f1 < 0.25, "F1 < 0.25")
    v = d["real_only"].get("no_arm_joints")
    statement("§4.2", "real-only: arm joints have negligible impact", "Δ −0.017", f"Δ {v:+.3f}" if v is not None else "",
              None if v is None else abs(v) <= 0.02,
              "|Δ| ≤ 0.02 (the joints are zero in real clips, so with the same seed the run is the same)")

    # Table 4, §4.3, §5.1.
    for reg in params.experiments.regimes:
        number("Table 4", f"Transformer, {reg.replace('_', '-')}", paper.TABLE4[reg], t4.get((reg,)))
    m_, r_, s_ = (f1(t4, (x,)) for x in ("mixed", "real_only", "synthetic_only"))
    statement("§4.3", "mixed > real-only > synthetic-only", "0.880 > 0.644 > 0.112",
              f"{'/'.join(f'{x:.3f}' for x in t_seeds)} / {r_:.3f} / {s_:.3f}" if None not in (m_, r_, s_) else "",
              None if None in (m_, r_, s_) else per_seed(lambda x: x > r_ > s_), "strict order of test F1")
    statement("§5.1", "synthetic data raises real-only by ≈ 0.24", "+0.236",
              " / ".join(f"{x - r_:+.3f}" for x in t_seeds) if None not in (m_, r_) else "",
              None if None in (m_, r_) else per_seed(lambda x: x - r_ >= 0.1), "mixed − real-only ≥ 0.10")
    statement("§4.3", "synthetic-only collapses on real test", "0.112", _fmt(s_), None if s_ is None else s_ < 0.3, "F1 < 0.30")
    for m in ("logreg_frame", "logreg_window", "conv1d", "transformer"):
        if m in params.experiments.models:
            number("§4.3", f"{model_label(m, W)}, real-only", paper.REAL_ONLY_BY_MODEL[m], ro.get((m,)))

    # §4.4 seeds.
    if all_seeds:
        v = np.array([r.macro_f1 for r in sd.values()])
        weakest = {pd.DataFrame(r.test["per_class"]).sort_values("f1")["class"].iloc[0] for r in sd.values()}
        statement("§4.4", "stable across seeds", "0.877 ± 0.003", f"{v.mean():.3f} ± {v.std(ddof=1):.3f}", v.std(ddof=1) <= 0.01,
                  "std over seeds ≤ 0.01")
        statement("§4.4", "RESET is the weakest class for every seed", "RESET", ", ".join(sorted(weakest)), weakest == {"RESET"},
                  "the lowest-F1 class is RESET at every seed")
    else:
        statement("§4.4", "stable across seeds", "0.877 ± 0.003", "", None, "std over seeds ≤ 0.01")
        statement("§4.4", "RESET is the weakest class for every seed", "RESET", "", None, "the lowest-F1 class is RESET at every seed")

    # §4.1 / §5.3 per-class extremes and confusions.
    base = res["confusion"].get(("transformer",))
    if base is not None:
        # judged at every seed where all were trained (the figure shows seed 0)
        summaries = [confusion_summary(r) for r in (seed_runs if base.key == base_key else [base])]
        cm, pc, off = summaries[0]
        orders = [p.sort_values("f1", ascending=False)["class"].tolist() for _, p, _ in summaries]
        order = orders[0]
        statement("§4.1", "highest per-class F1: LOOP_R, BEAT, LOOP_L", "0.96, 0.95, 0.95",
                  ", ".join(f"{c} {pc.set_index('class').loc[c, 'f1']:.2f}" for c in order[:3]),
                  [set(o[:3]) == {"LOOP_R", "BEAT", "LOOP_L"} for o in orders], "the same three classes on top")
        statement("§4.1", "lowest per-class F1: GRASP, RESET", "0.77, 0.74",
                  ", ".join(f"{c} {pc.set_index('class').loc[c, 'f1']:.2f}" for c in order[-2:]),
                  [set(o[-2:]) == {"GRASP", "RESET"} for o in orders], "the same two classes at the bottom")
        top = off.head(2)
        statement("§5.3", "largest confusions: PULL→GRASP, RESET→GRASP", "15.1%, 15.0%",
                  ", ".join(f"{t}→{p} {v:.1%}" for t, p, v in top[["true", "predicted", "fraction of true row"]].itertuples(index=False)),
                  [{(t, p) for t, p in zip(o.head(2)["true"], o.head(2)["predicted"])} == {("PULL", "GRASP"), ("RESET", "GRASP")}
                   for _, _, o in summaries],
                  "the same two off-diagonal cells are the largest")
    else:
        statement("§4.1", "highest per-class F1: LOOP_R, BEAT, LOOP_L", "0.96, 0.95, 0.95", "", None, "the same three classes on top")
        statement("§4.1", "lowest per-class F1: GRASP, RESET", "0.77, 0.74", "", None, "the same two classes at the bottom")
        statement("§5.3", "largest confusions: PULL→GRASP, RESET→GRASP", "15.1%, 15.0%", "", None,
                  "the same two off-diagonal cells are the largest")

    # §3.2 tracking coverage.
    cov = _coverage(out_dir)
    statement("§3.2", "a representative clip is ≈87% tracked", "87.2% (43.6% ArUco, 40.9% tape, 2.7% interpolated)",
              cov or "", None if cov is None else COMPARED, "shown for comparison only: the surrogate's coverage is not tuned to it")
    return pd.DataFrame(rows)


VISION_ROWS = ("SigLIP + Linear", "SigLIP + MLP", "Fusion (SigLIP+kin)", "SmolVLM zero-shot")
OFFLINE_VISION_ROW = "HOG + Linear (offline appearance)"


def _vision_rows(out_dir) -> dict[str, float | None]:
    """Validation macro-F1 of the vision rows of ``table2_models.csv`` as written by section 04
    (None where not run), the paper's four and our offline appearance row."""
    p = Path(out_dir) / "table2_models.csv"
    if not p.exists():
        return {}
    t = pd.read_csv(p)
    if "Model" not in t.columns or "Val macro-F1" not in t.columns:
        return {}
    out = {}
    for label in VISION_ROWS + (OFFLINE_VISION_ROW,):
        v = pd.to_numeric(t.loc[t["Model"] == label, "Val macro-F1"], errors="coerce").dropna()
        out[label] = float(v.iloc[0]) if len(v) else None
    return out


def _coverage(out_dir) -> str | None:
    """Our pooled and median-clip coverage from ``coverage.csv`` (section 02)."""
    p = Path(out_dir) / "coverage.csv"
    if not p.exists():
        return None
    t = pd.read_csv(p).set_index("clip")
    rows = {k: t.loc[k] for k in t.index if str(k).startswith("ours:")}
    if not rows:
        return None
    fmt = lambda r: (f"{r['coverage_%']:.1f}% ({r['aruco_%']:.1f}% ArUco, {r['tape_%']:.1f}% tape, "   # noqa: E731
                     f"{r['interp_%']:.1f}% interpolated)")
    return "; ".join(f"{k.removeprefix('ours: ')}: {fmt(r)}" for k, r in rows.items())


def below_paper_scale(params: Params) -> list[str]:
    """How ``params`` falls short of the paper's scale (empty at paper scale)."""
    out = []
    if params.sim.episodes < 299:
        out.append(f"{params.sim.episodes} sim episodes, not 299")
    if params.recordings.n_clips < 50:
        out.append(f"{params.recordings.n_clips} clips, not 50")
    if params.train.epochs < 12:
        out.append(f"{params.train.epochs} epochs, not 12")
    if params.train.max_train_windows:
        out.append(f"at most {params.train.max_train_windows:,} training windows")
    if len(params.train.seeds) < 3:
        out.append(f"{len(params.train.seeds)} seed(s), not 3")
    return out


def _settings(values: dict, prefix: str = "") -> str:
    """``key: value`` pairs as the params file writes them (booleans lower-case), in backticks."""
    return ", ".join(f"`{prefix}{k}: {str(v).lower() if isinstance(v, bool) else v}`" for k, v in values.items())


def _training_line(params: Params) -> str:
    """Which training path made the numbers: the paper's, or the named speed options."""
    t = params.train
    opts = {k: (getattr(t, k), v) for k, v in faithful_train().items()}
    kept = (f" Weights kept: `train.weights: {t.weights}`" + (
        " (the paper's: the last epoch's)." if t.weights == "last" else
        " -- a named stabilising option, not the paper's (the last epoch's); why, and every option's seed spread: "
        "notebook 07."))
    shown = _settings({k: v for k, (v, _) in opts.items()}, "train.")
    if t.precision == "auto":            # say what it resolved to on the machine that ran it
        from rugbot.train import resolve_device, resolve_precision
        shown = shown.replace("`train.precision: auto`",
                              f"`train.precision: auto` (here {resolve_precision('auto', resolve_device(t.device))})")
    if all(v == faithful for v, faithful in opts.values()):
        return f"Training: {shown} (the paper's fp32 path), device `{t.device}`." + kept
    return (f"Training: {shown}, device `{t.device}` -- measured speed options, not the paper's; their speed and F1 parity "
            "with fp32 are measured by `benchmarks/train_throughput.py` (small data) and `benchmarks/precision_parity.py` "
            f"(this profile, every seed), the LSTM's by `benchmarks/lstm_throughput.py`; {_settings(faithful_train())} "
            "is the paper's path.") + kept


def write(params: Params, frame_table: pd.DataFrame, out_dir: str | Path, source: str) -> Path:
    """Write ``<out_dir>/REPRODUCTION.md``; ``source`` says where the real split came from."""
    c = claims(params, frame_table, out_dir)
    counts = c["holds"].map(_category).value_counts()
    small = below_paper_scale(params)
    text = [
        "# Reproduction report",
        "",
        *([f"> **{params.profile} scale: the verdicts below are not evidence.** This run is smaller than the paper's "
           f"({'; '.join(small)}); its holds / does-not-hold marks show that every check runs, not what the paper's "
           "claims are worth. The paper-scale report is `figures/REPRODUCTION.md`.", ""] if small else []),
        f"Profile `{params.profile}` (params hash `{params.hash()}`). Generated by `rugbot.reproduction.write` from the run store "
        "and the section tables; every number of ours is produced by the code at these parameters.",
        "",
        f"**The real split here is {source}.** " + (
            "The paper's 50 recorded clips are not public; the surrogate demonstrator renders overhead clips of a hand-held hook "
            "with human-like, stochastic timing, and they go through the same tracker. Agreement or disagreement with the "
            "paper's real-video numbers is therefore a statement about this surrogate, not about the paper's recordings."
            if "surrogate" in source else "Recorded clips supplied by the user replace the surrogate demonstrator."),
        "",
        _training_line(params),
        "",
        RULE,
        "",
        f"Claims: {len(c)}; hold: {counts.get(YES, 0)}; hold at some seeds only: {counts.get(SOME_SEEDS, 0)}; "
        f"do not hold: {counts.get(NO, 0)}; not run: {counts.get(NOT_RUN, 0)}; shown without a verdict: {counts.get(COMPARED, 0)}.",
        "",
        to_markdown(c),
        *beyond_section(out_dir),
    ]
    return write_text(Path(out_dir) / "REPRODUCTION.md", "\n".join(text))


BEYOND_TABLES = ("segments", "temporal_decoding", "annotators", "demonstrators")


def beyond_section(out_dir) -> list[str]:
    """"Beyond the paper": notebook 09's results in plain words, read from its tables (none: not run)."""
    from rugbot.beyond import findings

    t = {n: pd.read_csv(Path(out_dir) / f"{n}.csv") if (Path(out_dir) / f"{n}.csv").exists() else None for n in BEYOND_TABLES}
    lines = ["", "## Beyond the paper (notebook 09)", ""]
    if all(v is None for v in t.values()):
        return lines + ["Not run (notebook 09 writes `segments`, `temporal_decoding`, `annotators` and `demonstrators`)."]
    lines += ["Not claims of the paper: what its per-frame evaluation leaves open (§5.3) and its limitations 1-2 (one "
              "demonstrator, one annotator), measured on the same stored runs. Tables: " +
              ", ".join(f"`{n}.md`" + ("" if t[n] is not None else " (not written)") for n in BEYOND_TABLES) + ".", ""]
    return lines + [f"- {x}" for x in findings(t["segments"], t["temporal_decoding"], t["annotators"], t["demonstrators"])]

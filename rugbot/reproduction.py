"""``REPRODUCTION.md``: every quantitative claim of the paper, its number, ours, and whether it holds.

The report reads results only -- trained runs from the run store, and the vision rows and the
coverage from the tables their sections wrote -- it never trains. A claim whose runs are not
in the store is listed as "not run". The claims are rows of data with one evaluator, and how
"holds" is decided is stated once (:mod:`rugbot.tables.claims`, :data:`~rugbot.tables.claims.RULE`).
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from rugbot import grid, paper, runs
from rugbot.cache import write_text
from rugbot.params import Params, faithful_train
from rugbot.report import to_markdown
from rugbot.tables.claims import COMPARED, NO, NOT_RUN, RULE, YES, Stored, claim_rows, evaluate
from rugbot.tables.why import Diagnostics

SOME_SEEDS = "at some seeds only"      # the category of "at k of n seeds" verdicts, in the counts


def _category(holds: str) -> str:
    return SOME_SEEDS if holds.startswith("at ") and holds.endswith(" seeds") else holds


def _stored(params: Params, frame_table: pd.DataFrame) -> dict[str, dict]:
    """Each section's stored results (no training), keyed like :func:`rugbot.grid.section_specs`."""
    out = {}
    for s in grid.SECTIONS:
        out[s] = {k: r for k, spec in grid.section_specs(params, frame_table, s).items()
                  if (r := runs.load(spec)) is not None}
    return out


def claims(params: Params, frame_table: pd.DataFrame, out_dir: str | Path, n_boot: int | None = None) -> pd.DataFrame:
    """One row per claim: section, claim, paper, ours, holds, criterion (read from the stores; never trains)."""
    n_boot = params.train.bootstrap if n_boot is None else n_boot
    s = Stored(params, _stored(params, frame_table), _vision_rows(out_dir), _coverage(out_dir), n_boot,
               Diagnostics(out_dir))
    return evaluate(claim_rows(params), s)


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
    for label in (*paper.VISION_ROWS, OFFLINE_VISION_ROW):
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
    from rugbot.engine.config import resolve
    for option, model in (("precision", "transformer"), ("attention", "transformer"), ("lstm_kernel", "lstm")):
        if getattr(t, option) == "auto":   # say what it resolved to on the machine that ran it
            here = getattr(resolve(t, model, models=params.models, width=params.windows.width), option)
            shown = shown.replace(f"`train.{option}: auto`", f"`train.{option}: auto` (here {here})")
    if all(v == faithful for v, faithful in opts.values()):
        return f"Training: {shown} (the paper's fp32 path), device `{t.device}`." + kept
    return (f"Training: {shown}, device `{t.device}` -- measured speed options, not the paper's; their speed and F1 parity "
            "with fp32 are measured by `benchmarks/train_throughput.py` (small data) and `benchmarks/precision_parity.py` "
            f"(this profile, every seed), the LSTM's by `benchmarks/lstm_throughput.py`; {_settings(faithful_train())} "
            "is the paper's path.") + kept


CAN_TELL = [
    "## What this report can and cannot tell",
    "",
    "- It can tell whether each quantitative claim of the paper holds for this code at these parameters, on this "
    "real split, with the run-to-run spread allowed for (the rule below).",
    "- It cannot tell whether the paper's numbers hold on the paper's own recordings, which are not public. A claim that "
    "fails here is a fact about our data and code, or about the paper; the *why* column gives the diagnostic measured "
    "beside it (notebook 10, `rugbot.diagnostics`), and says \"unexplained\" where none was. A measured number beside a "
    "disagreement is evidence about where the information sits, not proof of the cause.",
    "- It is not a search for settings that make the paper's numbers come true: the surrogate's parameters are set from "
    "the task, and no default moves because another value agrees better with the paper.",
    "- Which verdicts rest on what the surrogate assumes (where the knots are tied, mirrored loops, the tracker's noise) "
    "is measured on a reduced grid at the end (notebook 10, `rugbot.sensitivity`): there a claim is robust, "
    "assumption-dependent, or fails under every variant tried.",
    "",
]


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
        *CAN_TELL,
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
        *closed_loop_section(out_dir),
        *data_volume_section(params, out_dir),
        *sensitivity_section(params, out_dir, c),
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


def closed_loop_section(out_dir) -> list[str]:
    """Beyond the paper, its limitation 5: notebook 11's closed loop in plain words (none: not run)."""
    from rugbot.closed_loop import describe

    table, faults = (Path(out_dir) / f"{n}.csv" for n in ("closed_loop", "closed_loop_faults"))
    lines = ["", "## Closed loop in simulation (notebook 11)", ""]
    if not table.exists() or not faults.exists():
        return lines + ["Not run (notebook 11 writes `closed_loop` and `closed_loop_faults`)."]
    t, f = pd.read_csv(table), pd.read_csv(faults, keep_default_na=False)
    return lines + ["The paper's fifth limitation: no closed-loop evaluation. Here stored classifiers are the knot "
                    "FSM's sensor for the simulated SO-101, with injected faults (`closed_loop.md`, "
                    "`closed_loop_faults.md`, figure `closed_loop`).", "", describe(t, f)]


def data_volume_section(params: Params, out_dir) -> list[str]:
    """Beyond the paper, its limitation 3: notebook 12's equal-data curves in plain words (none: not run)."""
    from rugbot.data_volume import describe

    table, gap = (Path(out_dir) / f"{n}.csv" for n in ("data_volume", "data_volume_domain"))
    lines = ["", "## Kinematics against appearance on equal data (notebook 12)", ""]
    if not table.exists():
        return lines + ["Not run (notebook 12 writes `data_volume`)."]
    t = pd.read_csv(table, keep_default_na=False, na_values=[""])
    g = pd.read_csv(gap) if gap.exists() else None
    dv = params.data_volume
    return lines + [f"The paper's third limitation: its vision rows learn from ~3.5K frames, its kinematic rows from 295K windows. "
                    f"Here every model learns from the same frames at {', '.join(f'{s:,}' for s in dv.sizes)} training frames, "
                    f"real only or with {dv.sim_share:.0%} of them rendered sim frames ({dv.render_episodes} sim episodes "
                    f"rendered, every {dv.render_every} frames), scored on every real test frame (`data_volume.md`, figure "
                    "`data_volume`).", "", describe(t, g, dv.sim_share)]


def sensitivity_section(params: Params, out_dir, claims_table: pd.DataFrame | None = None) -> list[str]:
    """The closing summary: each claim the sensitivity grid judged, robust / assumption-dependent /
    failing everywhere, read from notebook 10's ``sensitivity_long`` table (none: not run); a claim
    whose grid baseline disagrees with ``claims_table`` (the full run's verdicts) is listed apart."""
    from rugbot import sensitivity as S

    lines = ["", "## Robust, assumption-dependent, or failing everywhere (notebook 10)", ""]
    path = Path(out_dir) / "sensitivity_long.csv"
    if not path.exists():
        return lines + ["Not run (notebook 10 writes `sensitivity` and `sensitivity_long`)."]
    long = pd.read_csv(path, dtype=str).fillna("")
    flips = S.flips(long)
    sp = params.sensitivity
    names = [n for n in dict.fromkeys(long["variant"]) if n != S.BASELINE]
    lines += [f"Each claim that the reduced grid judges, under the baseline (the assumptions as they stand) and under "
              f"{len(names)} variant(s), by the rule above with one seed: {sp.clips} surrogate clips "
              f"({sp.split.train}/{sp.split.val}/{sp.split.test}), {sp.sim_episodes} episodes, at most "
              f"{sp.train_windows:,} training windows a run. The grid is smaller than the run above, so its baseline "
              "verdicts can differ from the table's: those claims are listed apart, since there the grid cannot speak for "
              "the full run. Elsewhere a row shows whether an assumption moves a verdict. Per variant and claim, with "
              "the numbers: `sensitivity.md`.", "",
              "Variants: " + "; ".join(f"**{n}** ({v.why})" if (v := sp.variants.get(n)) else f"**{n}**" for n in names)
              + ".", ""]
    full = None if claims_table is None else {(r.section, r.claim): r.holds for r in claims_table.itertuples(index=False)}
    for cat, claims in S.summary(long, full).items():
        lines.append(f"- **{cat}** ({len(claims)}): " + ("; ".join(claims) if claims else "none") + ".")
    if len(flips):
        lines += ["", "Verdicts that an assumption moves (baseline → variant):", ""]
        lines += [f"- {r.section}: {r.claim} — under **{r.variant}**: {r.baseline} → {r.varied}" for r in flips.itertuples(index=False)]
    else:
        lines += ["", "No variant moves a verdict of the grid's baseline."]
    return lines

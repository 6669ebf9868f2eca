"""Beyond the paper (notebook 09): the questions a reader asks next (paper §5.3, §5.4 limitations 1-2).

Nothing here trains. It reads the stored runs of Table 2 (every kinematic model, mixed, seed 0)
and of the seeds (the mixed Transformer at every seed), with their per-window test
probabilities, and:

* :func:`segment_table` -- segment-level scores as action-segmentation work reports them (Edit,
  F1@k; :mod:`rugbot.segments`) beside frame macro-F1, per test clip and pooled, with 95%
  intervals over clips;
* :func:`decoding_table` -- the same predictions decoded under the cyclic FSM of Figure 3
  (:class:`rugbot.decoding.FsmDecoder`; durations from the real training clips' segments):
  offline Viterbi, and the causal forward filter a robot could run online, with its latency;
* :func:`annotator_table` -- a second annotator (:func:`rugbot.recordings.second_annotations`):
  agreement with the first (:mod:`rugbot.agreement`), and the mixed Transformer scored against each;
* :func:`demonstrator_table` -- the stored models on a second demonstrator's clips
  (:func:`rugbot.recordings.second_demonstrator`), or on each demonstrator named by a recorded
  folder's ``demonstrators.csv``.
"""
from __future__ import annotations

import numpy as np
import pandas as pd

from rugbot.errors import RugbotError
from rugbot import agreement, decoding, metrics, segments
from rugbot.features import ablation_mask
from rugbot.models import label as model_label
from rugbot.recordings import FIRST
from rugbot.runs import RunResult
from rugbot.taxonomy import ABBREVS, COLOURS, N_CLASSES, NAMES
from rugbot.windows import from_frame_table


NO_SECOND = "0 (no second annotator's boundary files; recorded clips: add <clip>.labels2.csv)"


class StoredRunError(RugbotError, ValueError):
    """A stored run that cannot be used here (one line naming the run)."""


def _name(r: RunResult) -> str:
    s = r.spec
    return f"{s['model']}/{s['regime']}/{s['ablation']}/seed{s['seed']} ({r.key})"


def test_rows(frame_table: pd.DataFrame) -> pd.DataFrame:
    """The real test rows in frame-table order: the order of every run's stored test arrays."""
    m = (frame_table["domain"] == "real").to_numpy() & (frame_table["split"] == "test").to_numpy()
    return frame_table.loc[m, ["episode", "frame", "label"]].reset_index(drop=True)


def checked(r: RunResult, rows: pd.DataFrame) -> RunResult:
    """``r`` when its stored test arrays are usable: probabilities present, finite, one row per
    test frame, in the frame table's order. Otherwise a :class:`StoredRunError` naming the run
    (an entry of an older store has another key, so it is retrained, never read here)."""
    p = None if r.proba is None else np.asarray(r.proba)
    if p is None or p.ndim != 2 or p.shape != (len(r.y_true), N_CLASSES):
        raise StoredRunError(f"run {_name(r)}: stored test probabilities have shape "
                             f"{None if p is None else p.shape}, expected ({len(r.y_true)}, {N_CLASSES}); retrain it")
    if not np.isfinite(p).all():
        raise StoredRunError(f"run {_name(r)}: stored test probabilities hold NaN or Inf; retrain it")
    if len(r.y_true) != len(rows) or not np.array_equal(np.asarray(r.y_true), rows["label"].to_numpy()) \
            or not np.array_equal(np.asarray(r.clips).astype(str), rows["episode"].astype(str).to_numpy()):
        raise StoredRunError(f"run {_name(r)}: its stored test frames are not this frame table's real test frames "
                             "(another data version?); retrain it")
    return r


# ------------------------------------------------------------------------------------------
# Segment metrics
# ------------------------------------------------------------------------------------------
def _scores(y, pred, clips, overlaps) -> dict:
    s = segments.segment_scores(y, pred, clips, overlaps)
    return {"macro-F1": metrics.macro_f1(y, pred), "Edit": s["edit"], **{k: s[k] for k in s if k.startswith("f1@")}}, s


def segment_table(results: dict[tuple, RunResult], rows: pd.DataFrame, overlaps=segments.DEFAULT_OVERLAPS,
                  n_boot: int = 1000) -> pd.DataFrame:
    """Per model: pooled frame macro-F1, Edit and F1@k with 95% intervals over test clips, then
    one row per test clip."""
    out = []
    for (m,), r in results.items():
        r = checked(r, rows)
        name = model_label(m, r.spec["width"])
        pooled, s = _scores(r.y_true, r.y_pred, r.clips, overlaps)
        ci = segments.segment_ci(r.y_true, r.y_pred, r.clips, n_boot, overlaps=overlaps) if n_boot else {}
        f_lo, f_hi = r.ci(n_boot) if n_boot else (np.nan, np.nan)
        row = {"Model": name, "Clip": "all (pooled)", "Frames": len(r.y_true)}
        for k, v in pooled.items():
            row[k] = v
            lo, hi = (f_lo, f_hi) if k == "macro-F1" else ci.get(k.lower() if k == "Edit" else k, (np.nan, np.nan))
            row[f"{k} 95% CI"] = f"{lo:.3f}–{hi:.3f}" if not np.isnan(lo) else ""
        out.append(row)
        per = s["per_clip"].set_index("clip")
        for clip in per.index:
            mk = np.asarray(r.clips).astype(str) == str(clip)
            out.append({"Model": name, "Clip": str(clip), "Frames": int(mk.sum()),
                        "macro-F1": metrics.macro_f1(r.y_true[mk], r.y_pred[mk]), "Edit": per.loc[clip, "edit"],
                        **{k: per.loc[clip, k] for k in per.columns if k.startswith("f1@")}})
    t = pd.DataFrame(out)
    cols = ["Model", "Clip", "Frames"] + [c for c in t.columns if c not in ("Model", "Clip", "Frames") and "CI" not in c]
    cols += [c for c in t.columns if "CI" in c]
    return t[cols].fillna({c: "" for c in t.columns if "CI" in c})


# ------------------------------------------------------------------------------------------
# FSM-constrained decoding
# ------------------------------------------------------------------------------------------
def fit_decoder(frame_table: pd.DataFrame, quantile: float = 0.05) -> decoding.FsmDecoder:
    """The FSM decoder with durations and transition shares from the real training clips (the
    domain being decoded: a person's tempo, not the robot's)."""
    m = (frame_table["domain"] == "real").to_numpy() & (frame_table["split"] == "train").to_numpy()
    if not m.any():
        raise ValueError("fit_decoder: the frame table has no real training clips to take durations from")
    t = frame_table.loc[m, ["episode", "label"]]
    return decoding.FsmDecoder.fit([g["label"].to_numpy() for _, g in t.groupby("episode", sort=False)], quantile=quantile)


DECODERS = ("raw", "FSM Viterbi (offline)", "FSM filter (causal)")


def decode_all(r: RunResult, decoder: decoding.FsmDecoder) -> dict[str, np.ndarray]:
    """Per decoder, the test predictions of ``r``: raw argmax, Viterbi, causal filter."""
    return {"raw": np.asarray(r.y_pred), "FSM Viterbi (offline)": decoding.decode_clips(decoder, r.proba, r.clips),
            "FSM filter (causal)": decoding.decode_clips(decoder, r.proba, r.clips, causal=True)}


def _latency(y, pred, clips) -> np.ndarray:
    c = np.asarray(clips).astype(str)
    out = [segments.boundary_latency(y[c == k], pred[c == k]) for k in pd.unique(c)]
    return np.concatenate(out) if out else np.zeros(0)


def decoding_table(results: dict[tuple, RunResult], rows: pd.DataFrame, decoder: decoding.FsmDecoder,
                   overlaps=segments.DEFAULT_OVERLAPS) -> tuple[pd.DataFrame, dict]:
    """Per model and decoder: macro-F1, Edit, F1@k, their change from the raw predictions, the two
    largest confusions, and the latency at true boundaries (frames until the new class is first
    output; 'missed' boundaries never reach it inside the segment). Also returns the decoded
    predictions, keyed (model, decoder)."""
    out, decoded = [], {}
    for (m,), r in results.items():
        r = checked(r, rows)
        y, clips = np.asarray(r.y_true), np.asarray(r.clips)
        base = None
        for dec, pred in decode_all(r, decoder).items():
            decoded[(m, dec)] = pred
            sc, _ = _scores(y, pred, clips, overlaps)
            base = base or sc
            lat = _latency(y, pred, clips)
            ok = lat[~np.isnan(lat)]
            top = segments.top_confusions(y, pred, k=2)
            out.append({"Model": model_label(m, r.spec["width"]), "Decoder": dec, **sc,
                        **{f"Δ {k}": sc[k] - base[k] for k in sc},
                        "Top confusions": "; ".join(f"{a}→{b} {v:.1%}" for a, b, v in top),
                        "Latency median (frames)": float(np.median(ok)) if len(ok) else np.nan,
                        "Latency mean (frames)": float(ok.mean()) if len(ok) else np.nan,
                        "Boundaries missed": f"{int(np.isnan(lat).sum())}/{len(lat)}"})
    return pd.DataFrame(out), decoded


def plot_decoding(r: RunResult, decoded: dict, model: str, clip: str | None = None):
    """One test clip as colour bands: ground truth, raw predictions, Viterbi, causal filter."""
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    clips = np.asarray(r.clips).astype(str)
    clip = clip or pd.unique(clips)[0]
    mk = clips == clip
    bands = [("ground truth", np.asarray(r.y_true)[mk])] + [(d, decoded[(model, d)][mk]) for d in DECODERS]
    fig, axes = plt.subplots(len(bands), 1, figsize=(12, 0.55 * len(bands) + 1.4), sharex=True)
    cmap = ListedColormap(COLOURS)
    for ax, (name, lab) in zip(axes, bands):
        ax.imshow(lab[None, :], aspect="auto", cmap=cmap, vmin=-0.5, vmax=N_CLASSES - 0.5, interpolation="nearest")
        ax.set_yticks([0], [name])
        f1 = "" if name == "ground truth" else f"  macro-F1 {metrics.macro_f1(bands[0][1], lab):.3f}, " \
                                                 f"Edit {segments.edit_score(bands[0][1], lab):.3f}"
        ax.text(1.005, 0.5, f1.strip(), transform=ax.transAxes, va="center", fontsize=8)
    axes[-1].set_xlabel("frame (20 fps)")
    fig.legend(handles=[Patch(color=COLOURS[i], label=f"{ABBREVS[i]} {NAMES[i]}") for i in range(N_CLASSES)],
               loc="lower center", ncol=N_CLASSES, fontsize=7, frameon=False)
    fig.suptitle(f"{model_label(r.spec['model'], r.spec['width'])}, test clip {clip}: FSM decoding", fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 0.86, 1))
    return fig


# ------------------------------------------------------------------------------------------
# A second annotator
# ------------------------------------------------------------------------------------------
def annotator_table(frame_table: pd.DataFrame, labels_b: dict[str, np.ndarray], seed_runs: dict[tuple, RunResult],
                    n_boot: int = 1000) -> tuple[pd.DataFrame, np.ndarray]:
    """Agreement of the two annotators (frame-level Cohen's kappa, boundary offsets of B from A in
    frames) on every clip both labelled, and the mixed Transformer's test macro-F1 scored against
    each annotator at every seed. Returns the table and every boundary offset."""
    real = frame_table[frame_table["domain"] == "real"]
    a_all, b_all, offs = [], [], []
    for clip, g in real.groupby("episode", sort=False):
        if clip not in labels_b:
            continue
        a, b = g["label"].to_numpy(), labels_b[clip]
        if len(b) != len(a):
            raise ValueError(f"second annotator: clip {clip}: {len(b)} labelled frames, the frame table has {len(a)}")
        a_all.append(a)
        b_all.append(b)
        offs.append(agreement.boundary_offsets(a, b))
    if not a_all:
        return pd.DataFrame([{"Measure": "clips labelled by both", "Value": NO_SECOND}]), np.zeros(0)
    a, b, offs = np.concatenate(a_all), np.concatenate(b_all), np.concatenate(offs)
    o = offs[~np.isnan(offs)]
    rows = [{"Measure": "clips labelled by both", "Value": f"{len(a_all)}"},
            {"Measure": "frame agreement", "Value": f"{(a == b).mean():.3f}"},
            {"Measure": "Cohen's kappa (frames)", "Value": f"{agreement.cohen_kappa(a, b):.3f}"},
            {"Measure": "boundary offset B − A, frames: mean / median",
             "Value": f"{o.mean():+.2f} / {np.median(o):+.1f}" if len(o) else "—"},
            {"Measure": "boundary offset, 10th–90th percentile (frames)",
             "Value": f"{np.percentile(o, 10):+.0f} to {np.percentile(o, 90):+.0f}" if len(o) else "—"},
            {"Measure": "boundaries within ±2 frames", "Value": f"{(np.abs(o) <= 2).mean():.1%}" if len(o) else "—"}]
    rows_t = test_rows(frame_table)
    have = np.array([c in labels_b for c in rows_t["episode"].astype(str)])
    yb = np.full(len(rows_t), -1)
    for c in pd.unique(rows_t["episode"].astype(str)):
        if c in labels_b:
            mk = (rows_t["episode"].astype(str) == c).to_numpy()
            yb[mk] = labels_b[c][rows_t.loc[mk, "frame"].to_numpy()]
    for (s,), r in seed_runs.items():
        r = checked(r, rows_t)
        ya, pred, clips = np.asarray(r.y_true)[have], np.asarray(r.y_pred)[have], np.asarray(r.clips)[have]
        fa, fb = metrics.macro_f1(ya, pred), metrics.macro_f1(yb[have], pred)
        la, ha = metrics.bootstrap_ci(ya, pred, clips, n_boot)
        lb, hb = metrics.bootstrap_ci(yb[have], pred, clips, n_boot)
        rows.append({"Measure": f"Transformer (mixed), seed {s}: test macro-F1 against A / against B",
                     "Value": f"{fa:.3f} [{la:.3f}–{ha:.3f}] / {fb:.3f} [{lb:.3f}–{hb:.3f}] (Δ {fb - fa:+.3f})"})
    return pd.DataFrame(rows), offs


def plot_offsets(offsets: np.ndarray):
    """Histogram of the second annotator's boundary offsets from the first (frames)."""
    import matplotlib.pyplot as plt

    o = offsets[~np.isnan(offsets)]
    fig, ax = plt.subplots(figsize=(6, 3.2))
    if len(o):
        lo, hi = int(np.floor(o.min())), int(np.ceil(o.max()))
        ax.hist(o, bins=np.arange(lo - 0.5, hi + 1.5), color="#4C72B0", edgecolor="white")
        ax.axvline(np.median(o), color="black", ls="--", lw=1, label=f"median {np.median(o):+.0f}")
        ax.legend(fontsize=8)
    ax.set(xlabel="boundary of annotator B − boundary of annotator A (frames, 20 fps)", ylabel="boundaries",
           title="where the second annotator marks each boundary")
    fig.tight_layout()
    return fig


# ------------------------------------------------------------------------------------------
# A second demonstrator
# ------------------------------------------------------------------------------------------
def _predict(r: RunResult, table: pd.DataFrame) -> np.ndarray:
    w = from_frame_table(table, max(r.spec["width"], 1), ablation_mask(r.spec["ablation"]), "second demonstrator frames")
    return r.model().predict(w)


def demonstrator_table(results: dict[tuple, RunResult], rows: pd.DataFrame, who: dict[str, str],
                       frames_b: pd.DataFrame | None = None, n_boot: int = 1000) -> pd.DataFrame:
    """Test macro-F1 of each stored model (trained on the training clips, mixed) on each
    demonstrator's test clips, with 95% intervals over clips and the change from the first.

    ``who`` names the demonstrator of each test clip (:func:`rugbot.recordings.demonstrators`);
    ``frames_b`` is the second surrogate person's frame table (their clips are run through each
    stored model; nothing is retrained)."""
    out, seen = [], set()
    for key, r in results.items():
        if r.key in seen:           # Table 2's Transformer is the seed-0 run of the seeds
            continue
        seen.add(r.key)
        r = checked(r, rows)
        name = model_label(r.spec["model"], r.spec["width"]) + (f", seed {r.spec['seed']}" if len(key) and isinstance(key[0], int) else "")
        clips = np.asarray(r.clips).astype(str)
        groups = {}
        for d in sorted(set(who.get(c, FIRST) for c in clips)):
            mk = np.array([who.get(c, FIRST) == d for c in clips])
            groups[d] = (np.asarray(r.y_true)[mk], np.asarray(r.y_pred)[mk], clips[mk])
        if frames_b is not None and len(frames_b):
            groups["B"] = (frames_b["label"].to_numpy(), _predict(r, frames_b),
                                                     frames_b["episode"].astype(str).to_numpy())
        first = None
        for d, (y, pred, c) in groups.items():
            f = metrics.macro_f1(y, pred)
            lo, hi = metrics.bootstrap_ci(y, pred, c, n_boot)
            first = f if first is None else first
            out.append({"Model": name, "Demonstrator": d, "Test clips": len(set(c)), "Frames": len(y),
                        "Test macro-F1": f, "95% CI": f"{lo:.3f}–{hi:.3f}" if n_boot else "", "Δ vs first": f - first})
    return pd.DataFrame(out)


# ------------------------------------------------------------------------------------------
# In words
# ------------------------------------------------------------------------------------------
def _pooled(seg: pd.DataFrame) -> pd.DataFrame:
    return seg[seg["Clip"] == "all (pooled)"].set_index("Model")


def describe(seg: pd.DataFrame, dec: pd.DataFrame, ann: pd.DataFrame, demo: pd.DataFrame) -> str:
    """The notebook's results in plain words (also the report's "beyond the paper" lines)."""
    return "\n".join(f"- {line}" for line in findings(seg, dec, ann, demo))


def findings(seg: pd.DataFrame, dec: pd.DataFrame, ann: pd.DataFrame, demo: pd.DataFrame) -> list[str]:
    out = []
    if seg is not None and len(seg):
        s = _pooled(seg)
        k = [c for c in s.columns if c.startswith("f1@") and "CI" not in c]
        best = s["Edit"].idxmax()
        out.append("Segments: " + "; ".join(f"{m} macro-F1 {r['macro-F1']:.3f}, Edit {r['Edit']:.3f}, {k[-1]} {r[k[-1]]:.3f}"
                                            for m, r in s.iterrows()) + f". Highest Edit: {best}.")
    if dec is not None and len(dec):
        v = dec[dec["Decoder"] == "FSM Viterbi (offline)"].set_index("Model")
        c = dec[dec["Decoder"] == "FSM filter (causal)"].set_index("Model")
        out.append("FSM Viterbi decoding changes macro-F1 by " + ", ".join(f"{m} {r['Δ macro-F1']:+.3f}" for m, r in v.iterrows())
                   + "; Edit by " + ", ".join(f"{m} {r['Δ Edit']:+.3f}" for m, r in v.iterrows()) + ".")
        out.append("The causal filter (no look-ahead) changes macro-F1 by " + ", ".join(f"{m} {r['Δ macro-F1']:+.3f}" for m, r in c.iterrows())
                   + "; its median latency at a true boundary is " + ", ".join(
                       f"{m} {r['Latency median (frames)']:.0f}" for m, r in c.iterrows()) + " frames (20 fps).")
        raw = dec[dec["Decoder"] == "raw"].set_index("Model")
        t = [m for m in raw.index if m.startswith("Transformer")]
        if t:
            out.append(f"{t[0]}: largest confusions raw {raw.loc[t[0], 'Top confusions']}; after Viterbi {v.loc[t[0], 'Top confusions']}.")
    if ann is not None and len(ann) and "Cohen's kappa (frames)" not in set(ann["Measure"]):
        out.append(f"Second annotator: {ann['Value'].iloc[0]}.")
    elif ann is not None and len(ann):
        a = ann.set_index("Measure")["Value"]
        f = [x for x in a.index if x.startswith("Transformer")]
        out.append(f"Second annotator: Cohen's κ {a['''Cohen's kappa (frames)''']}, boundary offset (mean / median) "
                   f"{a['boundary offset B − A, frames: mean / median']} frames; " + "; ".join(
                       f"{x.split(':')[0]}: {a[x]}" for x in f) + " (test macro-F1 against A / against B).")
    if demo is not None and len(demo) and (demo["Demonstrator"] != demo["Demonstrator"].iloc[0]).any():
        parts = []
        for m, g in demo.groupby("Model", sort=False):
            if len(g) > 1:
                parts.append(f"{m} {g['Test macro-F1'].iloc[0]:.3f} → {g['Test macro-F1'].iloc[1]:.3f} ({g['Δ vs first'].iloc[1]:+.3f})")
        out.append(f"Second demonstrator ({demo['Demonstrator'].iloc[0]} → {demo[demo['Demonstrator'] != demo['Demonstrator'].iloc[0]]['Demonstrator'].iloc[0]}): "
                   + "; ".join(parts) + ".")
    return out

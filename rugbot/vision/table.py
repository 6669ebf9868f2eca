"""The vision rows of Table 2 (paper §2.5, §4.1): every row that can run here, the others marked.

Rows (validation macro-F1, marked ``val*`` as in the paper; with ``vision.eval_test`` the same
heads are also scored on test-clip frames, marked ``test``):

============================  =========  ==========================================  =============
Model                         Input      trained on                                   needs
============================  =========  ==========================================  =============
SigLIP + Linear               768-d      probe frames of train clips                  siglip_dir
SigLIP + MLP                  768-d      probe frames of train clips                  siglip_dir
Fusion (SigLIP+kin)           781-d      fusion frames of train clips                 siglip_dir
SmolVLM zero-shot             RGB        nothing (smoke test on smolvlm_frames)       smolvlm_dir
HOG + Linear (offline)        HOG        probe frames of train clips                  nothing
============================  =========  ==========================================  =============

A row whose weights directory is absent is ``not run (weights not present: <dir>)``; one whose
directory holds the wrong model or a broken file is ``not run (<one-line reason>)``. The HOG
row needs no download and always runs, so the table always has a vision row measured here.
:func:`rugbot.tables.table2.merge_table2` puts these rows into Table 2.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from rugbot import paper
from rugbot.params import Params
from rugbot.taxonomy import NAMES
from rugbot.vision import appearance, frames as F, heads as H, siglip, smolvlm
from rugbot.vision.weights import HUB_REPOS, WeightsError, WeightsMissing, locate

COLUMNS = ("Group", "Model", "Input", "Train windows", "F1", "Split", "Paper F1", "Status")
GROUP = paper.TABLE2_GROUPS["vision"]
LABEL = {key: label for label, key in paper.VISION_ROWS.items()}   # the paper's four rows, by their key in paper.TABLE2


@dataclass
class VisionResults:
    table: pd.DataFrame                     # the Table 2 vision rows (COLUMNS)
    notes: list[str] = field(default_factory=list)   # what ran, what did not and why, frame counts
    answers: pd.DataFrame | None = None     # SmolVLM raw answers (None when it did not run)
    frames: pd.DataFrame | None = None      # the sampled probe/fusion/test frames
    ci: dict = field(default_factory=dict)  # model -> 95% bootstrap interval of test macro-F1 over test clips

    def not_run(self) -> pd.DataFrame:
        return self.table[~self.table["Status"].str.startswith("run")]


def _row(model, inp, n_train, f1, split, paper_f1, status) -> dict:
    return dict(zip(COLUMNS, (GROUP, model, inp, n_train, f1, split, paper_f1, status)))


def _not_run(err: Exception) -> str:
    if isinstance(err, WeightsMissing):
        return f"not run (weights not present: {shown(getattr(err, 'model_dir', '?'))})"
    return f"not run ({_rel(err)})"


def _rel(msg) -> str:
    from rugbot.params import REPO_ROOT

    return str(msg).replace(str(REPO_ROOT) + "/", "")


def shown(path) -> str:
    """A path as tables show it: relative to the repository root when inside it (no machine paths in committed tables)."""
    from pathlib import Path

    from rugbot.params import REPO_ROOT

    try:
        return str(Path(path).resolve().relative_to(REPO_ROOT))
    except ValueError:
        return str(path)


def _eval_rows(model, inp, head_kind, vp, seed, X, ok, fr, mask, paper_key, status="run", ci=None, n_boot=0) -> list[dict]:
    """Fit one head on the train rows of ``mask`` and score it on val (and test) rows.

    ``ci`` (a dict) receives the 95% interval of the test macro-F1 over test clips (``n_boot`` resamples).
    """
    sel = mask & ok
    tr = sel & (fr["split"] == "train").to_numpy()
    y = fr["label"].to_numpy()
    out = []
    if tr.sum() == 0 or len(np.unique(y[tr])) < 2:
        return [_row(model, inp, int(tr.sum()), np.nan, "val*", paper.TABLE2.get(paper_key, np.nan),
                     "not run (fewer than two classes among the train frames)")]
    head, converged = H.fit(H.head_from_params(head_kind, vp, seed), X[tr], y[tr], balanced=vp.balanced)
    st = status if converged else f"{status} (solver did not converge)"
    for split, marker in (("val", "val*"), ("test", "test")):
        ev = sel & (fr["split"] == split).to_numpy()
        if split == "test" and not vp.eval_test:
            continue
        if split == "test" and ev.any() and ci is not None and n_boot > 0:
            from threadpoolctl import threadpool_limits

            from rugbot.metrics import bootstrap_ci
            with threadpool_limits(1):
                pred = head.predict(np.asarray(X[ev], np.float32))
            ci[model] = bootstrap_ci(y[ev], pred, fr["episode"].to_numpy()[ev], n_boot=n_boot, seed=seed)
        out.append(_row(model, inp, int(tr.sum()), H.score(head, X[ev], y[ev]) if ev.any() else np.nan, marker,
                        paper.TABLE2.get(paper_key, np.nan) if split == "val" else np.nan,
                        st if ev.any() else f"not run (no decoded {split} frames)"))
    return out


def run(params: Params, frame_table: pd.DataFrame, clips, progress: bool = True) -> VisionResults:
    """Run every vision row that can run; see the module docstring."""
    vp, seed = params.vision, params.seed
    fr = F.sample_frames(frame_table, clips, vp.probe_frames, vp.fusion_frames, vp.eval_test)
    probe, fusion = fr["probe"].to_numpy(), fr["fusion"].to_numpy()
    counts = fr.groupby("split").size().to_dict()
    sources = sorted(set(fr["source"])) if "source" in fr.columns else []
    domain = "real (surrogate)" if sources == ["surrogate"] else "real"
    notes = [f"Frames ({domain}): {int((probe & (fr['split'] != 'test')).sum())} probe and "
             f"{int((fusion & (fr['split'] != 'test')).sum())} fusion frames evenly strided over the train+val clips"
             + (f", {counts.get('test', 0)} test-clip frames at the same rate" if vp.eval_test else "")
             + f" (by split: {', '.join(f'{k} {v}' for k, v in sorted(counts.items()))})."]
    rows: list[dict] = []
    ci: dict = {}
    boot = dict(ci=ci, n_boot=params.train.bootstrap)

    # SigLIP probes and fusion
    sig_dir = locate(F.resolve(vp.siglip_dir), HUB_REPOS["siglip"])
    try:
        emb = siglip.embeddings(sig_dir, fr, batch_size=vp.batch_size, progress=progress)
        notes.append(f"SigLIP ({shown(sig_dir)}): {emb.X.shape[1]}-d embeddings, {'loaded from the cache' if emb.cached else 'computed'}; "
                     f"{emb.report.line()}.")
        d = emb.X.shape[1]
        rows += _eval_rows(LABEL["siglip_linear"], f"{d}-d", "linear", vp, seed, emb.X, emb.ok, fr, probe, "siglip_linear", **boot)
        rows += _eval_rows(LABEL["siglip_mlp"], f"{d}-d", "mlp", vp, seed, emb.X, emb.ok, fr, probe, "siglip_mlp", **boot)
        Xf = H.fuse(emb.X, F.kinematics(fr))
        rows += _eval_rows(LABEL["fusion"], f"{Xf.shape[1]}-d", "fusion", vp, seed, Xf, emb.ok, fr, fusion, "fusion", **boot)
    except (WeightsMissing, WeightsError) as e:
        status = _not_run(e)
        notes.append(f"SigLIP rows not run: {_rel(e)}. See the README (vision weights) for how to place them.")
        for key, inp in (("siglip_linear", "768-d"), ("siglip_mlp", "768-d"), ("fusion", "781-d")):
            rows.append(_row(LABEL[key], inp, None, np.nan, "val*", paper.TABLE2[key], status))

    # SmolVLM zero-shot smoke test
    smoke_marker = f"val† ({vp.smolvlm_frames}-frame smoke test)" if vp.smolvlm_split == "val" else \
        f"{vp.smolvlm_split}† ({vp.smolvlm_frames}-frame smoke test)"
    vlm_dir = locate(F.resolve(vp.smolvlm_dir), HUB_REPOS["smolvlm"])
    answers_df = None
    try:
        smoke = F.smoke_frames(frame_table, clips, vp.smolvlm_frames, vp.smolvlm_split)
        ans, rep = smolvlm.answers(vlm_dir, smoke, vp.smolvlm_max_new_tokens, progress=progress)
        answers_df = answer_table(smoke, ans)
        dec = answers_df[answers_df["decoded"]]
        from rugbot.metrics import macro_f1
        f1 = macro_f1(dec["label"].to_numpy(), dec["pred"].to_numpy()) if len(dec) else np.nan
        unparsed = int((dec["pred"] < 0).sum())
        notes.append(f"SmolVLM ({shown(vlm_dir)}): {len(dec)} frames answered, {unparsed} answer(s) unparseable "
                     f"(counted wrong); {rep.line()}.")
        rows.append(_row(LABEL["smolvlm"], "RGB", None, f1, smoke_marker, paper.TABLE2["smolvlm"], "run"))
    except (WeightsMissing, WeightsError) as e:
        notes.append(f"SmolVLM row not run: {_rel(e)}. See the README (vision weights) for how to place them.")
        rows.append(_row(LABEL["smolvlm"], "RGB", None, np.nan, smoke_marker, paper.TABLE2["smolvlm"], _not_run(e)))

    # Offline appearance baseline (always runs)
    hog = appearance.hog_features(fr, size=vp.hog_size, progress=progress)
    notes.append(f"HOG + Linear (offline appearance baseline, not in the paper): {hog.X.shape[1]}-d HOG of "
                 f"{vp.hog_size[0]}x{vp.hog_size[1]} grey frames; {hog.report.line()}.")
    rows += _eval_rows("HOG + Linear (offline appearance)", f"HOG {hog.X.shape[1]}-d", "linear", vp, seed,
                       hog.X, hog.ok, fr, probe, "", status="run (not in the paper)", **boot)

    table = pd.DataFrame(rows, columns=list(COLUMNS))
    # ints, or None where nothing was trained (SmolVLM, rows not run): object, so csv/md show a blank
    table["Train windows"] = pd.Series([None if v is None or v != v else int(v) for v in table["Train windows"]], dtype=object)
    table["_o"] = [1 if s == "test" else 0 for s in table["Split"]]
    table = table.sort_values("_o", kind="stable").drop(columns="_o").reset_index(drop=True)
    return VisionResults(table=table, notes=notes, answers=answers_df, frames=fr, ci=ci)


def answer_table(frames: pd.DataFrame, answers: list) -> pd.DataFrame:
    """One row per smoke-test frame: clip, frame, true label, raw answer, parsed label (-1 = unparseable), correct."""
    pred = [(-1 if (p := smolvlm.parse_answer(a)) is None else p) if a is not None else -1 for a in answers]
    lab = frames["label"].to_numpy().astype(int)
    return pd.DataFrame({
        "clip": frames["episode"].to_numpy(), "frame": frames["frame"].to_numpy().astype(int),
        "label": lab, "true": [NAMES[i] for i in lab],
        "answer": answers, "pred": pred, "parsed": [NAMES[p] if p >= 0 else "(unparseable)" for p in pred],
        "correct": np.asarray(pred) == lab, "decoded": [a is not None for a in answers],
    })


def table2_rows(params: Params, frame_table: pd.DataFrame, clips, progress: bool = True) -> pd.DataFrame:
    """The Table 2 vision rows as a DataFrame (``run(...).table``)."""
    return run(params, frame_table, clips, progress=progress).table


def smolvlm_answers(params: Params, frame_table: pd.DataFrame, clips, progress: bool = True) -> pd.DataFrame | None:
    """SmolVLM raw answers for display (cached; None when its weights are not present)."""
    vp = params.vision
    smoke = F.smoke_frames(frame_table, clips, vp.smolvlm_frames, vp.smolvlm_split)
    try:
        ans, _ = smolvlm.answers(locate(F.resolve(vp.smolvlm_dir), HUB_REPOS["smolvlm"]), smoke, vp.smolvlm_max_new_tokens, progress=progress)
    except (WeightsMissing, WeightsError):   # run() says which and why
        return None
    return answer_table(smoke, ans)

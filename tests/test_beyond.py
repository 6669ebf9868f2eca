"""Notebook 09's machinery on real stored runs of a toy table: bad stored runs are named, a second
annotator's files are checked, demonstrators are read from a recorded folder (issue 15)."""
import dataclasses

import numpy as np
import pandas as pd
import pytest
from sklearn.metrics import cohen_kappa_score

from rugbot import beyond, recordings, runs, toy
from rugbot.params import load
from rugbot.recordings.labels import write_boundaries
from rugbot.recordings.surrogate.annotator import annotate_late


@pytest.fixture(scope="module")
def table():
    return toy.frame_table(n_sim=3, n_real=(3, 1, 2), frames=120, noise=0.5, seed=5)


@pytest.fixture(scope="module")
def stored(table, tmp_path_factory):
    """A real logistic-regression run and a real Transformer run, trained into a private store."""
    mp = pytest.MonkeyPatch()
    mp.setenv("RUGBOT_CACHE", str(tmp_path_factory.mktemp("cache")))
    p = load("quick")
    p = p.model_copy(update={"train": p.train.model_copy(update={"epochs": 1, "max_train_windows": 300, "threads": 1})})
    out = {(m,): runs.run(runs.make_spec(p, table, m), table, progress=False, threads=1) for m in ("logreg_window", "transformer")}
    yield out
    mp.undo()


def test_the_tables_are_built_from_stored_runs(table, stored):
    rows = beyond.test_rows(table)
    seg = beyond.segment_table(stored, rows, n_boot=20)
    pooled = seg[seg["Clip"] == "all (pooled)"]
    assert len(pooled) == 2 and len(seg) == 2 * (1 + rows["episode"].nunique())
    assert pooled["macro-F1"].tolist() == pytest.approx([r.macro_f1 for r in stored.values()])
    dec, decoded = beyond.decoding_table(stored, rows, beyond.fit_decoder(table))
    assert set(dec["Decoder"]) == set(beyond.DECODERS) and len(dec) == 6
    raw = dec[dec["Decoder"] == "raw"]
    assert (raw["Δ macro-F1"] == 0).all()
    v = decoded[("transformer", "FSM Viterbi (offline)")]
    from rugbot.taxonomy import is_allowed
    clips = np.asarray(stored[("transformer",)].clips)
    for c in np.unique(clips):
        s = v[clips == c]
        assert all(is_allowed(a, b) for a, b in zip(s[:-1], s[1:]))       # never a transition the FSM forbids
    demo = beyond.demonstrator_table(stored, rows, {c: "A" for c in clips}, table[table["split"] == "test"].reset_index(drop=True), n_boot=10)
    assert set(demo["Demonstrator"]) == {"A", "B"}


def test_a_stored_run_that_cannot_be_used_is_named(table, stored):
    rows = beyond.test_rows(table)
    r = stored[("transformer",)]
    for bad, why in ((dataclasses.replace(r, proba=r.proba[:, :3]), "shape"),
                     (dataclasses.replace(r, proba=np.where(np.arange(len(r.proba))[:, None] == 4, np.nan, r.proba)), "NaN"),
                     (dataclasses.replace(r, y_true=r.y_true[::-1].copy()), "not this frame table")):
        with pytest.raises(beyond.StoredRunError, match=f"transformer/mixed/full/seed0 \\({r.key}\\).*{why}"):
            beyond.segment_table({("transformer",): bad}, rows, n_boot=0)


def test_the_second_annotator_marks_late_and_kappa_is_cohens(table, stored):
    lab = np.repeat([0, 1, 2, 3, 4], 20)
    rows = annotate_late(lab, np.random.default_rng(0), delay_frames=4, sd_frames=0)
    assert [s for s, _, _ in rows] == [0, 24, 44, 64, 84]
    real = table[table["domain"] == "real"]
    shifted = {c: np.roll(g["label"].to_numpy(), 3) for c, g in real.groupby("episode")}
    ann, offs = beyond.annotator_table(table, shifted, {(0,): stored[("transformer",)]}, n_boot=10)
    a = np.concatenate([g["label"].to_numpy() for _, g in real.groupby("episode", sort=False)])
    b = np.concatenate([shifted[c] for c, _ in real.groupby("episode", sort=False)])
    kappa = float(ann.set_index("Measure").loc["Cohen's kappa (frames)", "Value"])
    assert kappa == pytest.approx(cohen_kappa_score(a, b), abs=5e-4)
    assert np.nanmedian(offs) == 3


def _recorded(tmp_path):
    p = load("quick", overrides={"recordings.clips_dir": str(tmp_path)})
    cl = pd.DataFrame({"clip": ["c1", "c2", "c3"], "video": [str(tmp_path / f"c{i}.mp4") for i in (1, 2, 3)],
                       "frames": [30, 30, 30], "excluded": [False, False, False], "truth": [None] * 3})
    return p, cl


def test_a_second_annotators_file_must_cover_the_same_clip(tmp_path):
    p, cl = _recorded(tmp_path)
    write_boundaries(tmp_path / "c1.labels2.csv", "c1", [(0, 14, 0), (15, 29, 1)])      # good
    write_boundaries(tmp_path / "c2.labels2.csv", "c3", [(0, 29, 0)])                   # another clip's
    write_boundaries(tmp_path / "c3.labels2.csv", "c3", [(0, 19, 0)])                   # short of the clip
    labels, refused = recordings.second_annotations(p, cl)
    assert list(labels) == ["c1"] and labels["c1"].tolist() == [0] * 15 + [1] * 15
    assert set(refused) == {"c2", "c3"}
    assert "c2.labels2.csv" in refused["c2"] and "c3.labels2.csv" in refused["c3"]


def test_demonstrators_are_read_from_a_recorded_folder(tmp_path):
    p, cl = _recorded(tmp_path)
    assert recordings.demonstrators(p, cl) == {"c1": "A", "c2": "A", "c3": "A"}
    (tmp_path / "demonstrators.csv").write_text("clip,demonstrator\nc1,Ayşe\nc3,Mehmet\n")
    assert recordings.demonstrators(p, cl) == {"c1": "Ayşe", "c2": "A", "c3": "Mehmet"}
    (tmp_path / "demonstrators.csv").write_bytes("\ufeffclip,demonstrator\nc2,Ayşe\n".encode())   # saved by a spreadsheet
    assert recordings.demonstrators(p, cl)["c2"] == "Ayşe"
    for text, why in (("clip,who\nc1,x\n", "columns"), ("clip,demonstrator\nc9,x\n", "row 2: clip 'c9' is not a clip"),
                      ("clip,demonstrator\nc1,x\nc1,y\n", "row 3: clip 'c1' listed twice"),
                      ("clip,demonstrator\nc1,\n", "row 2: clip 'c1' has an empty demonstrator name")):
        (tmp_path / "demonstrators.csv").write_text(text)
        with pytest.raises(recordings.RecordingsError, match=f"demonstrators.csv: {why}"):
            recordings.demonstrators(p, cl)

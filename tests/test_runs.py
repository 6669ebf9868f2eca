"""Run store and regimes: cached results come back without retraining, a changed parameter
reruns only what depends on it, bad input is refused before training, notebook 04 runs."""
import os

import numpy as np
import pytest

from rugbot import runs, toy
from rugbot.features import FEATURE_NAMES, FrameTableError
from rugbot.params import load


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def table():
    return toy.frame_table(n_sim=4, n_real=(2, 1, 2), frames=120, noise=0.6, seed=5)


def quick(**train):
    p = load("quick")
    return p.model_copy(update={"train": p.train.model_copy(update={"epochs": 1, "max_train_windows": 500, "bootstrap": 50, **train})})


def test_regimes_select_the_right_rows(table):
    for regime, domains in (("mixed", {"sim", "real"}), ("real_only", {"real"}), ("synthetic_only", {"sim"})):
        r = runs.regime_rows(table, regime)
        assert set(table.loc[r["train"], "domain"]) == domains and set(table.loc[r["train"], "split"]) == {"train"}
        assert set(table.loc[r["test"], "domain"]) == {"real"} and set(table.loc[r["test"], "split"]) == {"test"}
        assert set(table.loc[r["val"], "split"]) == {"val"}


def test_cached_result_is_returned_without_retraining(store, table, monkeypatch):
    p = quick()
    spec = runs.make_spec(p, table, "conv1d")
    first = runs.run(spec, table, progress=False, threads=1)
    assert not first.cached and runs.store_path(spec.key).exists()
    assert first.train_windows == 500 and len(first.y_pred) == (table["split"] == "test").sum()
    assert set(first.clips) == set(table.loc[table["split"] == "test", "episode"])
    assert len(first.history["loss"]) == 1 and first.wall_s > 0 and first.versions["torch"]
    monkeypatch.setattr(runs.models, "build", lambda *a, **k: pytest.fail("retrained a cached run"))
    again = runs.run(runs.make_spec(p, table, "conv1d"), table, progress=False)
    assert again.cached and again.key == first.key
    assert np.array_equal(again.y_pred, first.y_pred) and again.state == first.state
    monkeypatch.undo()
    lo, hi = again.ci(50)
    assert lo <= again.macro_f1 <= hi
    # the stored weights rebuild the model and give the same predictions
    rebuilt = again.model()
    test = runs.datasets(spec, table)[2][0]
    assert np.array_equal(rebuilt.predict(test), first.y_pred)


def test_a_changed_parameter_reruns_only_what_depends_on_it(table):
    base = quick()
    more_epochs = quick(epochs=2)
    for model, changes in (("transformer", True), ("conv1d", True), ("logreg_window", False), ("logreg_frame", False)):
        a, b = runs.make_spec(base, table, model), runs.make_spec(more_epochs, table, model)
        assert (a.key != b.key) == changes, model
    # centre-token-only touches only the Transformer; the window width not the per-frame LogReg
    ct = quick(center_token_only=True)
    assert runs.make_spec(ct, table, "transformer").key != runs.make_spec(base, table, "transformer").key
    assert runs.make_spec(ct, table, "lstm").key == runs.make_spec(base, table, "lstm").key
    w9 = base.model_copy(update={"windows": base.windows.model_copy(update={"width": 9})})
    assert runs.make_spec(w9, table, "logreg_frame").key == runs.make_spec(base, table, "logreg_frame").key
    assert runs.make_spec(w9, table, "logreg_window").key != runs.make_spec(base, table, "logreg_window").key
    # seeds, regimes, ablations and new data all make new runs; the same request is the same run
    t = runs.make_spec(base, table, "transformer")
    assert t.key == runs.make_spec(base, table, "transformer", "mixed", "full", base.train.seeds[0]).key
    assert len({t.key, runs.make_spec(base, table, "transformer", seed=1).key,
                runs.make_spec(base, table, "transformer", "real_only").key,
                runs.make_spec(base, table, "transformer", ablation="no_arm_joints").key}) == 4
    changed = table.copy()
    changed.loc[changed.index[-1], "hook_x"] += 0.5                       # one real test value
    assert runs.make_spec(base, changed, "transformer").key != t.key
    sim_changed = table.copy()
    sim_changed.loc[0, "hook_x"] += 0.5                                    # a sim row: real_only unaffected
    assert runs.make_spec(base, sim_changed, "transformer", "real_only").key == runs.make_spec(base, table, "transformer", "real_only").key


def test_a_regimes_data_hash_is_its_rows_hash_computed_once_per_table(table, monkeypatch):
    """The value the run store's keys hold (so stored runs stay valid): the first 16 hex digits of
    the SHA-256 of the regime's rows' pandas hashes; a table and regime are hashed once (a grid
    makes one spec per run of one table), and another table is hashed for itself."""
    import hashlib
    import pandas as pd
    from rugbot.features import FRAME_COLUMNS
    calls = []
    real = runs.regime_rows
    monkeypatch.setattr(runs, "regime_rows", lambda df, r: calls.append(r) or real(df, r))
    t = table.copy()
    rows = real(t, "real_only")
    sel = rows["train"] | rows["val"] | rows["test"]
    want = hashlib.sha256(pd.util.hash_pandas_object(t[list(FRAME_COLUMNS)], index=False).to_numpy()[sel].tobytes())
    assert runs.data_hash(t, "real_only") == want.hexdigest()[:16] == runs.data_hash(t, "real_only")
    assert calls == ["real_only"]
    assert runs.data_hash(t.copy(), "real_only") == want.hexdigest()[:16] and calls == ["real_only"] * 2
    assert runs.data_hash(t, "mixed") != runs.data_hash(t, "real_only")
    # the masks: compared in the columns' own dtype, a missing value in no split
    s = t.astype({"domain": "string[pyarrow]", "split": "string[pyarrow]"})
    s.loc[s.index[0], "split"] = pd.NA
    got = real(s, "mixed")
    assert not any(m[0] for m in got.values())
    assert all(np.array_equal(got[k][1:], real(t, "mixed")[k][1:]) for k in got)


def test_ablation_mask_applies_to_train_and_test(table):
    spec = runs.make_spec(quick(), table, "transformer", ablation="no_arm_joints")
    (xtr, _, _), _, (xte, _, _) = runs.datasets(spec, table)
    j = [FEATURE_NAMES.index(c) for c in FEATURE_NAMES if c.startswith("j")]
    assert (xtr.batch(np.arange(len(xtr)))[..., j] == 0).all() and (xte.batch(np.arange(len(xte)))[..., j] == 0).all()
    assert (xtr.batch(np.arange(len(xtr)))[..., 0] != 0).any()


@pytest.mark.parametrize("breakage, message", [
    (lambda d: d.assign(hook_vx=d["hook_vx"].where(d.index != 7, np.nan)), "non-finite feature value.*hook_vx.*frame 7"),
    (lambda d: d.drop(columns=["j4_wrist_roll"]), "missing column.*j4_wrist_roll"),
    (lambda d: d.assign(extra=1.0), "20 columns, expected 19"),
    (lambda d: d.assign(label=d["label"].where(d.index != 3, 7)), "label 7 outside 0..6"),
    (lambda d: d[d["split"] != "test"], "the test split is empty"),
    (lambda d: d.assign(label=d["label"].where(~((d["domain"] == "real") & (d["split"] == "train") & (d["label"] == 4)), 3)),
     "regime real_only: class\\(es\\) BEAT missing from the training rows \\(real train\\)"),
])
def test_bad_input_refused_before_training(store, table, breakage, message, monkeypatch):
    bad = breakage(table.copy()).reset_index(drop=True)
    monkeypatch.setattr(runs.models, "build", lambda *a, **k: pytest.fail("training started on bad input"))
    with pytest.raises(FrameTableError, match=message) as e:
        runs.run_many([runs.make_spec(quick(), bad, "transformer", "real_only" if "BEAT" in message else "mixed")], bad, progress=False)
    assert str(e.value).startswith("frame table") and "\n" not in str(e.value)


def test_run_many_one_run_per_core_matches_sequential(tmp_path, monkeypatch, table):
    p = quick()
    specs = [runs.make_spec(p, table, "conv1d", seed=s) for s in (0, 1)]
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "a"))
    par = runs.run_many(specs, table, workers=2, progress=False)
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "b"))
    seq = runs.run_many(specs, table, workers=1, progress=False, threads=1)
    assert [r.key for r in par] == [s.key for s in specs]
    for a, b in zip(par, seq):
        assert np.array_equal(a.y_pred, b.y_pred) and a.history["loss"] == b.history["loss"]
    assert par[0].macro_f1 != par[1].macro_f1 or par[0].history["loss"] != par[1].history["loss"]
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "a"))
    assert all(r.cached for r in runs.run_many(specs, table, workers=2, progress=False))


def test_logreg_threads_one_fits_on_one_blas_thread_in_a_pool_and_here_and_is_keyed(tmp_path, monkeypatch, table):
    """``models.logreg.threads: 1`` fits and predicts on one BLAS thread, in a pool's worker and in this
    process, and gives the process its own threads back. The default (null) leaves BLAS as the
    process has it: one thread per core in each worker, as the committed runs fitted. Set, the option
    is in the run's key; unset, the key is the one it always was."""
    from threadpoolctl import threadpool_limits

    from rugbot.models.logreg import blas_thread_count

    def with_threads(n):
        p = quick()
        return p.model_copy(update={"models": p.models.model_copy(update={"logreg": p.models.logreg.model_copy(update={"threads": n})})})
    one = [runs.make_spec(with_threads(1), table, "logreg_window", seed=s) for s in (0, 1)]
    default = [runs.make_spec(with_threads(None), table, "logreg_window", seed=s) for s in (0, 1)]
    assert "threads" not in default[0].hyper and one[0].hyper["threads"] == 1 and one[0].key != default[0].key
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "a"))
    assert [r.history["blas_threads"] for r in runs.run_many(one + default, table, workers=2, progress=False)] == \
        [1, 1, blas_thread_count(), blas_thread_count()]
    pooled = runs.load(one[0])
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "b"))
    with threadpool_limits(limits=2, user_api="blas"):             # the process as a 2-core host has it
        here = runs.run(one[0], table, progress=False, threads=1)
        assert here.history["blas_threads"] == 1 and blas_thread_count() == 2
        assert runs.run(default[1], table, progress=False, threads=1).history["blas_threads"] == 2
    assert here.state == pooled.state and np.array_equal(here.proba, pooled.proba)


def test_notebook_04_executes_in_the_quick_profile(quick_paper):
    import pandas as pd

    from rugbot import paper
    out = quick_paper
    t = pd.read_csv(out / "table2_models.csv")
    assert (out / "table2_models.md").read_text().count("\n") == len(t) + 2
    kin = t[t["Group"] == "Kinematic (Group A)"]
    assert list(kin["Model"]) == ["LogReg (per-frame)", "LogReg (window-11)", "LSTM", "Conv1D", "Transformer"]
    assert list(kin["Input"]) == ["13-d", "143-d", "[11,13]", "[11,13]", "[11,13]"]
    assert kin["Test macro-F1"].between(0, 1).all() and (kin["Train windows"] > 0).all()
    assert list(kin["Paper F1"]) == [paper.TABLE2[k] for k in ("logreg_frame", "logreg_window", "lstm", "conv1d", "transformer")]
    assert (t["Group"] == "Sim-to-real (Group E)").sum() == 1
    vision = t[t["Group"] == "Vision (Group C)"]
    md = (out / "table2_models.md").read_text()
    assert "HOG + Linear (offline appearance)" in md                       # the offline row always runs
    for name in ("SigLIP + Linear", "SigLIP + MLP", "Fusion (SigLIP+kin)", "SmolVLM zero-shot"):
        row = vision[vision["Model"] == name]
        assert len(row) == 1, name
        status = str(row["Status"].iloc[0])
        assert status == "run" or status.startswith("not run (weights not present"), (name, status)


def test_labels_follow_the_window_width(store, table):
    """W = 7 gives "LogReg (window-7)" and 91-d in Table 2, not the paper's window-11 / 143-d."""
    from rugbot import models, params
    p = params.load("quick", overrides={"windows.width": 7, "train.max_train_windows": 500})
    assert models.label("logreg_window", 7) == "LogReg (window-7)" and models.label("lstm", 7) == "LSTM"
    res = {(m,): runs.run(runs.make_spec(p, table, m), table, progress=False, threads=1)
           for m in ("logreg_frame", "logreg_window")}
    from rugbot.tables.table2 import table2_kinematic
    t2 = table2_kinematic(res, n_boot=0)
    kin = t2[t2["Group"] == "Kinematic (Group A)"]
    assert list(kin["Model"]) == ["LogReg (per-frame)", "LogReg (window-7)"]
    assert list(kin["Input"]) == ["13-d", "91-d"]


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage", "empty", "other_run"])
def test_a_broken_or_misplaced_store_entry_is_never_used_but_recomputed(store, table, damage, caplog):
    p = quick()
    spec = runs.make_spec(p, table, "logreg_frame")
    good = runs.run(spec, table, progress=False)
    path = runs.store_path(spec.key)
    blob = path.read_bytes()
    if damage == "truncate":
        path.write_bytes(blob[: len(blob) // 2])
    elif damage == "flip":                       # one byte of the payload changed, the zip still readable
        runs.run(runs.make_spec(p, table, "logreg_frame", seed=1), table, progress=False)   # another entry beside it
        import zipfile
        with zipfile.ZipFile(path) as z:
            members = {n: z.read(n) for n in z.namelist()}
        members["y_pred.npy"] = members["y_pred.npy"][:-1] + bytes([members["y_pred.npy"][-1] ^ 1])
        with zipfile.ZipFile(path, "w") as z:
            for n, b in members.items():
                z.writestr(n, b)
    elif damage == "garbage":
        path.write_bytes(os.urandom(2000))
    elif damage == "empty":
        path.write_bytes(b"")
    else:                                        # another run's entry copied onto this run's name
        other_spec = runs.make_spec(p, table, "logreg_window")
        runs.run(other_spec, table, progress=False)
        path.write_bytes(runs.store_path(other_spec.key).read_bytes())
    with caplog.at_level("WARNING"):
        assert runs.load(spec) is None                           # never used ...
    msg = " ".join(r.getMessage() for r in caplog.records)
    assert str(path) in msg and "recomputed" in msg, msg         # ... named in one line ...
    assert list(path.parent.glob(path.name + ".bad-*"))          # ... moved aside, not deleted
    again = runs.run(spec, table, progress=False)                # ... and recomputed
    assert not again.cached and np.array_equal(again.y_pred, good.y_pred)
    assert runs.load(spec) is not None and runs.load(spec).cached


def test_the_run_store_never_unpickles(store, table, monkeypatch):
    import pickle
    p = quick()
    spec = runs.make_spec(p, table, "conv1d")
    runs.run(spec, table, progress=False, threads=1)
    monkeypatch.setattr(pickle, "load", lambda *a, **k: pytest.fail("the run store unpickled"))
    monkeypatch.setattr(pickle, "loads", lambda *a, **k: pytest.fail("the run store unpickled"))
    r = runs.load(spec)
    assert r.cached and r.model() is not None

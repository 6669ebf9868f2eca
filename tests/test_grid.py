"""The experiment grid: shared runs trained once, the Dask executor, the reproduction report."""
import numpy as np
import pytest

from rugbot import grid, reproduction, runs, toy
from rugbot.params import load


@pytest.fixture(scope="module")
def table():
    return toy.frame_table(n_sim=3, n_real=(2, 1, 2), frames=110, noise=0.6, seed=3)


def small(executor="local", address=None, workers=1):
    p = load("quick")
    return p.model_copy(update={
        "train": p.train.model_copy(update={"epochs": 1, "max_train_windows": 300, "bootstrap": 30, "seeds": (0, 1), "threads": 1}),
        "experiments": p.experiments.model_copy(update={
            "models": ("logreg_frame", "conv1d", "transformer"), "ablations": ("full", "no_hook_vel", "no_arm_joints"),
            "executor": executor, "dask_address": address, "dask_timeout_s": 2, "workers": workers}),
    })


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_shared_runs_are_trained_once(store, table):
    p = small()
    distinct = grid.all_specs(p, table)
    asked = sum(len(grid.section_specs(p, table, s)) for s in grid.SECTIONS)
    assert asked > len(distinct)                       # sections really share runs
    share = grid.sharing(p, table)
    assert share.iloc[0]["run"] == "transformer/mixed/full/seed0" and share.iloc[0]["sections asking"] == 6   # closed_loop asks too
    trained = 0
    for s in grid.SECTIONS:
        trained += sum(not r.cached for r in grid.run_section(p, table, s, progress=False).values())
    assert trained == len(distinct)
    assert len(list((store / "runs").glob("*.npz"))) == len(distinct)
    again = sum(not r.cached for s in grid.SECTIONS for r in grid.run_section(p, table, s, progress=False).values())
    assert again == 0


def test_dask_local_cluster_gives_the_same_results_as_local(tmp_path, monkeypatch, table):
    distributed = pytest.importorskip("distributed")
    specs = list(grid.section_specs(small(), table, "table3").values())[:3]
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "local"))
    local = grid.execute(specs, table, small(), progress=False)
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "dask"))
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        remote = grid.execute(specs, table, small("dask", cluster.scheduler_address), progress=False)
    assert [r.key for r in remote] == [r.key for r in local]
    for a, b in zip(local, remote):
        assert not b.cached and np.array_equal(a.y_pred, b.y_pred) and a.macro_f1 == b.macro_f1
    assert len(list((tmp_path / "dask" / "runs").glob("*.npz"))) == 3   # results kept in the local store


def test_unreachable_dask_scheduler_fails_fast_naming_it(store, table):
    p = small("dask", "tcp://127.0.0.1:9")
    spec = grid.section_specs(p, table, "confusion")[("transformer",)]
    with pytest.raises(grid.GridError, match=r"dask scheduler tcp://127\.0\.0\.1:9 did not answer"):
        grid.connect(p.experiments.dask_address, timeout_s=2)
    runs.save(runs.run(spec, table, progress=False, threads=1))           # something cached ...
    with pytest.raises(grid.GridError):
        grid.execute([spec, grid.section_specs(p, table, "seeds")[(1,)]], table, p, progress=False)
    assert runs.load(spec) is not None                                      # ... is not lost


def test_unknown_section_is_refused(table):
    with pytest.raises(ValueError, match="unknown section 'table9'"):
        grid.section_specs(small(), table, "table9")


def test_reproduction_report_has_a_row_for_every_claim(store, table, tmp_path):
    p = small()
    empty = reproduction.claims(p, table, tmp_path)
    assert set(empty["holds"]) == {"not run"}                               # it never trains
    for s in grid.SECTIONS:
        grid.run_section(p, table, s, progress=False)
    c = reproduction.claims(p, table, tmp_path)
    assert len(c) == len(empty)
    n_models, n_abl = len(p.experiments.models), len(p.experiments.ablations)
    assert (c["section"] == "Table 2").sum() == n_models + 4                # kinematic rows + four vision rows
    assert (c["section"] == "Table 3").sum() == 2 * n_abl
    assert (c["section"] == "Table 4").sum() == 3
    for claim in ("Conv1D ≈ Transformer", "mixed > real-only > synthetic-only", "the LSTM collapses",
                  "mixed: arm joints are the most important group", "real-only: hook position and velocity are the dominant signals",
                  "largest confusions: PULL→GRASP, RESET→GRASP", "stable across seeds", "RESET is the weakest class for every seed"):
        assert claim in set(c["claim"]), claim
    kin = c[c["claim"].str.contains("mixed, test macro-F1")]
    assert kin["holds"].map(reproduction._category).isin(["yes", "no", reproduction.SOME_SEEDS]).all()
    path = reproduction.write(p, table, tmp_path, "the surrogate demonstrator")
    text = path.read_text()
    assert "The real split here is the surrogate demonstrator" in text and text.count("\n| ") >= len(c)

"""A grid stopped in the middle of training and run again (issue 31, item 4: a paper run that
survives being stopped).

A driver process trains a small grid through ``rugbot.grid.execute`` (two one-thread workers, as
the paper's pool) on a private store. It is killed with SIGKILL as soon as the first run is
stored, while the other worker is still training -- as papermill's kernel dies when ``make paper``
is stopped. Its workers must die with it. One missing run's entry is then cut short, as a writer
killed mid-write without the atomic rename would leave it. The rerun must train exactly the runs
the store lacks and read the others, and every result must be the one an uninterrupted run gives,
bit for bit (weights, test predictions, probabilities, macro-F1). Last, one network's entry is
removed: that lone run trains in the calling process, without a pool, and must come out as the
pool trains it -- on one thread, whatever ``train.threads`` says for a run trained alone.
"""
from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from rugbot.params import REPO_ROOT
from rugbot.progress import PROGRESS_ENV

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc to see the workers die")

DRIVER = textwrap.dedent('''
    """The grid of tests/test_resume.py: three runs in two one-thread workers, the LSTM the longest."""
    import json
    import sys

    MODELS = ("lstm", "conv1d", "logreg_frame")


    def problem():
        from rugbot import params, runs, toy
        # train.threads 2: what a run trained alone in this process would get if the pool's one thread
        # were not kept (then its bits would differ from the pool's)
        p = params.load("quick", overrides={"experiments.workers": 2, "train.threads": 2})
        df = toy.frame_table(n_sim=6, n_real=(3, 2, 2), frames=160, noise=1.0, seed=0)
        return p, df, [runs.make_spec(p, df, m) for m in MODELS]


    def main(out):
        from rugbot import grid
        p, df, specs = problem()
        res = grid.execute(specs, df, p, progress=False)
        with open(out, "w") as f:                             # only if it was not killed first
            json.dump({r.key: r.cached for r in res}, f)


    if __name__ == "__main__":
        main(sys.argv[1])
''')


def _driver(tmp_path: Path):
    path = tmp_path / "resume_driver.py"
    path.write_text(DRIVER)
    spec = importlib.util.spec_from_file_location("resume_driver", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return path, mod


def _env(cache: Path, tmpdir: str) -> dict:
    env = dict(os.environ, RUGBOT_CACHE=str(cache), RUGBOT_OUT=str(cache.parent / "out"), TMPDIR=tmpdir)
    env.pop(PROGRESS_ENV, None)                              # no progress lines into a paper run's log
    env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _alive_in_group(pgid: int) -> list[int]:
    """Processes (not zombies) of process group ``pgid``: the driver's workers, if any survive it."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()          # after "pid (comm) "
        if int(fields[2]) == pgid and fields[0] != "Z":
            out.append(int(d.name))
    return out


def _stored(store: Path) -> dict[str, tuple[int, int]]:
    """``{run key: (mtime_ns, size)}`` of the complete entries (``atomic_path``'s temp files are ``.*.tmp``)."""
    return {p.stem: (p.stat().st_mtime_ns, p.stat().st_size) for p in store.glob("*.npz")}


def test_a_grid_killed_mid_training_resumes_without_retraining_and_gives_the_uninterrupted_results(
        tmp_path, monkeypatch, killed_tmpdir):
    from rugbot import grid, runs

    path, drv = _driver(tmp_path)
    p, df, specs = drv.problem()
    keys = [s.key for s in specs]
    cache = tmp_path / "killed"
    store = cache / "runs"
    store.mkdir(parents=True)

    # 1. the grid, killed (SIGKILL, the driver alone: its workers must follow by themselves) once a
    #    run is stored, before the others are
    log_path = tmp_path / "first.log"          # a file, not a pipe: a surviving worker would hold a pipe open
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen([sys.executable, str(path), str(tmp_path / "first.json")], cwd=REPO_ROOT,
                                env=_env(cache, killed_tmpdir), start_new_session=True, stdout=log_file,
                                stderr=subprocess.STDOUT)
    try:
        t0 = time.monotonic()
        while not _stored(store) and proc.poll() is None and time.monotonic() - t0 < 120:
            time.sleep(0.02)
        proc.kill()
        proc.wait()
        t_kill = time.monotonic()
        while _alive_in_group(proc.pid) and time.monotonic() - t_kill < 15:
            time.sleep(0.1)
        survivors = _alive_in_group(proc.pid)
    finally:
        for pid in _alive_in_group(proc.pid):                 # never leave a worker behind
            os.kill(pid, signal.SIGKILL)
    log = log_path.read_text(errors="replace")[-2000:]
    assert not survivors, f"workers {survivors} outlived the killed grid by 15 s"
    assert not (tmp_path / "first.json").exists(), f"the grid finished before it could be killed:\n{log}"
    at_kill = _stored(store)
    missing = [k for k in keys if k not in at_kill]
    assert at_kill and missing, f"stored at the kill: {sorted(at_kill)} of {keys}\n{log}"
    # a writer killed mid-write without the atomic rename would leave this: a cut-short entry
    donor = store / f"{next(iter(at_kill))}.npz"
    (store / f"{missing[0]}.npz").write_bytes(donor.read_bytes()[: donor.stat().st_size * 3 // 5])

    # 2. the rerun trains exactly what is missing -- the cut-short entry is moved aside -- and reads the rest
    monkeypatch.setenv("RUGBOT_CACHE", str(cache))
    rerun = grid.execute(specs, df, p, progress=False)
    assert [r.key for r in rerun if not r.cached] == missing, "the rerun trained a stored run, or read a broken one"
    after = _stored(store)
    assert {k: after[k] for k in at_kill} == at_kill, "a stored run was written again"
    assert set(after) == set(keys)
    assert list(store.glob(f"{missing[0]}.npz.bad-*")), "the cut-short entry was not moved aside"

    # 3. the uninterrupted results: the same specs, each trained on one thread in this process
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "reference"))
    reference = [runs.run(s, df, progress=False, threads=1) for s in specs]
    monkeypatch.setenv("RUGBOT_CACHE", str(cache))

    def same(a, b) -> bool:
        return (np.array_equal(a.y_pred, b.y_pred) and np.array_equal(a.proba, b.proba) and a.state == b.state
                and a.macro_f1 == b.macro_f1 and a.val_macro_f1 == b.val_macro_f1)

    for s, b in zip(specs, reference):
        a = runs.load(s)
        assert a is not None and same(a, b), f"{s.label()}: the resumed grid's result is not the uninterrupted one"

    # 4. one network missing (the Conv1D, quick to train): it trains alone, here, as the pool trains it
    i = drv.MODELS.index("conv1d")
    (store / f"{keys[i]}.npz").unlink()
    import torch
    threads = torch.get_num_threads()
    again = grid.execute(specs, df, p, progress=False)
    assert [r.cached for r in again] == [j != i for j in range(len(specs))]
    assert same(again[i], reference[i]), "a lone run did not train on the pool's one thread"
    assert torch.get_num_threads() == threads, "the lone run left this process another thread count"

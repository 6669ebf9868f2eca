import os
import shutil
import tempfile
from collections import defaultdict
from pathlib import Path

import pytest
import torch

# one torch thread, as each run of the paper's pool trains (rugbot.runs.run_many), whichever test
# runs first (runs.run sets the count it is given; a test that trains through fit inherits this one)
torch.set_num_threads(1)

from rugbot.gl import headless

headless()   # the whole session, papermill kernels included, renders headless

# The cache of the person running the suite (RUGBOT_CACHE, else <repo>/.cache) is theirs: no test
# reads or writes it. It holds their run store and data, and their kernel calibrations, which
# `make paper` trusts -- a calibration the suite measured beside its other worker would be skewed.
SESSION_CACHE_ENV = "RUGBOT_TEST_SESSION_CACHE"   # the session's own cache
USERS_CACHE_ENV = "RUGBOT_TEST_USERS_CACHE"       # RUGBOT_CACHE as pytest found it ("" when unset)
QUICK_CACHE_ENV = "RUGBOT_TEST_QUICK_CACHE"       # the session's quick-profile data and runs (quick_cache)


def pytest_configure(config):
    """One cache for the whole session instead of the user's: the process that starts pytest makes
    it, and pytest-xdist's workers inherit it (they are started after this hook), so each kernel's
    calibration and the C kernels' build happen once a session, not once a worker. A test that
    needs a private cache still sets its own (``tmp_out``)."""
    if os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get(SESSION_CACHE_ENV):
        return                                            # an xdist worker: the controller made it
    d = tempfile.mkdtemp(prefix="rugbot-test-cache-")
    q = tempfile.mkdtemp(prefix="rugbot-test-quick-")
    config._rugbot_session_cache = [d, q]
    os.environ[USERS_CACHE_ENV] = os.environ.get("RUGBOT_CACHE", "")
    os.environ[SESSION_CACHE_ENV] = os.environ["RUGBOT_CACHE"] = d
    os.environ[QUICK_CACHE_ENV] = q


def pytest_unconfigure(config):
    for d in getattr(config, "_rugbot_session_cache", None) or ():
        shutil.rmtree(d, ignore_errors=True)


# Each worker's test seconds (setup + call + teardown), reported at the end of an xdist run: what
# the suite waits for is its busiest worker, which --durations alone does not show.
_SECONDS = defaultdict(float)       # worker -> seconds
_TESTS = defaultdict(set)           # worker -> node ids
_GROUPS = defaultdict(set)          # worker -> xdist groups it ran


def pytest_runtest_logreport(report):
    worker = getattr(report, "worker_id", None)          # set on the reports a worker sends the controller
    if worker is None:
        return
    _SECONDS[worker] += report.duration
    _TESTS[worker].add(report.nodeid)
    group = dict(report.user_properties).get("xdist_group")     # pytest_collection_modifyitems puts it there
    if group:
        _GROUPS[worker].add(group)


def pytest_terminal_summary(terminalreporter):
    if not _SECONDS:
        return
    terminalreporter.write_sep("=", "test seconds by worker (setup + call + teardown)")
    for worker in sorted(_SECONDS):
        held = f", holding group {', '.join(sorted(_GROUPS[worker]))}" if _GROUPS[worker] else ""
        terminalreporter.write_line(f"{worker}: {_SECONDS[worker]:.1f} s in {len(_TESTS[worker])} tests{held}")


@pytest.fixture
def tmp_out(tmp_path, monkeypatch):
    """Isolated output and cache folders, inherited by papermill kernels too."""
    out, cache = tmp_path / "out", tmp_path / "cache"
    monkeypatch.setenv("RUGBOT_OUT", str(out))
    monkeypatch.setenv("RUGBOT_CACHE", str(cache))
    return out


@pytest.fixture(scope="session")
def quick_cache():
    """One cache for the quick-profile data and runs, shared by every test that reads them, in
    both pytest-xdist workers (the controller makes it; its entries are written atomically, so a
    worker reads what the other has finished and makes only what is missing)."""
    return Path(os.environ[QUICK_CACHE_ENV])


@pytest.fixture(scope="session")
def quick_paper(quick_cache, tmp_path_factory):
    """The whole paper at quick scale, exactly as `make quick` runs it (the master notebook through
    papermill), once per test session. Returns the output folder; section tests read from it."""
    import papermill as pm

    from rugbot.runner import NOTEBOOKS_DIR

    out = tmp_path_factory.mktemp("quick-out")
    (out / "executed").mkdir()
    with pytest.MonkeyPatch.context() as mp:            # papermill kernels inherit the environment
        mp.setenv("RUGBOT_CACHE", str(quick_cache))
        mp.setenv("RUGBOT_OUT", str(out))
        # relative paths, as `make quick` gives them (papermill records them in the notebook)
        pm.execute_notebook(os.path.relpath(NOTEBOOKS_DIR / "00_paper.ipynb"), os.path.relpath(out / "executed" / "00_paper.ipynb"),
                            parameters={"profile": "quick"}, kernel_name="python3", cwd=str(NOTEBOOKS_DIR),
                            progress_bar=False)
    return out


@pytest.fixture(scope="session")
def problem():
    """A small separable toy problem: (train windows, labels, test windows, labels), W = 11."""
    from rugbot import toy
    from rugbot.windows import from_frame_table
    df = toy.frame_table(n_sim=10, n_real=(2, 1, 3), frames=200, noise=0.6, seed=3)
    w, y = from_frame_table(df, 11), df["label"].to_numpy()
    tr, te = (df["split"] == "train").to_numpy(), (df["split"] == "test").to_numpy()
    return w.subset(tr), y[tr], w.subset(te), y[te]


QUICK_GROUP = "quick"              # the tests that read the session's quick paper run
QUICK_CACHE_GROUP = "quick-cache"  # those that read only its cache: the data and the runs it trains


def pytest_collection_modifyitems(config, items):
    """With pytest-xdist (``make test`` runs ``-n 2 --dist loadgroup --no-loadscope-reorder``):

    * every test that reads the session's quick paper run goes to one worker, so that run is made
      once, and first, so it starts at once;
    * the tests that read only the quick cache (the browser's JupyterLab on it, the quick clips)
      form one group, last, so the other worker takes them after its own tests, by when the quick
      run has made the data and runs they read (they make what is still missing);
    * the other tests are shared by both workers in between.

    Without xdist the marks do nothing and the order is the one below."""
    first, middle, last = [], [], []
    for item in items:
        names = set(getattr(item, "fixturenames", ()))
        group = QUICK_GROUP if "quick_paper" in names else QUICK_CACHE_GROUP if "quick_cache" in names else None
        if group:
            item.add_marker(pytest.mark.xdist_group(group))
            item.user_properties.append(("xdist_group", group))    # the report names it (the summary above)
        (first if group == QUICK_GROUP else last if group else middle).append(item)
    items[:] = first + middle + last

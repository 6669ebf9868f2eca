import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import psutil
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
QUICK_RUN_ENV = "RUGBOT_TEST_QUICK_RUN"           # the session's quick paper run: out/, run.log, pid, done.json
NICE_ENV = "RUGBOT_TEST_NICE"                     # how much lower the tests' priority is than that run's (default 10)


def pytest_configure(config):
    """One cache for the whole session instead of the user's: the process that starts pytest makes
    it, and pytest-xdist's workers inherit it (they are started after this hook), so each kernel's
    calibration and the C kernels' build happen once a session, not once a worker. A test that
    needs a private cache still sets its own (``tmp_out``)."""
    if not config.option.collectonly:
        config._rugbot_nice = _nice_steps()               # a bad RUGBOT_TEST_NICE: one line, in every process, at once
    if os.environ.get("PYTEST_XDIST_WORKER") and os.environ.get(SESSION_CACHE_ENV):
        _start_quick_run_before_collection(config)        # an xdist worker: the controller made the folders
        return
    config._rugbot_t0 = psutil.Process().create_time()   # when pytest started (the summary's clock)
    d = tempfile.mkdtemp(prefix="rugbot-test-cache-")
    q = tempfile.mkdtemp(prefix="rugbot-test-quick-")
    r = tempfile.mkdtemp(prefix="rugbot-test-quick-run-")
    config._rugbot_session_cache = [d, q, r]
    os.environ[USERS_CACHE_ENV] = os.environ.get("RUGBOT_CACHE", "")
    os.environ[SESSION_CACHE_ENV] = os.environ["RUGBOT_CACHE"] = d
    os.environ[QUICK_CACHE_ENV] = q
    os.environ[QUICK_RUN_ENV] = r
    _start_quick_run_before_collection(config)


def pytest_unconfigure(config):
    for d in getattr(config, "_rugbot_session_cache", None) or ():
        shutil.rmtree(d, ignore_errors=True)


# ---------------------------------------------------------------------------------------------
# The session's quick paper run: one background process, started as soon as the tests are collected
# ---------------------------------------------------------------------------------------------
# It is the suite's longest chain (the whole paper at quick scale, ~4.5 min on 2 idle cores), and
# 39 tests read what it makes. So it runs beside the tests instead of inside one of them: the first
# xdist worker (or the only process) starts it, and every test process then lowers its own priority
# (``lower_priority``, RUGBOT_TEST_NICE steps): the other tests use the CPU the run leaves idle, and
# the run goes at nearly the pace it has alone. Both workers take the other tests meanwhile; those
# that read the run wait for it (``quick_paper``), those that read only its cache wait for its
# section 04, by when its data and every run of the grid are stored (``quick_cache``).
QUICK_FIXTURES = ("quick_paper", "quick_cache")   # the fixtures that read the run (below); a test asking for either reads it
QUICK_RUN_TIMEOUT_S = 3600          # the run alone takes ~4.5 min; a machine 10x slower still finishes


def _quick_run_dir() -> Path:
    return Path(os.environ[QUICK_RUN_ENV])


def _quick_run_done() -> Path:
    """The file the quick run's launcher writes (atomically) once the run has ended: ``{"rc": ...}``."""
    return _quick_run_dir() / "done.json"


def _launch_quick_run(config) -> None:
    """The whole paper at quick scale, exactly as `make quick` runs it (the master notebook through
    papermill, relative paths), into the session's quick cache and ``<run>/out``."""
    from rugbot.runner import NOTEBOOKS_DIR

    d = _quick_run_dir()
    out = d / "out"
    (out / "executed").mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, RUGBOT_CACHE=os.environ[QUICK_CACHE_ENV], RUGBOT_OUT=str(out))
    cmd = [sys.executable, "-m", "papermill", "--log-output", "--no-progress-bar", "-k", "python3",
           "--cwd", str(NOTEBOOKS_DIR), os.path.relpath(NOTEBOOKS_DIR / "00_paper.ipynb"),
           os.path.relpath(out / "executed" / "00_paper.ipynb"), "-p", "profile", "quick"]
    with open(d / "run.log", "wb") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                preexec_fn=_die_with_this_process)
    (d / "pid").write_text(str(proc.pid))
    config._rugbot_quick_run = proc
    done = _quick_run_done()

    def finished():
        rc = proc.wait()
        tmp = done.with_name(done.name + ".tmp")
        tmp.write_text(json.dumps({"rc": rc}))
        os.replace(tmp, done)

    threading.Thread(target=finished, daemon=True, name="quick-run").start()


def _die_with_this_process() -> None:
    """In the run's process before it starts: SIGTERM when the test process that started it dies
    (a worker killed hard), so no run goes on writing into a session's removed folders."""
    import ctypes

    from rugbot.workers import PR_SET_PDEATHSIG
    ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def pytest_sessionfinish(session, exitstatus):
    """The run's process ends with the session (this hook runs in the process that started it,
    whatever stopped the session). Under pytest-xdist the worker that started it may
    finish its tests while the other still waits for the run, so it lets the run finish; alone, or
    interrupted, it stops it."""
    proc = getattr(session.config, "_rugbot_quick_run", None)
    if proc is None or proc.poll() is not None:
        return
    if os.environ.get("PYTEST_XDIST_WORKER") and exitstatus != pytest.ExitCode.INTERRUPTED:
        try:
            proc.wait(QUICK_RUN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pass
    _stop_quick_run(proc)


def _stop_quick_run(proc) -> None:
    """Stop the quick run, kernels and all, if it is still going."""
    if proc.poll() is not None:
        return
    for sig, grace in ((signal.SIGTERM, 15), (signal.SIGKILL, 5)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(grace)
            return
        except subprocess.TimeoutExpired:
            continue


def _log_tail(n: int = 25) -> str:
    try:
        return "\n".join((_quick_run_dir() / "run.log").read_text(errors="replace").splitlines()[-n:])
    except OSError:
        return "(no log)"


def wait_quick_run(section: str | None = None) -> Path:
    """Wait for the session's quick run to finish -- or, given ``section``, to have finished that
    section -- and return its output folder. A run that failed, or whose process is gone without a
    result, fails the test with the log's last lines (``<run>/run.log`` holds the whole log)."""
    d = _quick_run_dir()
    out, done, pid_file = d / "out", _quick_run_done(), d / "pid"
    t0, gone_at = time.monotonic(), None
    while True:
        if done.exists():
            rc = json.loads(done.read_text())["rc"]
            if rc != 0:
                pytest.fail(f"the session's quick paper run failed (exit status {rc}); its log ends:\n{_log_tail()}",
                            pytrace=False)
            return out
        if section is not None and (out / "MANIFEST.json").exists():
            try:
                m = json.loads((out / "MANIFEST.json").read_text())
            except (OSError, ValueError):
                m = {}
            if m.get("notebooks", {}).get(section, {}).get("status") == "ok":
                return out
        waited = time.monotonic() - t0
        if pid_file.exists():
            if not psutil.pid_exists(int(pid_file.read_text())):
                gone_at = gone_at or time.monotonic()
                if time.monotonic() - gone_at > 10:        # its result is written the moment it ends
                    pytest.fail(f"the session's quick paper run ended without a result; its log ends:\n{_log_tail()}",
                                pytrace=False)
        elif waited > 120:
            pytest.fail("the session's quick paper run was never started (tests/conftest.py starts it once the "
                        "tests are collected, in the first pytest-xdist worker)", pytrace=False)
        if waited > QUICK_RUN_TIMEOUT_S:
            pytest.fail(f"the session's quick paper run did not finish within {QUICK_RUN_TIMEOUT_S} s; its log ends:\n"
                        f"{_log_tail()}", pytrace=False)
        time.sleep(1)


def _runs_tests(config) -> bool:
    """False when listing tests, and in the xdist controller (it runs none)."""
    return not (config.option.collectonly or (config.getoption("dist", "no") != "no" and not hasattr(config, "workerinput")))


def _nice_steps() -> int:
    raw = os.environ.get(NICE_ENV, "10")
    if not raw.strip().isdigit() or int(raw) > 19:
        raise pytest.UsageError(f"{NICE_ENV}={raw!r}: expected a whole number of nice steps, 0-19 (0: the tests "
                                f"at the quick run's priority)")
    return int(raw)


def _whole_files_that_read_the_quick_run(config) -> bool:
    """Before collection: whether the session runs whole test files (or folders, as `make test` does)
    and one of them asks for the quick run (``quick_paper`` / ``quick_cache`` in its text). False as
    soon as anything selects within files (a node id, -k, -m, --lf, --deselect): then the tests decide,
    once collected. Every process of a session answers the same, from the same arguments."""
    o = config.option
    if o.keyword or o.markexpr or getattr(o, "lf", False) or getattr(o, "deselect", None):
        return False
    root, here = Path(str(config.invocation_params.dir)), Path(__file__).resolve().parent
    files = []
    for a in config.args or ["."]:
        if "::" in a:
            return False
        p = (root / a).resolve()
        if p.is_file():
            files.append(p)
        elif p.is_dir() and (p == here or p in here.parents or here in p.parents):   # only this folder's tests
            files += sorted((here if p in here.parents else p).rglob("test_*.py"))   # have these fixtures
    for f in files:
        try:
            text = f.read_text(errors="replace")
        except OSError:
            continue
        if any(name in text for name in QUICK_FIXTURES):
            return True
    return False


def _start_quick_run_before_collection(config) -> None:
    """Where the session will read the quick run (:func:`_whole_files_that_read_the_quick_run`),
    start it before collecting (the first worker, or the only process) and lower this process's
    priority now: collecting takes each worker about 10 s, the run's lead on the suite's critical
    path. ``pytest_collection_finish`` stops it if no collected test reads it after all."""
    if _runs_tests(config) and _whole_files_that_read_the_quick_run(config):
        _start_quick_run(config)


def _start_quick_run(config) -> None:
    """Start the quick run (the first worker, or the only process) and lower this process's
    priority below it; once a session, whichever hook asks first."""
    if getattr(config, "_rugbot_lowered", False):
        return
    if os.environ.get("PYTEST_XDIST_WORKER", "gw0") == "gw0":
        _launch_quick_run(config)
    lower_priority(config._rugbot_nice, getattr(config, "_rugbot_quick_run", None))
    config._rugbot_lowered = True


def pytest_collection_finish(session):
    """Once the tests are collected: if any reads the quick run, start it (the first worker, or the
    only process) unless it started before collection, and lower this process's priority below it;
    if none does, stop a run started before collection."""
    config = session.config
    if not _runs_tests(config):
        return
    if not any(set(QUICK_FIXTURES) & set(getattr(i, "fixturenames", ())) for i in session.items):
        proc = getattr(config, "_rugbot_quick_run", None)
        if proc is not None:
            _stop_quick_run(proc)
        return
    _start_quick_run(config)


def pytest_runtest_setup(item):
    if item.get_closest_marker("needs_cc"):
        from rugbot import native
        if not native.available():
            pytest.skip(f"no C kernels here: {native.why_unavailable()}")


def lower_priority(nice: int, spare=None) -> None:
    """This test process, and what it starts, ``nice`` steps below the quick run (``spare``, the
    first worker's ``Popen`` of it, which keeps its priority).

    Where Linux groups processes by session for scheduling (``/proc/sys/kernel/sched_autogroup_enabled``),
    a nice value only ranks a process within its session, and every Jupyter kernel -- each section
    of the quick run -- starts a session of its own; so a worker's nice value alone would not yield
    to them. A pytest-xdist worker therefore starts a session of its own too (``os.setsid``: the
    controller keeps the terminal, and Ctrl-C) and lowers that group (``/proc/self/autogroup``); it
    ends with the worker, so nothing outlives the suite; what its tests start in sessions of their
    own is lowered the same way (:func:`_lower_new_sessions`). Without xdist only the nice value is
    lowered: that process may be the one a terminal's Ctrl-C goes to."""
    if nice <= 0:
        return
    os.nice(nice)
    if not os.environ.get("PYTEST_XDIST_WORKER") or not os.path.exists("/proc/self/autogroup"):
        return
    try:
        os.setsid()
    except OSError:
        return                              # already a session leader: the nice value is enough
    if _lower_group("self", nice, tries=10):    # else not ours to lower: the nice value is enough
        threading.Thread(target=_lower_new_sessions, args=(nice, spare), daemon=True, name="lower-new-sessions").start()


def _lower_group(pid, nice: int, tries: int = 1) -> bool:
    """Set ``pid``'s autogroup to ``nice`` if it is at nice 0; whether it is off 0 now. Linux refuses
    a second write within 100 ms, machine-wide, to a process without CAP_SYS_ADMIN (EAGAIN): then
    it is tried again, ``tries`` times in all."""
    for _ in range(tries):
        try:
            with open(f"/proc/{pid}/autogroup", "r+") as f:
                if f.read().split()[-1] != "0":
                    return True
                f.seek(0)
                f.write(str(nice))
                f.flush()
            return True
        except BlockingIOError:
            time.sleep(0.15)
        except (OSError, IndexError):
            return False                    # gone, or not ours
    return False


def _lower_new_sessions(nice: int, spare=None, every_s: float = 0.5) -> None:
    """Every ``every_s``, lower the group of each process this worker started in a session other than
    its own to the worker's ``nice``, except the quick run (``spare``) and what it starts. Such a
    process (every Jupyter kernel, JupyterLab, Chromium, a test's own ``start_new_session``) is in
    a new autogroup at nice 0, which would take the CPU from the quick run as an equal, whatever its
    nice value. A group already off 0 is left; one whose write was refused is tried on the next pass."""
    me = os.getpid()
    while True:
        time.sleep(every_s)
        skip = spare.pid if spare is not None and spare.returncode is None else None   # reaped: its pid may be reused
        done = {os.getsid(0)}
        try:
            for pid in _descendants(me, skip):
                try:
                    sid = os.getsid(pid)
                except OSError:
                    continue
                if sid not in done:
                    done.add(sid)
                    _lower_group(pid, nice)
        except OSError:
            continue


def _descendants(pid: int, skip: int | None) -> list[int]:
    """``pid``'s descendants (:func:`rugbot.workers.children`, recursively), not entering ``skip``'s tree."""
    from rugbot.workers import children
    out, todo, seen = [], [pid], {pid}
    while todo:
        p = todo.pop()
        try:
            kids = children(p)
        except (OSError, ValueError):
            continue                        # gone
        for k in kids:
            if k != skip and k not in seen:
                seen.add(k)
                out.append(k)
                todo.append(k)
    return out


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
    m = Path(os.environ.get(QUICK_RUN_ENV, "/nonexistent")) / "out" / "MANIFEST.json"
    try:
        m = json.loads(m.read_text())
        t0 = getattr(terminalreporter.config, "_rugbot_t0", None)
        began = (_quick_run_dir() / "pid").stat().st_mtime - t0 if t0 is not None else None
        terminalreporter.write_line(f"the session's quick paper run: {m['total_seconds']} s, {m['cpu_seconds']} CPU-seconds "
                                    f"(its MANIFEST.json)" + (f", started {began:.1f} s after pytest" if began is not None else ""))
    except (OSError, ValueError, KeyError):
        pass                                              # no run this session, or it did not finish
    if not _SECONDS:
        return
    terminalreporter.write_sep("=", "test seconds by worker (setup + call + teardown)")
    for worker in sorted(_SECONDS):
        held = f", holding group {', '.join(sorted(_GROUPS[worker]))}" if _GROUPS[worker] else ""
        terminalreporter.write_line(f"{worker}: {_SECONDS[worker]:.1f} s in {len(_TESTS[worker])} tests{held}")


@pytest.fixture
def killed_tmpdir():
    """A ``TMPDIR`` for a process a test kills on purpose, removed after the test. Killed, it cannot
    remove what it made there itself: its multiprocessing folder (``/tmp/pymp-*``, which its fork
    server removes; ``tests/test_workers.py`` checks that) and torch's ``torchinductor_*``. Short,
    since a Unix socket's path has at most 107 bytes."""
    with tempfile.TemporaryDirectory(prefix="rugbot-killed-", ignore_cleanup_errors=True) as d:
        yield d


@pytest.fixture
def tmp_out(tmp_path, monkeypatch):
    """Isolated output and cache folders, inherited by papermill kernels too."""
    out, cache = tmp_path / "out", tmp_path / "cache"
    monkeypatch.setenv("RUGBOT_OUT", str(out))
    monkeypatch.setenv("RUGBOT_CACHE", str(cache))
    return out


@pytest.fixture(scope="session")
def quick_cache():
    """The cache of the session's quick run (its data and runs), once that run has finished its
    section 04: the data and every run of the grid are stored by then. Shared by both pytest-xdist
    workers; entries are written atomically, so a test reads what is finished and makes what is missing."""
    wait_quick_run("04_model_comparison")
    return Path(os.environ[QUICK_CACHE_ENV])


@pytest.fixture(scope="session")
def quick_paper(quick_cache):
    """The whole paper at quick scale, exactly as `make quick` runs it, once per test session (in
    the background: :func:`wait_quick_run`). Returns the output folder; section tests read from it."""
    return wait_quick_run()


@pytest.fixture(scope="session")
def problem():
    """A small separable toy problem: (train windows, labels, test windows, labels), W = 11."""
    from rugbot import toy
    from rugbot.windows import from_frame_table
    df = toy.frame_table(n_sim=10, n_real=(2, 1, 3), frames=200, noise=0.6, seed=3)
    w, y = from_frame_table(df, 11), df["label"].to_numpy()
    tr, te = (df["split"] == "train").to_numpy(), (df["split"] == "test").to_numpy()
    return w.subset(tr), y[tr], w.subset(te), y[te]


QUICK_CACHE_GROUP = "quick-cache"  # the browser's tests (JupyterLab on the quick run's cache): one worker's, after its section 04
LAB_FIXTURE = "lab"                 # tests/test_browser.py's JupyterLab, a module fixture: its tests form the group


def pytest_collection_modifyitems(config, items):
    """With pytest-xdist (``make test`` runs ``-n 2 --dist loadgroup --no-loadscope-reorder``):

    * the tests that do not read the session's quick run come first, shared by both workers while
      that run goes on in the background;
    * those that read only its cache wait for the run's section 04. The browser's (JupyterLab
      on that cache) form one group, so its module fixtures (one JupyterLab, one Chromium) start
      once; the others (the quick clips, the tracker-noise test) follow it one by one, so the
      worker without the group takes most of them. At the latest once the quick run has finished,
      the group goes to the next worker that asks for work (``pytest_xdist_make_scheduler``);
    * those that read the run's outputs come last; they wait for the whole run.

    Without xdist the marks do nothing and the order is the one below."""
    first, group, cache_only, last = [], [], [], []
    for item in items:
        names = set(getattr(item, "fixturenames", ()))
        if "quick_paper" in names:
            last.append(item)
        elif "quick_cache" in names and LAB_FIXTURE in names:
            item.add_marker(pytest.mark.xdist_group(QUICK_CACHE_GROUP))
            item.user_properties.append(("xdist_group", QUICK_CACHE_GROUP))    # the report names it (the summary above)
            group.append(item)
        elif "quick_cache" in names:
            cache_only.append(item)
        else:
            first.append(item)
    items[:] = first + group + cache_only + last


@pytest.hookimpl(tryfirst=True, optionalhook=True)    # before pytest-xdist's own; a hook only where xdist is loaded
def pytest_xdist_make_scheduler(config, log):
    """``--dist loadgroup`` (``make test``), with one change: once the session's quick run has
    finished, the browser's group (``QUICK_CACHE_GROUP``) is the next unit any worker is given,
    ahead of the tests still queued, so it is not the suite's tail (docs/performance.md). It can
    only bring the group forward: reached in collection order first, it starts beside the run.
    Every other unit keeps the collection order."""
    if config.getvalue("dist") != "loadgroup":
        return None
    from xdist.scheduler import LoadGroupScheduling

    class QuickRunAware(LoadGroupScheduling):
        def _assign_work_unit(self, node) -> None:
            if QUICK_CACHE_GROUP in self.workqueue and _quick_run_done().exists():   # the controller made the folder
                self.workqueue.move_to_end(QUICK_CACHE_GROUP, last=False)
            super()._assign_work_unit(node)

    return QuickRunAware(config, log)

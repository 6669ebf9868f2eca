"""The suite's own priority (tests/conftest.py): under pytest-xdist every test process yields to
the session's quick run, and so does what a test starts in a session of its own (a Jupyter kernel,
JupyterLab, Chromium), which Linux would otherwise schedule as a new group at nice 0, an equal of
the run; the run and what it starts keep their priority."""
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _autogroup_nice(pid) -> str:
    return Path(f"/proc/{pid}/autogroup").read_text().split()[-1]


def test_a_session_a_test_starts_yields_as_the_worker_does_and_the_quick_run_does_not(request):
    nice = getattr(request.config, "_rugbot_nice", 0)
    if not os.environ.get("PYTEST_XDIST_WORKER") or not nice or not os.path.exists("/proc/self/autogroup"):
        pytest.skip("only a pytest-xdist worker with RUGBOT_TEST_NICE > 0, on a Linux with autogroups, lowers them")
    if not getattr(request.config, "_rugbot_lowered", False):
        pytest.skip("no test of this session reads the quick run, so nothing yields to it")
    if _autogroup_nice("self") != str(nice):
        pytest.skip("this worker's own group could not be lowered here (not ours to write)")
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], start_new_session=True)
    try:
        deadline = time.monotonic() + 10
        while _autogroup_nice(p.pid) != str(nice) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _autogroup_nice(p.pid) == str(nice), "a test's new session still competes with the quick run"
    finally:
        p.kill()
        p.wait()
    from conftest import _descendants, _quick_run_dir
    pid_file = _quick_run_dir() / "pid"
    if not pid_file.exists() or (pid_file.parent / "done.json").exists():
        return
    run = int(pid_file.read_text())
    lowered = []
    for pid in [run, *_descendants(run, None)]:                # the run's papermill, its kernels and their pools
        try:
            if _autogroup_nice(pid) != "0":
                lowered.append(pid)
        except OSError:
            pass                                                # ended in between
    assert not lowered or (pid_file.parent / "done.json").exists(), f"the quick run's processes {lowered} were lowered with the tests"

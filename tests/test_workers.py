"""Pool workers die with their parent: a SIGKILLed (or SIGTERMed) parent leaves no process behind."""
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

CHILD = textwrap.dedent("""
    import os, sys, time
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context
    from rugbot import runs, toy, workers

    def pid_then_sleep(_):
        time.sleep(0.2)
        return os.getpid()

    def forever(_):
        time.sleep(600)

    if __name__ == "__main__":
        kind = sys.argv[1]
        if kind == "runs":            # the training pool's own initializer, as run_many builds it
            init, args = runs._init_worker, (toy.frame_table(n_sim=1, n_real=(1, 1, 1), frames=30, seed=0), os.getpid())
        else:                         # the surrogate-clip pool's
            init, args = workers.die_with_parent, (os.getpid(),)
        ex = ProcessPoolExecutor(2, mp_context=get_context("spawn"), initializer=init, initargs=args)
        pids = set(ex.map(pid_then_sleep, range(8)))
        for _ in range(2):
            ex.submit(forever, 0)
        print(" ".join(map(str, sorted(pids))), flush=True)
        time.sleep(600)
""")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:                                   # a zombie is dead for our purpose
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return True


@pytest.mark.parametrize("kind", ["runs", "clips"])
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killing_the_parent_ends_its_workers(tmp_path, kind, sig):
    script = tmp_path / "parent.py"
    script.write_text(CHILD)
    parent = subprocess.Popen([sys.executable, str(script), kind], stdout=subprocess.PIPE, text=True,
                              cwd=tmp_path, env={**os.environ, "PYTHONPATH": os.getcwd()})
    try:
        line = parent.stdout.readline()
        pids = [int(p) for p in line.split()]
        assert pids and all(_alive(p) for p in pids), line
        parent.send_signal(sig)
        parent.wait(timeout=30)
        deadline = time.time() + 15
        while time.time() < deadline and any(_alive(p) for p in pids):
            time.sleep(0.2)
        assert not any(_alive(p) for p in pids), f"workers {pids} outlived their parent ({sig.name})"
    finally:
        parent.kill()

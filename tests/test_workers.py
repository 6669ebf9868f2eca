"""Pool workers die with their parent: a SIGKILLed (or SIGTERMed) parent leaves no process behind,
nor its multiprocessing folder, and they run in the environment their creator had when it built the pool."""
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
    from rugbot import workers

    def pid_then_sleep(_):
        time.sleep(0.2)
        return os.getpid()

    def forever(_):
        time.sleep(600)

    def descendants(pid):
        return [d for c in workers.children(pid) for d in (c, *descendants(c))]

    if __name__ == "__main__":
        kind = sys.argv[1]
        if kind == "runs":            # the training pool, as run_many builds it
            from rugbot import runs, toy
            opts = workers.pool_options(runs._init_worker, toy.frame_table(n_sim=1, n_real=(1, 1, 1), frames=30, seed=0))
        else:                         # the surrogate-clip pool's, as rugbot.sim and rugbot.recordings build it
            opts = workers.pool_options(kind="clips")
        ex = ProcessPoolExecutor(2, **opts)
        pids = set(ex.map(pid_then_sleep, range(8)))
        for _ in range(2):
            ex.submit(forever, 0)
        print(" ".join(map(str, sorted(pids))), flush=True)
        print(" ".join(map(str, sorted(set(descendants(os.getpid())) - pids))), flush=True)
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
def test_killing_the_parent_ends_its_workers(tmp_path, kind, sig, killed_tmpdir):
    script = tmp_path / "parent.py"
    script.write_text(CHILD)
    parent = subprocess.Popen([sys.executable, str(script), kind], stdout=subprocess.PIPE, text=True, cwd=tmp_path,
                              env={**os.environ, "PYTHONPATH": os.getcwd(), "TMPDIR": killed_tmpdir})
    try:
        line = parent.stdout.readline()
        pids = [int(p) for p in line.split()]
        assert len(pids) == 2 and all(_alive(p) for p in pids), line
        others = [int(p) for p in parent.stdout.readline().split()]   # the fork server, the resource tracker
        parent.send_signal(sig)
        parent.wait(timeout=30)
        deadline = time.time() + 15
        while time.time() < deadline and any(_alive(p) for p in pids + others):
            time.sleep(0.2)
        assert not any(_alive(p) for p in pids), f"workers {pids} outlived their parent ({sig.name})"
        assert not any(_alive(p) for p in others), f"helper processes {others} outlived their parent ({sig.name})"
        left = [d for d in os.listdir(killed_tmpdir) if d.startswith("pymp-")]
        assert left == [], f"the killed parent's multiprocessing folder (its fork server's socket) was left: {left}"
    finally:
        parent.kill()
        parent.wait()


def _env(name: str) -> str | None:
    return os.environ.get(name)


def test_workers_run_in_the_environment_their_creator_has_when_it_builds_the_pool(monkeypatch):
    """The fork server keeps the environment of the first pool's time; each pool's workers take
    their creator's as it is now (the cache folder, the progress log of the run that is going on)."""
    from concurrent.futures import ProcessPoolExecutor

    from rugbot.workers import pool_options

    got = []
    for value in ("first", "second"):
        monkeypatch.setenv("RUGBOT_TEST_POOL_ENV", value)
        with ProcessPoolExecutor(2, **pool_options()) as ex:
            got.append(set(ex.map(_env, ["RUGBOT_TEST_POOL_ENV"] * 4)))
    assert got == [{"first"}, {"second"}]


KINDS = textwrap.dedent("""
    import json, os, sys
    from concurrent.futures import ProcessPoolExecutor
    from rugbot import workers

    def probe(_):                 # the worker's server, and whether it preloaded scikit-learn's trees
        return os.getppid(), "sklearn.ensemble" in sys.modules

    def pool(kind):
        return ProcessPoolExecutor(2, **workers.pool_options(kind=kind))

    def seen(ex):
        return sorted(set(ex.map(probe, range(4))))

    if __name__ == "__main__":
        out = {}
        with pool("clips") as ex:
            out["clips"] = seen(ex)
        with pool("scikit-learn") as ex:           # needs more: the idle server is replaced
            out["sklearn"] = seen(ex)
        with pool("clips") as ex:                  # covered: the same server
            out["clips_again"] = seen(ex)
        live = pool("clips")
        out["live"] = seen(live)
        with pool("training") as ex:               # needs more, beside a live pool: the server stays
            out["training_beside_live"] = seen(ex)
        out["live_after"] = seen(live)             # and the live pool still works
        live.shutdown()
        try:
            workers.pool_options(kind="gpu")
        except ValueError as e:
            out["bad_kind"] = str(e)
        print(json.dumps(out), flush=True)
""")


def test_a_pools_server_preloads_its_kind_and_is_replaced_only_when_idle(tmp_path):
    """A pool's fork server imports what its kind of work needs (rugbot.workers.PRELOAD); a pool that
    needs more replaces an idle server, never one whose workers are still alive."""
    import json

    from rugbot.workers import PRELOAD
    for kind, mods in PRELOAD.items():             # a server started for training serves every kind
        assert set(mods) <= set(PRELOAD["training"]), kind
    script = tmp_path / "kinds.py"
    script.write_text(KINDS)
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, timeout=300,
                       env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert r.returncode == 0, r.stderr[-2000:]
    out = {k: v if k == "bad_kind" else [tuple(x) for x in v] for k, v in json.loads(r.stdout).items()}
    (clips_server, clips_trees), = out["clips"]
    (sk_server, sk_trees), = out["sklearn"]
    assert not clips_trees and sk_trees and sk_server != clips_server
    assert out["clips_again"] == out["live"] == out["training_beside_live"] == out["live_after"] == [(sk_server, True)]
    assert "pool kind 'gpu': expected one of training, scikit-learn, clips" in out["bad_kind"]

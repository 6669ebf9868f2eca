"""Starting the package's worker pools: ``rugbot.workers.pool_options`` (workers forked from a
server that imported torch once) against spawned workers (each imports torch itself), as every
pool started before.

    .venv/bin/python benchmarks/pool_start.py [--pools 6] [--workers 2]

A paper section starts several pools in one kernel (notebook 10 starts one per sensitivity
variant and stage). Each setting here builds ``--pools`` pools one after another, each of
``--workers`` workers with the training pool's own initializer (``rugbot.runs._init_worker`` on a
toy frame table) and one trivial task a worker, and counts the wall and the CPU it took: the
workers' own CPU seconds (what each had used by its last task) and, for the fork server, the
server's (read from ``/proc`` once the pools are done).

Then, as a section runs, a one-cell notebook that builds one pool of each kind is executed
through papermill, and the seconds from the end of its cell to papermill's return are timed: the
kernel's shutdown. ipykernel signals the children in its process group when asked to shut down
and waits for them to go; the resource tracker and a fork server left running are signalled but
never reaped, so the kernel waits until its manager kills it. ``rugbot.workers`` stops and reaps
them first.

The last line is ``RESULT pool_start <forkserver seconds a pool> s vs_spawn=<speed-up>x ...
shutdown_s=<after the cell, rugbot.workers> spawn_shutdown_s=<after the cell, spawn>``.
"""
import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _task(_):
    time.sleep(0.05)                              # so each worker gets one
    return os.getpid(), time.process_time()


def _spawn_init(frame_table, parent_pid):
    from rugbot import runs, workers
    workers.die_with_parent(parent_pid)
    runs._init_worker(frame_table)


def _cpu_of(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children() -> set[int]:
    out = set()
    for tid in os.listdir("/proc/self/task"):
        with open(f"/proc/self/task/{tid}/children") as f:
            out |= {int(c) for c in f.read().split()}
    return out


def setting(name: str, pools: int, workers: int, frame_table) -> tuple[float, float]:
    from rugbot.runs import _init_worker
    from rugbot.workers import pool_options
    before = _children()
    t0, cpu = time.perf_counter(), 0.0
    for _ in range(pools):
        if name == "spawn":
            opts = {"mp_context": get_context("spawn"), "initializer": _spawn_init, "initargs": (frame_table, os.getpid())}
        else:
            opts = pool_options(_init_worker, frame_table)
        with ProcessPoolExecutor(workers, **opts) as ex:
            last = {}
            for pid, t in ex.map(_task, range(workers)):
                last[pid] = max(t, last.get(pid, 0.0))
        cpu += sum(last.values())
    wall = time.perf_counter() - t0
    for pid in _children() - before:              # the fork server (started by the first pool)
        try:
            cpu += _cpu_of(pid)
        except OSError:
            pass
    return wall, cpu


def kernel_shutdown(name: str, folder: Path) -> float:
    """Seconds from the end of a one-cell notebook's cell (one pool of ``name``) to papermill's return."""
    import nbformat
    import papermill as pm
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "poolmod.py").write_text("import os\n\ndef pid(_):\n    return os.getpid()\n")
    opts = ("from multiprocessing import get_context\nopts = {'mp_context': get_context('spawn')}\n" if name == "spawn"
            else "from rugbot.workers import pool_options\nopts = pool_options()\n")
    code = ("import time\nfrom concurrent.futures import ProcessPoolExecutor\nfrom poolmod import pid\n" + opts +
            "with ProcessPoolExecutor(2, **opts) as ex:\n    print(sorted(set(ex.map(pid, range(4)))))\n"
            "open('cell_done', 'w').write(repr(time.time()))\n")
    nb = nbformat.v4.new_notebook()
    nb.cells = [nbformat.v4.new_code_cell(code)]
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    nbformat.write(nb, folder / f"{name}.ipynb")
    pm.execute_notebook(str(folder / f"{name}.ipynb"), str(folder / f"{name}.out.ipynb"), kernel_name="python3",
                        cwd=str(folder), progress_bar=False)
    return time.time() - float((folder / "cell_done").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pools", type=int, default=6)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args()
    from rugbot import toy
    ft = toy.frame_table(n_sim=2, n_real=(1, 1, 1), frames=60, seed=0)
    res = {}
    for name in ("spawn", "forkserver"):
        res[name] = setting(name, a.pools, a.workers, ft)
        print(f"{name:10s} {a.pools} pools of {a.workers}: {res[name][0]:.2f} s wall, {res[name][1]:.2f} CPU-s", flush=True)
    import tempfile
    with tempfile.TemporaryDirectory(prefix="rugbot-pool-start-") as d:
        shut = {name: kernel_shutdown(name, Path(d) / name) for name in ("spawn", "forkserver")}
    for name, t in shut.items():
        print(f"{name:10s} a kernel's shutdown after its pool: {t:.2f} s", flush=True)
    (ws, cs), (wf, cf) = res["spawn"], res["forkserver"]
    print(f"RESULT pool_start {wf / a.pools:.2f} s vs_spawn={ws / wf:.1f}x spawn_s={ws / a.pools:.2f} "
          f"cpu_s={cf / a.pools:.2f} spawn_cpu_s={cs / a.pools:.2f} shutdown_s={shut['forkserver']:.2f} "
          f"spawn_shutdown_s={shut['spawn']:.2f} pools={a.pools} workers={a.workers} cores={os.cpu_count()}")


if __name__ == "__main__":
    main()

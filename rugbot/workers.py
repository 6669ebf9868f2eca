"""The package's worker pools: started cheaply, run in their creator's environment, and die with it.

Every pool of this package (the sim episodes, the surrogate clips, the training runs, the
grouped folds, the closed-loop episodes) is built from :func:`pool_options`:

* **forkserver, torch imported once.** Workers are forked from a server process that has
  imported what its pools' workers need (:data:`PRELOAD`, by the kind of work: torch, pandas,
  scikit-learn and the training code for training) and nothing else: no OpenGL, MuJoCo or kernel
  state, so each worker starts as clean as a spawned interpreter, without paying for a fresh
  ``import torch`` (``benchmarks/pool_start.py`` measures the difference). The server is started
  once per process, by its first pool, and keeps the modules of that moment: after editing
  ``rugbot/``, restart the kernel, as for the kernel's own imports. A pool whose kind needs more
  than the running server preloaded replaces it, once no worker of the old one is alive
  (:func:`context`); beside a live pool it uses the server as it is, and its workers import the
  rest themselves.
* **the creator's environment.** The server keeps the environment it was started with; each
  worker takes the creator's ``os.environ`` as it is when the pool is built (the cache, the
  output folder, the progress log, ``MUJOCO_GL``) before anything else runs.
* **dies with its creator.** If the process that built the pool is killed -- a kernel
  interrupted hard, a papermill run stopped with SIGKILL -- the workers must not go on
  computing and writing runs for nobody. A daemon thread checks once a second that the creator
  is still alive (by pid and start time) and ends the worker otherwise; on Linux
  ``prctl(PR_SET_PDEATHSIG, SIGTERM)`` also ends it the moment its own parent (the server) exits.
  Once a killed creator's workers are gone, its server exits and removes the creator's
  multiprocessing folder (``/tmp/pymp-*``, its socket's), which the creator could not (:func:`_tidy_when_orphaned`).
"""
from __future__ import annotations

import atexit
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time

PR_SET_PDEATHSIG = 1
#: what the fork server imports before it forks any worker: what the workers need first. The networks'
#: modules (``rugbot.runs`` imports them only when it builds one); ``torch._dynamo``, which torch's
#: optimizers import when the first one is built (~0.8 s of CPU a worker); scikit-learn's LogReg and
#: boosted trees and scipy's splines (the surrogate's motion): ~1.2 s once in the server, against
#: ~2 s in each worker that fits a LogReg, scores folds or renders a clip (one-off readings on the
#: AVX-512 AMD host; docs/performance.md, "Fewer imports in the quick run")
#: By kind of pool (``pool_options(kind=...)``), from a trace of which packages each pool's workers
#: import (docs/performance.md): the clips and renders never import torch or scikit-learn, the
#: grouped folds and LogReg heads never torch. ``training`` holds every other kind's modules.
_SKLEARN = ("sklearn.linear_model", "sklearn.pipeline", "sklearn.preprocessing", "sklearn.ensemble",
            "sklearn.model_selection")
#: Every kind starts with this module, which makes the server tidy up after a killed creator.
PRELOAD = {kind: ("rugbot.workers", *modules) for kind, modules in {
    "training": ("rugbot.runs", "rugbot.train", "rugbot.models.conv1d", "rugbot.models.lstm",
                 "rugbot.models.transformer", "torch._dynamo", *_SKLEARN, "scipy.interpolate", "pandas"),
    "scikit-learn": (*_SKLEARN, "scipy.interpolate", "pandas"),    # rugbot.grouped_cv's folds, the LogReg heads
    "clips": ("scipy.interpolate", "pandas"),                      # rendering, tracking, the sim's episodes
}.items()}


_STOP_AT_EXIT = []


def context(kind: str = "training"):
    """The start method of every pool: ``forkserver``, its server importing ``PRELOAD[kind]``.

    The server is one per process. If one runs and lacks some of ``kind``'s modules, it is
    stopped and the next pool starts one with both sets, unless a worker of it is still alive (a
    pool not shut down): then the server stays, and the new pool's workers import the rest."""
    if kind not in PRELOAD:
        raise ValueError(f"pool kind {kind!r}: expected one of {', '.join(PRELOAD)}")
    from multiprocessing import forkserver

    ctx = multiprocessing.get_context("forkserver")
    fs, want = forkserver._forkserver, list(PRELOAD[kind])
    if getattr(fs, "_forkserver_pid", None) is None:
        ctx.set_forkserver_preload(want)        # read when the server starts (this pool's first worker)
    else:
        have = list(getattr(fs, "_preload_modules", None) or ())
        if not set(want) <= set(have) and not _has_live_children(fs._forkserver_pid):
            stop_server()
            ctx.set_forkserver_preload(have + [m for m in want if m not in have])
    if not _STOP_AT_EXIT:
        _STOP_AT_EXIT.append(atexit.register(stop_helpers))
        _before_kernel_shutdown(stop_helpers)
    return ctx


def stop_helpers() -> None:
    """Stop and reap the helper processes this process's pools started: the fork server and
    multiprocessing's resource tracker. Run at exit, and in a Jupyter kernel when it is asked to
    shut down (before ipykernel signals its children).

    The server reaps the workers it forked once their pools are shut down; reaping the server
    passes their CPU seconds to this process's children, where a paper run's ``cpu_seconds`` (the
    MANIFEST, each section's "cores busy") counts them. Left alone, a kernel's helpers are
    signalled by ipykernel at shutdown and never reaped, so the kernel waits out its children
    until its manager kills it (about 2.6 s a section), its exit handlers never run, and the
    workers' seconds are lost."""
    stop_server()
    try:
        from multiprocessing import resource_tracker
        rt = resource_tracker._resource_tracker
        if getattr(rt, "_fd", None) is not None:
            rt._stop()
    except (AttributeError, OSError, ChildProcessError):
        pass


def _before_kernel_shutdown(fn) -> None:
    """Call ``fn`` first when the Jupyter kernel this runs in (if any) handles a shutdown request."""
    mod = sys.modules.get("ipykernel.kernelbase")
    if mod is None:
        return
    try:
        from IPython import get_ipython
        kernel = getattr(get_ipython(), "kernel", None)
    except ImportError:
        return
    original = getattr(kernel, "_at_shutdown", None)
    if original is None or getattr(original, "rugbot_hook", False):
        return

    async def at_shutdown():
        fn()
        await original()

    at_shutdown.rugbot_hook = True
    kernel._at_shutdown = at_shutdown


def stop_server(timeout_s: float = 10.0) -> None:
    """Stop this process's fork server, if it has one, and reap it (see :func:`stop_helpers`)."""
    from multiprocessing import forkserver

    fs = forkserver._forkserver
    pid, alive = getattr(fs, "_forkserver_pid", None), getattr(fs, "_forkserver_alive_fd", None)
    if pid is None or alive is None:
        return
    os.close(alive)                              # the server's signal to stop once no worker holds it
    fs._forkserver_alive_fd = None
    try:        # and at once: it forks nothing more, and its finished workers are reaped (their pools joined
        os.kill(pid, signal.SIGTERM)             # them); its interpreter's exit with torch loaded costs ~0.8 s
    except ProcessLookupError:
        pass
    deadline = time.monotonic() + timeout_s
    try:
        while not os.waitpid(pid, os.WNOHANG)[0] and time.monotonic() < deadline:
            time.sleep(0.02)
    except ChildProcessError:
        pass
    _unlink_socket(getattr(fs, "_forkserver_address", None))
    fs._forkserver_pid = fs._forkserver_address = None


def _unlink_socket(addr) -> bool:
    """Remove the fork server's socket file at ``addr`` (not one in the abstract namespace); whether
    ``addr`` names a file."""
    if not isinstance(addr, str) or addr.startswith("\0"):
        return False
    try:
        os.unlink(addr)
    except OSError:
        pass                                     # gone already
    return True


def children(pid: int | str) -> list[int]:
    """Process ``pid``'s children, of every thread (``/proc/<pid>/task/*/children``); OSError when
    /proc cannot say (the process is gone)."""
    kids = []
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/children") as f:
            kids += [int(k) for k in f.read().split()]
    return kids


def _has_live_children(pid: int) -> bool:
    """Whether process ``pid`` (the fork server) has a child that is not a zombie: a worker of a pool
    not yet shut down. True where /proc cannot say, so nothing live is ever cut off."""
    try:
        return any(_stat(c)[0] != "Z" for c in children(pid))
    except (OSError, IndexError, ValueError):
        return True


def pool_options(initializer=None, *args, kind: str = "training") -> dict:
    """Keyword arguments for ``ProcessPoolExecutor`` (``mp_context``, ``initializer``, ``initargs``):
    the workers of :func:`context` for ``kind`` of work (a key of :data:`PRELOAD`), in this
    process's environment, ending with this process, then ``initializer(*args)`` if given. For a
    ``multiprocessing.Pool``, ``o["mp_context"].Pool(n, initializer=o["initializer"],
    initargs=o["initargs"])`` with ``o`` these options (the context of ``kind``)."""
    return {"mp_context": context(kind), "initializer": _start,
            "initargs": (os.getpid(), _start_time(os.getpid()), dict(os.environ), initializer, args)}


def _start(creator: int, started: str | None, env: dict, initializer, args) -> None:
    os.environ.clear()
    os.environ.update(env)                       # the creator's, not the server's
    die_with_parent(creator, started)
    if initializer is not None:
        initializer(*args)


def _stat(pid: int | str) -> list[str]:
    """The fields of ``/proc/<pid>/stat`` after the command name (so ``[0]`` is the state, field 3,
    and ``[19]`` the start time, field 22); OSError when the process is gone."""
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()


def _start_time(pid: int) -> str | None:
    """A process's start time (``/proc/<pid>/stat`` field 22), so a reused pid is not taken for it."""
    try:
        return _stat(pid)[19]
    except (OSError, IndexError):
        return None


def _parent_gone(parent_pid: int, started: str | None = None) -> bool:
    try:
        os.kill(parent_pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    try:                                         # a zombie, or another process under a reused pid
        fields = _stat(parent_pid)
        return fields[0] == "Z" or (started is not None and fields[19] != started)
    except (OSError, IndexError):
        return False


def _watch(parent_pid: int, started: str | None, interval_s: float) -> None:
    ev = threading.Event()
    while not ev.wait(interval_s):
        if _parent_gone(parent_pid, started):
            os._exit(1)                          # nothing to flush: results go to the dead parent


def die_with_parent(parent_pid: int, started: str | None = None, interval_s: float = 1.0) -> None:
    """Make this (worker) process end when ``parent_pid`` -- the pool's creator, started at
    ``started`` (:func:`_start_time`) -- is gone."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):
            pass                                 # the watchdog below still ends the worker
    if _parent_gone(parent_pid, started):
        os._exit(1)
    threading.Thread(target=_watch, args=(parent_pid, started, interval_s), daemon=True, name="parent-watchdog").start()


_REPARENT_WAIT_S = 2.0


def _tidy_when_orphaned() -> None:
    """In a fork server (this module is the first of every kind's :data:`PRELOAD`): at the server's
    exit, if its creator is gone, remove the creator's multiprocessing folder, which holds the
    server's socket. The server exits once its creator and their workers have all closed a pipe to
    it. A creator that exits normally removes the folder itself (multiprocessing's finaliser); one
    killed -- a kernel interrupted hard, a paper run stopped with SIGKILL -- cannot. A creator still
    alive (:func:`stop_server` closed the pipe; its SIGTERM follows at once) keeps its folder: its
    next server's socket goes there."""
    from multiprocessing import forkserver

    me, creator = os.getpid(), os.getppid()

    def tidy():
        if os.getpid() != me:                    # a process forked from the server, not the server
            return
        deadline = time.monotonic() + _REPARENT_WAIT_S   # the pipe closes as the creator exits, a moment
        while os.getppid() == creator:                    # before the server is re-parented
            if time.monotonic() > deadline:
                return
            time.sleep(0.01)
        addr = getattr(forkserver._forkserver, "_forkserver_address", None)
        folder = os.path.dirname(addr) if isinstance(addr, str) else ""
        if os.path.basename(folder).startswith("pymp-") and _unlink_socket(addr):
            try:
                os.rmdir(folder)
            except OSError:
                pass                             # gone already, or holding more than the socket: left as it is

    atexit.register(tidy)


def _in_fork_server() -> bool:
    """Whether a fork server's preload is importing this module (``forkserver.main`` is on the stack)."""
    fs = sys.modules.get("multiprocessing.forkserver")
    f = sys._getframe(1) if fs is not None else None
    while f is not None:
        if f.f_code is fs.main.__code__:
            return True
        f = f.f_back
    return False


if _in_fork_server():
    _tidy_when_orphaned()

"""Worker processes that die with their parent.

The pools of this package (the sim episodes, the surrogate clips, the training runs) start
``spawn`` workers. If the process that started them is killed -- a kernel interrupted hard, a
papermill run stopped with SIGKILL -- the workers must not go on computing and writing runs
for nobody. :func:`die_with_parent` is called in every pool initializer:

* on Linux, ``prctl(PR_SET_PDEATHSIG, SIGTERM)`` asks the kernel to send the worker SIGTERM the
  moment its parent thread exits;
* everywhere, a daemon thread checks once a second that the parent is still the process that
  started the pool, and ends the worker otherwise (covers other systems and the race in which
  the parent dies before the ``prctl`` call).
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading

PR_SET_PDEATHSIG = 1


def _parent_gone(parent_pid: int) -> bool:
    return os.getppid() != parent_pid


def _watch(parent_pid: int, interval_s: float) -> None:
    ev = threading.Event()
    while not ev.wait(interval_s):
        if _parent_gone(parent_pid):
            os._exit(1)                          # nothing to flush: results go to the dead parent


def die_with_parent(parent_pid: int, interval_s: float = 1.0) -> None:
    """Make this (worker) process end when ``parent_pid`` -- the pool's creator -- dies."""
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):
            pass                                 # the watchdog below still ends the worker
    if _parent_gone(parent_pid):
        os._exit(1)
    threading.Thread(target=_watch, args=(parent_pid, interval_s), daemon=True, name="parent-watchdog").start()

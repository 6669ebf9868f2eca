"""Progress a person can see.

In a terminal long work shows ``tqdm`` bars; in a notebook it writes plain lines instead (a
text bar saved in a notebook keeps its first frame, "0%", over the finished one). During a
paper run the runner also sets ``RUGBOT_PROGRESS_LOG`` to a file: every section kernel and
every pool worker inherits it, and each line is appended to that file too, which the runner
echoes to the terminal as it grows.

* :func:`note` -- one line: printed, and appended to the progress log when there is one (a
  pool worker of a paper run only appends: the runner's echo is its one copy).
* :func:`bar` -- a ``tqdm`` bar, or in a paper run a :class:`LineBar` that notes its postfix
  updates (one per epoch), a line at least every ``every_s`` seconds, and its end.
* :class:`Tail` -- the runner's echo of the progress log.
"""
from __future__ import annotations

import os
import threading
import time
from pathlib import Path

PROGRESS_ENV = "RUGBOT_PROGRESS_LOG"


def headless() -> bool:
    """True inside a paper run (the runner named a progress log)."""
    return bool(os.environ.get(PROGRESS_ENV))


def in_kernel() -> bool:
    """True inside a Jupyter kernel (a notebook, interactive or run by papermill)."""
    import sys
    if "ipykernel" not in sys.modules:
        return False
    try:
        from IPython import get_ipython
        return getattr(get_ipython(), "kernel", None) is not None
    except ImportError:
        return False


def note(line: str) -> None:
    """Print one progress line; in a paper run also append it to the progress log.

    In a paper run a process outside the section's kernel (a pool worker) writes to the log
    only. Its stdout is the kernel's captured descriptor, which ipykernel forwards to the section
    notebook *and* echoes to the kernel's own parent, so a print there would reach the master's
    notebook and the terminal twice more, untimestamped, beside the runner's echo of the log."""
    path = os.environ.get(PROGRESS_ENV)
    if not path or in_kernel():
        print(line, flush=True)
    if path:
        try:
            with open(path, "a") as f:         # one short write per line: appends do not interleave
                f.write(line.rstrip("\n") + "\n")
        except OSError:                        # the log is a convenience; never fail the work for it
            pass


def _fmt_s(s: float) -> str:
    s = max(0.0, s)
    return f"{s:.0f} s" if s < 120 else f"{s / 60:.0f} min"


class LineBar:
    """The part of ``tqdm``'s surface the package uses, writing lines instead of a bar."""

    def __init__(self, iterable=None, total=None, desc: str = "", unit: str = "it", every_s: float = 60.0,
                 quiet_below_s: float = 2.0, **_):
        self.iterable, self.desc, self.unit, self.every_s = iterable, desc or "progress", unit, every_s
        self.quiet_below_s = quiet_below_s
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.n, self.postfix = total, 0, ""
        self.t0 = self.last = time.perf_counter()
        self.closed = False
        self._noted_n = None                   # n at the last line written (the end line is not repeated)

    def __iter__(self):
        for x in self.iterable:
            yield x
            self.update(1)
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _where(self) -> str:
        el = time.perf_counter() - self.t0
        if self.total:
            left = el / self.n * (self.total - self.n) if self.n else float("nan")
            eta = f", ~{_fmt_s(left)} left" if self.n and self.n < self.total else ""
            return f"{self.n}/{self.total} {self.unit} ({100 * self.n / self.total:.0f}%), {_fmt_s(el)}{eta}"
        return f"{self.n} {self.unit}, {_fmt_s(el)}"

    def update(self, k: int = 1) -> None:
        self.n += k
        now = time.perf_counter()
        if now - self.last >= self.every_s and (not self.total or self.n < self.total):
            self.last = now
            self._noted_n = self.n
            note(f"{self.desc}: {self._where()}{self.postfix}")

    def set_postfix(self, ordered_dict=None, **kw) -> None:
        kw = {**(ordered_dict or {}), **kw}
        self.postfix = "  " + " ".join(f"{k}={v}" for k, v in kw.items()) if kw else ""
        self.last = time.perf_counter()
        self._noted_n = self.n
        note(f"{self.desc}: {self._where()}{self.postfix}")

    def set_postfix_str(self, s: str = "", **_) -> None:
        self.postfix = f"  {s}" if s else ""

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            if self._noted_n == self.n:          # the last line already said where it ended
                return
            if time.perf_counter() - self.t0 >= self.quiet_below_s or self.postfix:   # cache reads stay silent
                note(f"{self.desc}: done, {self._where()}{self.postfix}")


def bar(iterable=None, *, disable: bool = False, **kw):
    """A progress bar: ``tqdm`` in a terminal; in a notebook or a paper run a :class:`LineBar`
    (a text bar saved in a notebook keeps its first frame, "0%", over the finished one); none
    when disabled."""
    from tqdm.auto import tqdm

    if disable:
        return tqdm(iterable, disable=True, **kw)
    if headless() or in_kernel():
        return LineBar(iterable, **kw)
    return tqdm(iterable, **{k: v for k, v in kw.items() if k not in ("every_s", "quiet_below_s")})


class Tail(threading.Thread):
    """Follow a progress log and hand every new complete line to ``emit`` (until :meth:`stop`)."""

    def __init__(self, path: str | Path, emit, interval_s: float = 1.0):
        super().__init__(daemon=True)
        self.path, self.emit, self.interval_s = Path(path), emit, interval_s
        self._halt = threading.Event()
        self._pos = 0
        self._buf = ""

    def _drain(self) -> None:
        try:
            with open(self.path) as f:
                f.seek(self._pos)
                chunk = f.read()
                self._pos = f.tell()
        except OSError:
            return
        self._buf += chunk
        *lines, self._buf = self._buf.split("\n")
        for line in lines:
            if line.strip():
                self.emit(line)

    def run(self) -> None:
        while not self._halt.wait(self.interval_s):
            self._drain()
        self._drain()

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5)

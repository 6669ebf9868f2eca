"""The project's own errors: bad input, a broken cache entry, a place that cannot be written.

Every such error says what is wrong in one line that names the file, field or frame. Each of their
classes derives from :class:`RugbotError` (and from the built-in error it is, ``ValueError``,
``OSError``, ...), and that base makes Jupyter and papermill show that one line alone instead of a
traceback through the package's frames (IPython's ``_render_traceback_``). A bug -- any other
exception -- keeps its full traceback. ``RUGBOT_TRACEBACK=1`` in the kernel's environment (in a
notebook: ``%env RUGBOT_TRACEBACK=1``, then rerun the cell) shows the full traceback of the
project's errors too. The command line (``rugbot ...``) prints the same line and exits with 2.
"""
from __future__ import annotations

import os

TRACEBACK_ENV = "RUGBOT_TRACEBACK"


class RugbotError(Exception):
    """Base of the project's own errors; ``str()`` is the one-line reason."""

    @property
    def _render_traceback_(self):
        """IPython's hook: the traceback a notebook shows, here the one line (unless ``RUGBOT_TRACEBACK``)."""
        if os.environ.get(TRACEBACK_ENV, "").strip() not in ("", "0"):
            raise AttributeError("_render_traceback_")          # IPython then formats the whole traceback
        return lambda: [one_line(self)]


def one_line(err: BaseException) -> str:
    """``Name: message`` with the message's first line (what a notebook cell and the CLI show)."""
    msg = str(err).strip().splitlines()
    return f"{type(err).__name__}: {msg[0] if msg else ''}"

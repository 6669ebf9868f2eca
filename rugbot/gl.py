"""The one place that picks MuJoCo's OpenGL backend: headless OSMesa unless the environment names another.

MuJoCo reads ``MUJOCO_GL`` (and PyOpenGL ``PYOPENGL_PLATFORM``) once, when ``mujoco`` is first
imported, so :func:`headless` must run before that. ``import rugbot`` runs it (``rugbot/__init__.py``),
so it precedes every module of the package that imports mujoco, whichever a process imports first;
the scripts that import mujoco before rugbot (``benchmarks/``) call it themselves. A value already
set (``MUJOCO_GL=egl``) wins. The Makefile exports the same defaults for processes that are not Python.
"""
import os


def headless() -> None:
    """Default MuJoCo to OSMesa rendering (no display needed); keep a backend the environment already names."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

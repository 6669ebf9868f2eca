import os

import pytest

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")


@pytest.fixture
def tmp_out(tmp_path, monkeypatch):
    """Isolated output and cache folders, inherited by papermill kernels too."""
    out, cache = tmp_path / "out", tmp_path / "cache"
    monkeypatch.setenv("RUGBOT_OUT", str(out))
    monkeypatch.setenv("RUGBOT_CACHE", str(cache))
    return out

"""Layering as tests: which module may import which."""
import ast
import subprocess
import sys

import pytest

from rugbot.engine.config import torch_gpu_build
from rugbot.params import REPO_ROOT

PRESENTATION = ("rugbot.paper", "rugbot.tables", "rugbot.report", "rugbot.reproduction")
RUNS = REPO_ROOT / "rugbot" / "runs.py"


def imported(path, text: str | None = None) -> set[str]:
    """Every module an ``import`` statement of ``path`` (or ``text``, as if written there) names,
    at any depth (function bodies too): ``from rugbot import paper`` gives ``rugbot.paper``."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text() if text is None else text)):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:                      # relative: from the package of ``path``
                pkg = path.relative_to(REPO_ROOT).with_suffix("").parts[:-node.level]
                base = ".".join((*pkg, *([base] if base else [])))
            names |= {base} | {f"{base}.{a.name}" for a in node.names}
    return names


def _presentation(names) -> list[str]:
    return sorted(n for n in names if any(n == p or n.startswith(p + ".") for p in PRESENTATION))


def _loaded(code: str) -> set[str]:
    """Every module a fresh interpreter has loaded after running ``code``."""
    return set(subprocess.run([sys.executable, "-c", f"{code}\nimport sys; print(' '.join(sys.modules))"],
                              capture_output=True, text=True, check=True, cwd=REPO_ROOT).stdout.split())


def _packages(modules: set[str]) -> set[str]:
    return {m.split(".")[0] for m in modules}


def test_the_run_store_imports_no_presentation():
    """``rugbot.runs`` only stores: the paper's numbers (``rugbot.paper``) and every table live above it."""
    assert not _presentation(imported(RUNS)), f"rugbot/runs.py imports {_presentation(imported(RUNS))}"
    loaded = _loaded("import rugbot.runs")
    assert not _presentation(loaded), f"importing rugbot.runs loads {_presentation(loaded)}"


@pytest.mark.parametrize("source", ["from rugbot import paper", "import rugbot.paper as P", "from . import paper",
                                    "def table():\n    from rugbot.paper import TABLE2"])
def test_the_import_check_sees_every_spelling(source):
    assert _presentation(imported(RUNS, source)) != [], source


def _autograd_functions(path) -> list[str]:
    """Classes of ``path`` whose bases name ``torch.autograd.Function`` (or ``autograd.Function`` / ``Function``)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ClassDef):
            for b in node.bases:
                name = ast.unparse(b)
                if name in ("torch.autograd.Function", "autograd.Function", "Function"):
                    out.append(f"{path.relative_to(REPO_ROOT)}:{node.name}")
    return out


def test_the_models_read_like_the_paper_and_define_no_autograd_function():
    """The paper's architectures live in ``rugbot/models/``; the engine's kernels and their autograd
    Functions live in ``rugbot/engine/``."""
    found = [f for p in sorted((REPO_ROOT / "rugbot" / "models").glob("*.py")) for f in _autograd_functions(p)]
    assert not found, f"autograd Functions under rugbot/models/: {found}"
    engine = [f for p in sorted((REPO_ROOT / "rugbot" / "engine").glob("*.py")) for f in _autograd_functions(p)]
    assert any(f.endswith(":_FusedAttention") for f in engine)       # the check sees a Function where one is


def test_the_training_options_are_resolved_in_one_place():
    """Only ``rugbot.engine.config`` turns ``params.train`` into what a run does: nothing else calls
    the resolvers, so no second reading of an option can disagree with the run's key."""
    resolvers = ("resolve_precision(", "resolve_device(", "_native_or(")
    for p in sorted((REPO_ROOT / "rugbot").rglob("*.py")):
        if p.name == "config.py" and p.parent.name == "engine":
            continue
        text = p.read_text()
        assert not [r for r in resolvers if r in text], f"{p.relative_to(REPO_ROOT)} resolves a training option itself"


def test_reading_stored_runs_imports_no_torch():
    """A section that only reads the run store (notebook 08, the report) need not pay for torch:
    ``rugbot.models`` imports a model's module when the model is built."""
    loaded = _packages(_loaded("import rugbot.grid, rugbot.runs, rugbot.models"))
    assert "torch" not in loaded and "sklearn" not in loaded, sorted(loaded & {"torch", "sklearn"})


@pytest.mark.skipif(torch_gpu_build(),
                    reason="this torch is built for a GPU: whether it sees one is torch's to say")
def test_a_neural_runs_spec_imports_no_torch_where_torch_has_no_gpu_build():
    """Each stored run is found by its spec, and a network's spec resolves the device (``auto``) and
    reads this machine's cached kernel choice by a key naming torch's version: none of that imports
    torch where the installed build cannot see a GPU (the lock's ``+cpu`` wheel)."""
    loaded = _packages(_loaded(
        "from rugbot import params, runs, toy\nfrom rugbot.engine import calibration\n"
        "p = params.load('quick')\nft = toy.frame_table(n_sim=1, n_real=(1, 1, 1), frames=30, seed=0)\n"
        "for m in ('transformer', 'lstm', 'conv1d'): runs.make_spec(p, ft, m).key\n"
        "calibration.cache_key('attention', 'fp32', calibration.Shapes.of(p.train, p.models, 11, 'torch'), ('sdpa', 'matmul'))"))
    assert "torch" not in loaded


def test_the_fork_servers_preload_holds_no_opengl_mujoco_or_kernel_state():
    """What every pool's server imports before forking (``rugbot.workers.PRELOAD``): the training
    code, and nothing a worker must not inherit (a GL or MuJoCo context, a kernel's sockets)."""
    loaded = _packages(_loaded("import importlib\nfrom rugbot.workers import PRELOAD\n"
                               "for m in {m for mods in PRELOAD.values() for m in mods}: importlib.import_module(m)"))
    assert {"torch", "sklearn", "scipy"} <= loaded
    bad = loaded & {"mujoco", "OpenGL", "cv2", "matplotlib", "IPython", "ipykernel", "zmq"}
    assert not bad, f"the fork server's preload loads {sorted(bad)}"

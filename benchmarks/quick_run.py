"""The quick paper run alone, at a reference commit and at the working tree, one after the other:
the wall and CPU seconds of each section, from each run's ``MANIFEST.json``.

    .venv/bin/python benchmarks/quick_run.py [--base HEAD] [--first base|tree]

The suite's quick run (``tests/conftest.py``) is this run, beside the tests, so its CPU seconds
are half of what ``make test`` waits for. Each run here has an empty cache and output folder in a
temporary directory, and runs ``rugbot.runner.run_paper('quick')`` in a fresh interpreter with
``MUJOCO_GL=osmesa``. The reference's code is a ``git worktree`` of ``--base``, put first on
``PYTHONPATH`` (the venv's editable install of this checkout comes after ``sys.path``); the
working tree's includes what is not committed. Then the two runs' tables and reports (``*.csv``,
``*.md``) are compared byte for byte: a change meant only to be faster must leave them alike.

Each run takes about 4.5 minutes on a 2-core host; leave both cores to it.

The last line is ``RESULT quick_run <tree total_seconds> s vs_base=<base / tree>x
cpu_s=<tree cpu_seconds> base_cpu_s=<base cpu_seconds> tables_identical=<alike>/<all>``.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def quick_run(code: Path, folder: Path) -> dict:
    """The quick paper run of the code in ``code``, its cache and outputs in ``folder``: the MANIFEST."""
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "PYTHONPATH": str(code),
           "RUGBOT_CACHE": str(folder / "cache"), "RUGBOT_OUT": str(folder / "out")}
    script = ("import rugbot, sys; from pathlib import Path\n"
              f"assert Path(rugbot.__file__).resolve().parent == Path({str(code / 'rugbot')!r}).resolve(), rugbot.__file__\n"
              "from rugbot.runner import run_paper; run_paper('quick', progress=False)")
    r = subprocess.run([sys.executable, "-c", script], cwd=code, env=env, capture_output=True, text=True)
    if r.returncode:
        sys.exit(f"quick_run: the run of {code} failed (exit {r.returncode}):\n{r.stderr[-3000:]}")
    return json.loads((folder / "out" / "MANIFEST.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default="HEAD", help="the reference commit (default HEAD)")
    ap.add_argument("--first", choices=("base", "tree"), default="base", help="which runs first")
    a = ap.parse_args()
    rev = subprocess.run(["git", "rev-parse", "--short", a.base], cwd=ROOT, capture_output=True, text=True)
    if rev.returncode:
        sys.exit(f"quick_run: --base {a.base!r} is not a commit here: {rev.stderr.strip()}")
    with tempfile.TemporaryDirectory(prefix="rugbot-quick-run-") as tmp:
        tmp = Path(tmp)
        wt = tmp / "base-code"
        subprocess.run(["git", "worktree", "add", "--detach", "-q", str(wt), rev.stdout.strip()], cwd=ROOT, check=True)
        try:
            code = {"base": wt, "tree": ROOT}
            order = (a.first, "tree" if a.first == "base" else "base")
            man = {}
            for name in order:
                print(f"{name}: the quick run of {code[name]} ...", flush=True)
                man[name] = quick_run(code[name], tmp / name)
                print(f"{name}: total_seconds {man[name]['total_seconds']:.1f}, cpu_seconds {man[name]['cpu_seconds']:.1f}", flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", str(wt)], cwd=ROOT, check=False)
        b, t = man["base"]["notebooks"], man["tree"]["notebooks"]
        print(f"\n{'section':24}{'base s':>8}{'tree s':>8}{'base CPU-s':>12}{'tree CPU-s':>12}")
        for k in b:
            print(f"{k:24}{b[k]['seconds']:8.1f}{t.get(k, {}).get('seconds', float('nan')):8.1f}"
                  f"{b[k]['cpu_seconds']:12.1f}{t.get(k, {}).get('cpu_seconds', float('nan')):12.1f}")
        tables = sorted(p.name for p in (tmp / "base" / "out").iterdir() if p.suffix in (".csv", ".md"))
        differ = [n for n in tables if not (tmp / "tree" / "out" / n).is_file()
                  or (tmp / "base" / "out" / n).read_bytes() != (tmp / "tree" / "out" / n).read_bytes()]
        for n in differ:
            print(f"differs: {n}")
    tb, tt = man["base"]["total_seconds"], man["tree"]["total_seconds"]
    print(f"RESULT quick_run {tt:.1f} s vs_base={tb / tt:.2f}x cpu_s={man['tree']['cpu_seconds']:.1f} "
          f"base_cpu_s={man['base']['cpu_seconds']:.1f} tables_identical={len(tables) - len(differ)}/{len(tables)} "
          f"base={rev.stdout.strip()}")


if __name__ == "__main__":
    main()

"""The quick paper run alone, at a reference commit and at the working tree, one after the other:
the wall and CPU seconds of each section, from each run's ``MANIFEST.json``.

    .venv/bin/python benchmarks/quick_run.py [--base HEAD] [--first base|tree] [--together]

The suite's quick run (``tests/conftest.py``) is this run, beside the tests, so its CPU seconds
are half of what ``make test`` waits for. Each run here has an empty cache and output folder in a
temporary directory, and runs ``rugbot.runner.run_paper('quick')`` in a fresh interpreter with
``MUJOCO_GL=osmesa``. The reference's code is a ``git worktree`` of ``--base``, put first on
``PYTHONPATH`` (the venv's editable install of this checkout comes after ``sys.path``); the
working tree's includes what is not committed. Then the two runs' tables and reports (``*.csv``,
``*.md``) are compared byte for byte: a change meant only to be faster must leave them alike.

Each run takes about 4.5 minutes on a 2-core host; leave both cores to it. ``--together`` starts
the two runs at once instead: on a shared host whose speed moves from one hour to the next (the
same code's ``make test`` took 296 s and 406 s within 20 minutes, 2026-12-25), both then meet the
same conditions, and their CPU seconds are what to compare (each wall is that of a run sharing
the cores, not of a run alone).

The last line is ``RESULT quick_run <tree total_seconds> s vs_base=<base / tree>x
cpu_s=<tree cpu_seconds> base_cpu_s=<base cpu_seconds> cpu_vs_base=<base / tree>x
tables_identical=<alike>/<all> together=<yes|no> base=<commit>``.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def start(code: Path, folder: Path) -> subprocess.Popen:
    """The quick paper run of the code in ``code``, its cache and outputs in ``folder``, started."""
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "PYTHONPATH": str(code),
           "RUGBOT_CACHE": str(folder / "cache"), "RUGBOT_OUT": str(folder / "out")}
    script = ("import rugbot, sys; from pathlib import Path\n"
              f"assert Path(rugbot.__file__).resolve().parent == Path({str(code / 'rugbot')!r}).resolve(), rugbot.__file__\n"
              "from rugbot.runner import run_paper; run_paper('quick', progress=False)")
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "log", "w") as log:           # the child keeps its own descriptor
        return subprocess.Popen([sys.executable, "-c", script], cwd=code, env=env, stdout=subprocess.DEVNULL,
                                stderr=log)


def finish(proc: subprocess.Popen, code: Path, folder: Path) -> dict:
    """The MANIFEST of a started run, once it has ended; exits naming the run if it failed."""
    if proc.wait():
        sys.exit(f"quick_run: the run of {code} failed (exit {proc.returncode}):\n"
                 f"{(folder / 'log').read_text()[-3000:]}")
    return json.loads((folder / "out" / "MANIFEST.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--base", default="HEAD", help="the reference commit (default HEAD)")
    ap.add_argument("--first", choices=("base", "tree"), default="base", help="which runs first (with --together: which starts first)")
    ap.add_argument("--together", action="store_true", help="start both runs at once (compare their CPU seconds)")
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
            batches = [order] if a.together else [(n,) for n in order]
            for batch in batches:
                procs = {}
                try:
                    for name in batch:
                        print(f"{name}: the quick run of {code[name]} ...", flush=True)
                        procs[name] = start(code[name], tmp / name)
                    for name in batch:
                        man[name] = finish(procs[name], code[name], tmp / name)
                        print(f"{name}: total_seconds {man[name]['total_seconds']:.1f}, "
                              f"cpu_seconds {man[name]['cpu_seconds']:.1f}", flush=True)
                finally:                     # one run failed or ^C: the other does not go on alone
                    for p in procs.values():
                        if p.poll() is None:
                            p.kill()
                            p.wait()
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
    cb, ct = man["base"]["cpu_seconds"], man["tree"]["cpu_seconds"]
    print(f"RESULT quick_run {tt:.1f} s vs_base={tb / tt:.2f}x cpu_s={ct:.1f} base_cpu_s={cb:.1f} "
          f"cpu_vs_base={cb / ct:.2f}x tables_identical={len(tables) - len(differ)}/{len(tables)} "
          f"together={'yes' if a.together else 'no'} base={rev.stdout.strip()}")


if __name__ == "__main__":
    main()

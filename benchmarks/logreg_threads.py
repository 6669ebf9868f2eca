"""The LogReg's fit in a pool of two workers: ``models.logreg.threads: 1`` (BLAS on one thread)
against the default, BLAS as a process has it (one thread per core, as the committed runs fitted).

    .venv/bin/python benchmarks/logreg_threads.py [--windows 295089] [--iters 30]
    .venv/bin/python benchmarks/logreg_threads.py --profile paper   # the real mixed run, fitted in full

Notebook 04 trains its runs in two one-thread worker processes. Torch's threads are one each, but
scikit-learn's lbfgs runs its products in OpenBLAS, which starts one thread per core in every
process: on two cores, two workers each spin two threads. Each setting here fits the windowed
LogReg (``rugbot.models.logreg.LogRegClassifier``, the paper's ``StandardScaler`` ->
``LogisticRegression(class_weight='balanced')`` on 143-d windows) in two spawned processes at once,
as two workers would, and times the pair's wall.

Default: synthetic windows of the paper's mixed shape (295,089 training windows, its ``Train
windows``; random-walk features and seven classes cut from them), ``--iters`` lbfgs iterations (the
cost of an iteration does not depend on how many follow). ``--profile paper``: the paper profile's
mixed windowed run itself, from the frame table (built into the cache on first use: about 10 min
on a 2-core host), fitted to convergence or ``models.logreg.max_iter``, with its test macro-F1 in
each setting.

The last line is ``RESULT logreg_threads <one-thread pair seconds> s vs_blas_per_core=<speed-up>x
...``; ``same_bits`` says whether the two settings fitted identical weights (lbfgs's path moves
with the order of a product's sums, so on large inputs they can differ).
"""
import argparse
import hashlib
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def _fit(setting: str, folder: str, max_iter: int) -> dict:
    from rugbot import metrics
    from rugbot.models.logreg import LogRegClassifier
    from rugbot.windows import Windows

    d = Path(folder)
    arr = {n: np.load(d / f"{n}.npy", mmap_mode="r") for n in ("feat", "idx", "y", "test_feat", "test_idx", "test_y")}
    train = Windows(np.asarray(arr["feat"]), np.asarray(arr["idx"]))
    m = LogRegClassifier(window=True, max_iter=max_iter, threads=1 if setting == "one" else None)   # models.logreg.threads
    t0 = time.perf_counter()
    m.fit(train, np.asarray(arr["y"]))
    seconds = time.perf_counter() - t0
    pred = m.predict(Windows(np.asarray(arr["test_feat"]), np.asarray(arr["test_idx"])))
    return {"seconds": seconds, "blas_threads": m.blas_threads, "converged": m.converged,
            "n_iter": int(m.pipe[-1].n_iter_.max()), "sha": hashlib.sha256(m.state_bytes()).hexdigest()[:12],
            "f1": metrics.evaluate(np.asarray(arr["test_y"]), pred)["macro_f1"]}


def _pair(setting: str, folder: str, max_iter: int) -> tuple[float, dict]:
    """Two workers fitting at once, as notebook 04's pool does: (the pair's wall seconds, the first's result)."""
    with ProcessPoolExecutor(2, mp_context=get_context("spawn")) as ex:
        list(ex.map(_fit, [setting] * 2, [folder] * 2, [3] * 2))          # warm: imports, libraries loaded
        t0 = time.perf_counter()
        out = list(ex.map(_fit, [setting] * 2, [folder] * 2, [max_iter] * 2))
        return time.perf_counter() - t0, out[0]


def synthetic(folder: Path, n: int, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    frames = n + 10
    feat = (np.cumsum(rng.normal(size=(frames, 13)), 0) * 0.05 + rng.normal(size=(frames, 13))).astype(np.float32)
    idx = np.arange(n)[:, None] + np.arange(11)[None]
    score = feat[idx[:, 5], 0] + 0.5 * feat[idx[:, 5], 3]
    y = np.digitize(score, np.quantile(score, np.linspace(0, 1, 8)[1:-1]))
    test = np.arange(0, n, 7)
    for name, a in (("feat", feat), ("idx", idx), ("y", y), ("test_feat", feat), ("test_idx", idx[test]), ("test_y", y[test])):
        np.save(folder / f"{name}.npy", a)


def paper(folder: Path) -> int:
    from rugbot import data, runs
    from rugbot.params import load

    p = load("paper")
    ft = data.frame_table(p)
    (xtr, ytr, _), _, (xte, yte, _) = runs.datasets(runs.make_spec(p, ft, "logreg_window", "mixed"), ft)
    for name, a in (("feat", xtr.features), ("idx", xtr.index), ("y", ytr),
                    ("test_feat", xte.features), ("test_idx", xte.index), ("test_y", yte)):
        np.save(folder / f"{name}.npy", a)
    return p.models.logreg.max_iter


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--windows", type=int, default=295_089, help="synthetic training windows (paper's mixed run: 295,089)")
    ap.add_argument("--iters", type=int, default=30, help="lbfgs iterations of the synthetic fit")
    ap.add_argument("--profile", choices=["synthetic", "paper"], default="synthetic")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="logreg-threads-") as tmp:
        folder = Path(tmp)
        if a.profile == "paper":
            iters = paper(folder)
        else:
            synthetic(folder, a.windows)
            iters = a.iters
        n = len(np.load(folder / "y.npy", mmap_mode="r"))
        res = {}
        for setting in ("per_core", "one"):
            res[setting] = _pair(setting, str(folder), iters)
            wall, r = res[setting]
            print(f"{setting:>8}: BLAS {r['blas_threads']} thread(s) a worker, two workers: {wall:.1f} s the pair; "
                  f"{r['n_iter']} iterations, converged={r['converged']}, test macro-F1 {r['f1']:.4f}, weights {r['sha']}", flush=True)
    (per_core, a_pc), (one, a_one) = res["per_core"], res["one"]
    print(f"RESULT logreg_threads {one:.1f} s vs_blas_per_core={per_core / one:.1f}x per_core_s={per_core:.1f} "
          f"same_bits={'yes' if a_pc['sha'] == a_one['sha'] else 'no'} f1_one={a_one['f1']:.4f} f1_per_core={a_pc['f1']:.4f} "
          f"windows={n} iters={a_one['n_iter']} profile={a.profile} cores={os.cpu_count()}")


if __name__ == "__main__":
    main()

"""Which CPU kernels make two machines' trainings diverge, and how far the F1 then moves (issue 17).

Every variant trains the same mixed Transformer -- the same seed, data, windows and batches -- in
a fresh process whose environment makes PyTorch pick other kernels, as another machine would:

    this machine     nothing set (the reference)
    ATen AVX2        ATEN_CPU_CAPABILITY=avx2: PyTorch's own vectorised kernels (softmax, layer
                     norm, element-wise ops, reductions) at AVX2 width instead of AVX-512
    MKL AVX2         MKL_ENABLE_INSTRUCTIONS=AVX2: fp32 matrix products (MKL) on AVX2 code paths
    oneDNN no AMX    ONEDNN_MAX_CPU_ISA=AVX512_CORE_BF16: bf16 matrix products without AMX tiles
    two threads      two torch threads instead of one: other blocking of the reductions

each at the paper's fp32 path and at the paper profile's bf16_master path. A variant whose
environment variable this build does not read gives bit-identical results, and says so.

For each it reports whether the gradient of the first batch is bit-identical to the reference,
its largest relative difference, the largest relative weight difference after training, and the
final test macro-F1 (the real test clips) of the last epoch's weights and of the moving average
(``train.weights: ema``). ``ΔF1`` against the reference is what a reader sees when they rerun
the paper on another machine.

    .venv/bin/python benchmarks/kernel_divergence.py                       # 60k windows, 6 epochs
    .venv/bin/python benchmarks/kernel_divergence.py --windows 20000 --epochs 3

The last line is ``RESULT kernel_divergence <max |ΔF1| at fp32> dF1 fp32_identical=k/n
bf16_max_dF1=... bf16_identical=k/n ema_fp32_max_dF1=... ema_bf16_max_dF1=...``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

VARIANTS = {
    "this machine": {},
    "ATen AVX2": {"ATEN_CPU_CAPABILITY": "avx2"},
    "MKL AVX2": {"MKL_ENABLE_INSTRUCTIONS": "AVX2"},
    "oneDNN no AMX": {"ONEDNN_MAX_CPU_ISA": "AVX512_CORE_BF16"},
    "two threads": {"RUGBOT_BENCH_THREADS": "2"},
}
PRECISIONS = ("fp32", "bf16_master")


def child(args) -> None:
    """One training in this process (its environment set by the parent); writes an .npz."""
    import torch

    from rugbot import data, metrics, models, params as params_mod, runs
    from rugbot.engine.dropout import use_packed_dropout
    from rugbot.engine.precision import forward_fn
    from rugbot.train import class_weights, fit, predict_logits

    threads = int(os.environ.get("RUGBOT_BENCH_THREADS", "1"))
    fast = args.precision != "fp32"
    p = params_mod.load(args.profile, overrides={
        "train.max_train_windows": args.windows, "train.epochs": args.epochs, "train.device": "cpu",
        "train.precision": args.precision, "train.center_token_only": fast,
        "train.dropout_masks": "packed" if fast else "torch", "train.attention": "matmul" if fast else "sdpa"})
    ft = data.frame_table(p, progress=False)
    spec = runs.make_spec(p, ft, "transformer", "mixed", seed=0)
    (xtr, ytr, _), (xva, yva, _), (xte, yte, _) = runs.datasets(spec, ft)
    m = models.build("transformer", spec.hyper, spec.train, seed=0, progress=False)
    cfg = spec.train
    torch.set_num_threads(threads)
    # the gradient of the first batch from the initial weights
    torch.manual_seed(0)
    net = m.build(xtr.n_features)
    if cfg.dropout_masks == "packed":
        use_packed_dropout(net)
    net.train()
    idx = torch.from_numpy(xtr.index[: cfg.batch_size])
    xb = torch.from_numpy(xtr.features)[idx]
    yb = torch.from_numpy(np.asarray(ytr[: cfg.batch_size], dtype=np.int64))
    w = torch.from_numpy(class_weights(ytr))
    torch.manual_seed(0)
    logits = forward_fn(net, cfg.precision, "cpu")(xb)
    loss = (w[yb] * torch.nn.functional.cross_entropy(logits.float(), yb, reduction="none")).mean()
    loss.backward()
    grad = torch.cat([q.grad.flatten() for q in net.parameters() if q.grad is not None]).numpy()
    # the whole (short) training
    t0 = time.perf_counter()
    torch.manual_seed(0)
    m.module = m.build(xtr.n_features)
    m.history = fit(m.module, xtr, ytr, cfg, seed=0, val=(xva, yva), test=(xte, yte), progress=False)
    weights = torch.cat([q.detach().flatten() for q in m.module.parameters()]).numpy()
    f1 = metrics.macro_f1(yte, predict_logits(m.module, xte).argmax(1))
    np.savez(args.out, grad=grad, weights=weights, f1=f1, test_curve=np.array(m.history.test_f1),
             ema_f1=m.history.candidates["ema"]["test_f1"],
             seconds=time.perf_counter() - t0, capability=str(torch.backends.cpu.get_cpu_capability()))


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-30))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--windows", type=int, default=60_000, help="training windows (subsampled from the mixed pool)")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--workers", type=int, default=2, help="trainings at once (each one thread; 'two threads' uses two)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--precision", default="fp32", help=argparse.SUPPRESS)
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        return child(args)

    from rugbot import data, params as params_mod
    data.frame_table(params_mod.load(args.profile), progress=True)   # build or check the data once, before the children read it
    tmp = tempfile.mkdtemp(prefix="kernel-divergence-")
    jobs = [(v, pr) for pr in PRECISIONS for v in VARIANTS]

    def run(job):
        v, pr = job
        out = os.path.join(tmp, f"{pr}-{v.replace(' ', '_')}.npz")
        env = {**os.environ, "OMP_NUM_THREADS": VARIANTS[v].get("RUGBOT_BENCH_THREADS", "1"), **VARIANTS[v]}
        cmd = [sys.executable, os.path.abspath(__file__), "--child", "--profile", args.profile, "--windows", str(args.windows),
               "--epochs", str(args.epochs), "--precision", pr, "--out", out]
        r = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
        if r.returncode:
            raise SystemExit(f"{pr} / {v}: the training failed:\n{r.stderr[-2000:]}")
        print(f"  {pr:12s} {v:14s} trained", flush=True)
        return job, dict(np.load(out))

    print(f"kernel_divergence: {len(jobs)} trainings of {args.windows:,} windows x {args.epochs} epochs, {args.workers} at a time")
    with ThreadPoolExecutor(args.workers) as ex:
        res = dict(ex.map(run, jobs))

    summary = {}
    print(f"\n{'precision':12s} {'variant':14s} {'kernels':8s} {'grad bit-equal':>14s} {'grad rel diff':>13s} "
          f"{'weights rel diff':>16s} {'test F1':>8s} {'ΔF1':>7s} {'EMA F1':>7s} {'EMA ΔF1':>8s}")
    for pr in PRECISIONS:
        ref = res[("this machine", pr)]
        d_f1, d_ema, same = [], [], 0
        for v in VARIANTS:
            r = res[(v, pr)]
            eq = bool(np.array_equal(r["grad"], ref["grad"]))
            df = float(r["f1"] - ref["f1"])
            de = float(r["ema_f1"] - ref["ema_f1"])
            if v != "this machine":
                d_f1.append(abs(df))
                d_ema.append(abs(de))
                same += eq
            print(f"{pr:12s} {v:14s} {str(r['capability']):8s} {str(eq):>14s} {_rel(r['grad'], ref['grad']):13.2e} "
                  f"{_rel(r['weights'], ref['weights']):16.2e} {float(r['f1']):8.3f} {df:+7.3f} "
                  f"{float(r['ema_f1']):7.3f} {de:+8.3f}")
        summary[pr] = (max(d_f1), same, len(VARIANTS) - 1, max(d_ema))
    print("\ntest macro-F1 per epoch:")
    for (v, pr), r in res.items():
        print(f"  {pr:12s} {v:14s} " + " ".join(f"{x:.3f}" for x in r["test_curve"]))
    print(json.dumps({pr: {"max_abs_dF1": s[0], "bit_identical": f"{s[1]}/{s[2]}", "ema_max_abs_dF1": s[3]}
                      for pr, s in summary.items()}))
    f, b = summary["fp32"], summary["bf16_master"]
    print(f"RESULT kernel_divergence {f[0]:.3f} dF1 fp32_identical={f[1]}/{f[2]} bf16_max_dF1={b[0]:.3f} "
          f"bf16_identical={b[1]}/{b[2]} ema_fp32_max_dF1={f[3]:.3f} ema_bf16_max_dF1={b[3]:.3f} "
          f"windows={args.windows} epochs={args.epochs}")


if __name__ == "__main__":
    main()

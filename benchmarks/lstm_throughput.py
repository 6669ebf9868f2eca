"""LSTM training throughput: ``lstm_kernel: fused`` against torch's ``nn.LSTM`` (oneDNN), same data.

The paper's LSTM (input LayerNorm, 2 x 192, mean-pooled states) is trained through the engine
(rugbot.train.fit, batch 512, Adam 1e-3) with each kernel in both CPU precisions (fp32, and
bf16_master: bf16 compute from fp32 master weights), every seed, on the toy frame table of
``benchmarks/train_throughput.py`` (``--profile quick`` for the project's table). A single run
uses all ``--threads``; then, as the grid trains, the seeds run side by side, one process with
one thread each ("one run per core"), for both kernels in the precision ``precision: auto``
picks on this CPU. F1 parity: the fused kernel "matches" when its mean test macro-F1 is within
the seed spread (max of both ranges, at least 0.01) of torch's in the same precision.

    .venv/bin/python benchmarks/lstm_throughput.py

The last line is ``RESULT lstm_throughput <windows/s> windows/s ratio=<fused / torch, one run per
core> precision=<auto's pick> ...``.
"""
from __future__ import annotations

import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from train_throughput import arguments, data, per_core, timed_fit  # noqa: E402

from rugbot.engine.config import cpu_has_bf16, resolve_precision  # noqa: E402


def main(argv=None):
    args = arguments(__doc__.splitlines()[0], 6_000).parse_args(argv)
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    xtr, ytr, xte, yte = data(args)
    auto = resolve_precision("auto", "cpu")
    print(f"data: {len(xtr)} train windows, {len(xte)} test windows, batch {args.batch}, {args.epochs} epochs, "
          f"{args.seeds} seeds, {args.threads} threads; cpu bf16 (avx512_bf16/amx): {cpu_has_bf16()}, "
          f"precision auto -> {auto}", flush=True)
    options = {f"{k} {p}": ("lstm", p, k) for p in ("fp32", "bf16_master") for k in ("torch", "fused")}
    res = {n: {"wps": [], "cpu": [], "f1": []} for n in options}
    for seed in range(args.seeds):          # interleaved by seed, so a busy machine slows all alike
        for name, opt in options.items():
            timed_fit(res[name], opt, seed, args, xtr, ytr, xte, yte)
    for r in res.values():
        r["wps"], r["cpu"] = float(np.median(r["wps"])), float(np.median(r["cpu"]))
    if args.threads > 1:
        for k in ("torch", "fused"):
            wps, f1s = per_core(xtr, ytr, xte, yte, options[f"{k} {auto}"], args)
            res[f"{k} {auto} per-core"] = {"wps": wps, "cpu": float("nan"), "f1": f1s}
    for name, r in res.items():
        how = (f"({r['cpu']:,.0f} per CPU-s)" if r["cpu"] == r["cpu"] else
               f"({args.seeds} runs at once, {min(args.threads, args.seeds)} processes x 1 thread)")
        print(f"lstm {name:26s}: {r['wps']:8,.0f} windows/s {how}  test macro-F1 per seed "
              f"{', '.join(f'{f:.3f}' for f in r['f1'])}", flush=True)
    fields = []
    for p in ("fp32", "bf16_master"):
        t, f = res[f"torch {p}"], res[f"fused {p}"]
        spread = max(np.ptp(t["f1"]), np.ptp(f["f1"]), 0.01)
        delta = float(np.mean(f["f1"]) - np.mean(t["f1"]))
        ok = abs(delta) <= spread
        print(f"{p}: fused/torch {f['wps'] / t['wps']:.2f}x wall, {f['cpu'] / t['cpu']:.2f}x per CPU-s; mean F1 "
              f"{np.mean(f['f1']):.3f} vs {np.mean(t['f1']):.3f} (delta {delta:+.3f}, tolerance {spread:.3f}): "
              f"{'matches' if ok else 'DOES NOT MATCH'}")
        fields.append(f"{p}_ratio={f['wps'] / t['wps']:.2f} {p}_cpu_ratio={f['cpu'] / t['cpu']:.2f} "
                      f"parity_{p}={'yes' if ok else 'no'} f1_torch_{p}={np.mean(t['f1']):.3f} "
                      f"f1_fused_{p}={np.mean(f['f1']):.3f}")
    key = f"{{}} {auto} per-core" if args.threads > 1 else f"{{}} {auto}"
    fused, torch_ = res[key.format("fused")]["wps"], res[key.format("torch")]["wps"]
    total = time.perf_counter() - t_start
    print(f"RESULT lstm_throughput {fused:.0f} windows/s ratio={fused / torch_:.2f} precision={auto} "
          f"torch={torch_:.0f} {' '.join(fields)} threads={args.threads} seconds={total:.0f}")


if __name__ == "__main__":
    main()

"""Transformer training throughput: the engine (rugbot.train) against a plain reference.

The reference is the obvious PyTorch program: ``nn.TransformerEncoder`` (same sizes: d_model
128, 2 layers, 4 heads, ff 256, dropout 0.1), a ``DataLoader`` over windows materialised as one
(n, 11, 13) tensor, ``nn.CrossEntropyLoss(weight=...)``, Adam 1e-3, batch 512. The engine runs
the same data and batch size on its faithful fp32 path and with each named speed option
(bf16 autocast, centre-token-only last layer, both; and "one run per core": the seeds side by
side in one process each with one thread, for fp32 and bf16+center). Every engine configuration is trained
with the same seeds and tested on held-out clips, so the F1 parity of each option with the
faithful path is measured in the same run: an option "matches" when its mean test macro-F1 is
within the seed spread of the faithful path's (max of both ranges, at least 0.01).

The last line is ``RESULT train_throughput <windows/s> windows/s ratio=<best/reference> ...``
where "best" is the fastest option that matches. Data: a toy frame table (rugbot.toy) by
default; ``--profile quick`` uses the project's frame table instead.

    .venv/bin/python benchmarks/train_throughput.py            # ~100 s on 2 cores

Measured here (2 cores, Intel Xeon with AMX, 2026-12-15; 97-110 s a run): reference 3,326-3,493
windows/s; engine fp32 1.08-1.10x, bf16+centre 1.81-1.92x, + bf16 master weights 1.94-2.01x, + packed-bit
dropout 2.52-2.68x, + matmul attention 3.06-3.34x, + fused C dropout and C head split/merge ("fast",
the paper profile's path) 3.55-3.90x; one run per core (both cores, started together at a barrier):
fp32 1.43-1.53x, bf16+centre 2.60-2.64x, fast 5.17-5.34x. The fast path against bf16+centre:
vs_bf16_centre=1.99 and 2.02 in two runs (one run per core), 1.88-1.94 per CPU-second of one run --
at the 2.0 asked, not clear of it. Every option within the seed spread of fp32 (F1 0.610 fp32, 0.620 fast).
Before the barrier, the one-run-per-core wall included the second process's start-up, which cost
the short fast runs most (that measurement gave 1.83 for the same code).

Measured on a 2-core Intel Xeon without AMX or avx512_bf16 (2026-12-16; 427-476 s a run), where
bf16 is emulated: reference 1,105-1,671 windows/s (the host is noisy); one run per core, bf16 +
centre 1,531-1,566, the fast path in bf16_master 1,887-1,929 and in fp32 4,336-4,447, so "fast"
is fast fp32 there (precision: auto), vs_bf16_centre=2.77-2.90 and vs_fp32_centre=1.36-1.41.
The same host, after attention: fused (2026-12-16, 475 s): one run per core, fast fp32 6,246 windows/s,
the same path with matmul attention 4,544 (vs_matmul_attention=1.37; 1.16 per CPU-second of one
two-thread run), reference 1,268; every option within the seed spread (F1 0.610 fp32, 0.617 fast).
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

import numpy as np
import torch
from torch import nn

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from rugbot import metrics, toy  # noqa: E402
from rugbot.models.lstm import LSTMNet  # noqa: E402
from rugbot.models.transformer import TransformerNet, sinusoidal  # noqa: E402
from rugbot.engine.config import cpu_has_bf16, resolve, resolve_precision  # noqa: E402
from rugbot.params import TrainParams  # noqa: E402
from rugbot.train import class_weights, fit, predict_logits  # noqa: E402
from rugbot.windows import from_frame_table  # noqa: E402


class Reference(nn.Module):
    """The obvious Transformer: linear embedding, nn.TransformerEncoder, centre-token head."""

    def __init__(self, n_features=13, width=11, d=128, layers=2, heads=4, ff=256, dropout=0.1):
        super().__init__()
        self.k = width // 2
        self.embed = nn.Linear(n_features, d)
        self.register_buffer("pos", sinusoidal(width, d))
        self.drop = nn.Dropout(dropout)
        layer = nn.TransformerEncoderLayer(d, heads, ff, dropout=dropout, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.head = nn.Linear(d, 7)

    def forward(self, x):
        return self.head(self.encoder(self.drop(self.embed(x) + self.pos))[:, self.k])


def train_reference(xw: np.ndarray, y: np.ndarray, epochs: int, batch: int, seed: int) -> float:
    torch.manual_seed(seed)
    model = Reference()
    data = torch.utils.data.TensorDataset(torch.from_numpy(xw), torch.from_numpy(y))
    loader = torch.utils.data.DataLoader(data, batch_size=batch, shuffle=True)
    loss_fn = nn.CrossEntropyLoss(weight=torch.from_numpy(class_weights(y)))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    t0 = time.perf_counter()
    for _ in range(epochs):
        for xb, yb in loader:
            loss = loss_fn(model(xb), yb)
            opt.zero_grad()
            loss.backward()
            opt.step()
    return epochs * len(y) / (time.perf_counter() - t0)


def _net_cfg(opt, batch, epochs):
    """The network and engine configuration of one option: (precision, centre, dropout masks,
    attention) for the Transformer, ("lstm", precision, lstm kernel) for the LSTM
    (benchmarks/lstm_throughput.py); the engine config resolved as a run's is."""
    if opt[0] == "lstm":
        _, prec, kernel = opt
        cfg = resolve(TrainParams(batch_size=batch, epochs=epochs, precision=prec, lstm_kernel=kernel, device="cpu"), "lstm")
        return LSTMNet(13, kernel=cfg.lstm_kernel), cfg
    prec, center, masks, att = opt
    cfg = resolve(TrainParams(batch_size=batch, epochs=epochs, precision=prec, dropout_masks=masks, attention=att,
                              device="cpu"), "transformer")
    return TransformerNet(13, 11, center_token_only=center, attention=cfg.attention), cfg


def _one_run(job):
    """A worker of the "one run per core" option: one seed, one torch thread; every worker waits
    at the barrier so all start training together (process start-up is not in the wall time)."""
    xtr, ytr, xte, yte, opt, seed, epochs, batch, barrier = job
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    net, cfg = _net_cfg(opt, batch, epochs)
    fit(net, xtr.subset(np.arange(min(len(ytr), 2 * batch))), ytr[: 2 * batch],
        dataclasses.replace(cfg, epochs=1), seed=seed, progress=False)   # warm the kernels
    torch.manual_seed(seed)
    net, cfg = _net_cfg(opt, batch, epochs)
    barrier.wait()
    t0 = time.time()
    fit(net, xtr, ytr, cfg, seed=seed, progress=False)
    t1 = time.time()
    return t0, t1, metrics.macro_f1(yte, predict_logits(net, xte).argmax(1))


def per_core(xtr, ytr, xte, yte, opt, args):
    """All seeds at once, one process per seed with one thread: aggregate windows/s over the wall."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context
    ctx = get_context("spawn")
    n = min(args.threads, args.seeds)
    if args.seeds % n:
        sys.exit(f"--seeds {args.seeds}: the one-run-per-core measurement needs a multiple of {n} (the processes)")
    with ctx.Manager() as mgr, ProcessPoolExecutor(n, mp_context=ctx) as ex:
        barrier = mgr.Barrier(n)
        jobs = [(xtr, ytr, xte, yte, opt, s, args.epochs, args.batch, barrier) for s in range(args.seeds)]
        out = list(ex.map(_one_run, jobs))
    wall = max(t1 for _, t1, _ in out) - min(t0 for t0, _, _ in out)
    return args.seeds * args.epochs * len(ytr) / wall, [f for _, _, f in out]


def timed_fit(r: dict, opt, seed: int, args, xtr, ytr, xte, yte) -> None:
    """Train one option at one seed with --threads; append its windows/s (wall), windows per
    process-CPU-second and test macro-F1 to ``r``."""
    torch.manual_seed(seed)
    net, cfg = _net_cfg(opt, args.batch, args.epochs)
    c0 = time.process_time()
    h = fit(net, xtr, ytr, cfg, seed=seed, progress=False)
    r["cpu"].append(args.epochs * len(ytr) / (time.process_time() - c0))
    r["wps"].append(h.windows_per_s)
    r["f1"].append(metrics.macro_f1(yte, predict_logits(net, xte).argmax(1)))


def data(args):
    if args.profile:
        from rugbot import data as rdata, params
        df = rdata.frame_table(params.load(args.profile), progress=False)
    else:
        df = toy.frame_table(n_sim=args.sim_episodes, n_real=(4, 2, 6), frames=300, noise=1.0, seed=0)
    w, y = from_frame_table(df, 11), df["label"].to_numpy().astype(np.int64)
    tr = np.flatnonzero((df["split"] == "train").to_numpy())
    te = np.flatnonzero(((df["split"] == "test") & (df["domain"] == "real")).to_numpy())
    if args.train_windows and len(tr) > args.train_windows:
        tr = np.sort(np.random.default_rng(0).choice(tr, args.train_windows, replace=False))
    return w.subset(tr), y[tr], w.subset(te), y[te]


def arguments(description: str, train_windows: int) -> argparse.ArgumentParser:
    """The options of this benchmark and of benchmarks/lstm_throughput.py (the same data and runs)."""
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--threads", type=int, default=2, help="torch threads (the target is stated for 2 cores)")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--sim-episodes", type=int, default=36, help="toy data: sim episodes of 300 frames")
    ap.add_argument("--train-windows", type=int, default=train_windows)
    ap.add_argument("--profile", default=None, help="use the project's frame table of this profile instead of toy data")
    return ap


def main(argv=None):
    args = arguments(__doc__.splitlines()[0], 10_000).parse_args(argv)
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()
    xtr, ytr, xte, yte = data(args)
    print(f"data: {len(xtr)} train windows, {len(xte)} test windows, W=11, F=13, batch {args.batch}, "
          f"{args.epochs} epochs, {args.seeds} seeds, {args.threads} threads; "
          f"cpu bf16 (avx512_bf16/amx): {cpu_has_bf16()}, mkldnn: {torch.backends.mkldnn.is_available()}", flush=True)

    # Interleaved by seed (reference, then every engine configuration), so a busy machine slows all
    # of them alike; windows/s is wall-clock, cpu = windows per process-CPU-second (robust on a busy box).
    options = {"fp32": ("fp32", False, "torch", "sdpa"), "bf16": ("bf16", False, "torch", "sdpa"),
               "center": ("fp32", True, "torch", "sdpa"), "bf16+center": ("bf16", True, "torch", "sdpa"),
               # the engine options of rugbot.train, added one at a time on top of bf16+center
               "master+center": ("bf16_master", True, "torch", "sdpa"),
               "master+center+packed": ("bf16_master", True, "packed", "sdpa"),
               "master+center+packed+matmul": ("bf16_master", True, "packed", "matmul"),
               # dropout drawn, applied and recomputed in one C pass, with the matmul attention: the
               # paper profile's path before attention: fused, in each precision
               "bf16_master matmul-attention": ("bf16_master", True, "fused", "matmul"),
               "fp32 matmul-attention": ("fp32", True, "fused", "matmul"),
               # the paper profile's path: the attention core in C too, in each precision; precision:
               # auto picks bf16_master where the CPU has native bf16 (avx512_bf16 / AMX), else fp32
               # (bf16 is emulated there): that one is "fast"
               "fast bf16_master": ("bf16_master", True, "fused", "fused"),
               "fast fp32": ("fp32", True, "fused", "fused")}
    auto = resolve_precision('auto', 'cpu')
    fast, before = f"fast {auto}", f"{auto} matmul-attention"
    res = {n: {"wps": [], "cpu": [], "f1": []} for n in ["reference", *options]}
    xw = xtr.batch(np.arange(len(xtr)))                   # the reference's materialised windows
    for seed in range(args.seeds):
        c0 = time.process_time()
        res["reference"]["wps"].append(train_reference(xw, ytr, args.epochs, args.batch, seed))
        res["reference"]["cpu"].append(args.epochs * len(ytr) / (time.process_time() - c0))
        for name, opt in options.items():
            timed_fit(res[name], opt, seed, args, xtr, ytr, xte, yte)
    for r in res.values():
        r["wps"], r["cpu"] = float(np.median(r["wps"])), float(np.median(r["cpu"]))
    if args.threads > 1:          # "one run per core": the seeds run side by side, one thread each
        for name in ("fp32", "bf16+center", before, "fast bf16_master", "fast fp32"):
            wps, f1s = per_core(xtr, ytr, xte, yte, options[name], args)
            res[f"{name} per-core"] = {"wps": wps, "cpu": float("nan"), "f1": f1s}
    ref, ref_cpu = res["reference"]["wps"], res["reference"]["cpu"]
    res.pop("reference")
    print(f"reference (nn.TransformerEncoder + DataLoader over materialised windows): {ref:8,.0f} windows/s "
          f"({ref_cpu:,.0f} per CPU-s)")
    for name, r in res.items():
        print(f"engine {name:27s}: {r['wps']:8,.0f} windows/s  ratio {r['wps'] / ref:5.2f}  "
              + (f"({r['cpu']:,.0f} per CPU-s, ratio {r['cpu'] / ref_cpu:5.2f})  " if r["cpu"] == r["cpu"] else
                 f"({args.seeds} runs at once, {min(args.threads, args.seeds)} processes x 1 thread)  ") +
              f"test macro-F1 per seed {', '.join(f'{f:.3f}' for f in r['f1'])}", flush=True)

    base = res["fp32"]["f1"]
    for name, r in res.items():
        spread = max(np.ptp(base), np.ptp(r["f1"]), 0.01)
        r["delta"] = float(np.mean(r["f1"]) - np.mean(base))
        r["match"] = abs(r["delta"]) <= spread
        if name != "fp32":
            print(f"parity {name:27s}: mean F1 {np.mean(r['f1']):.3f} vs fp32 {np.mean(base):.3f} "
                  f"(delta {r['delta']:+.3f}, tolerance {spread:.3f}): {'matches' if r['match'] else 'DOES NOT MATCH'}")
    best = max((n for n in res if res[n]["match"]), key=lambda n: res[n]["wps"])
    total = time.perf_counter() - t_start
    print(f"best matching option: {best}; total {total:.0f} s")
    tag = lambda n: n.replace("+", "_").replace(" per-core", "_percore").replace(" ", "_")   # noqa: E731
    parity = " ".join(f"parity_{tag(n)}={'yes' if r['match'] else 'no'}" for n, r in res.items() if n != "fp32")
    f1 = " ".join(f"f1_{tag(n)}={np.mean(r['f1']):.3f}" for n, r in res.items())
    percore = f"fp32_percore_ratio={res['fp32 per-core']['wps'] / ref:.2f} " if "fp32 per-core" in res else ""
    # the engine's fast path against today's bf16 + centre path: one run per core, all cores (the
    # way the grid trains), and per process-CPU-second of a single run
    # (and against fp32 + centre, the same function without any engine option, for hosts where
    # bf16 + centre is emulated and so a weak baseline)
    if f"{fast} per-core" in res:
        vs = res[f"{fast} per-core"]["wps"] / res["bf16+center per-core"]["wps"]
        vs_matmul = res[f"{fast} per-core"]["wps"] / res[f"{before} per-core"]["wps"]
    else:
        vs = res[fast]["wps"] / res["bf16+center"]["wps"]
        vs_matmul = res[fast]["wps"] / res[before]["wps"]
    # and against the same path with the matmul attention (what attention: fused replaced)
    vs_matmul_cpu = res[fast]["cpu"] / res[before]["cpu"]
    vs_cpu = res[fast]["cpu"] / res["bf16+center"]["cpu"]
    vs_center = res[fast]["wps"] / res["center"]["wps"]
    print(f"fast path ({fast}, what precision: auto picks here) vs bf16+center: {vs:.2f}x in total (one run per "
          f"core), {vs_cpu:.2f}x per CPU-second of one run; vs fp32+center {vs_center:.2f}x (one run, 2 threads)")
    print(f"fast path vs the same with matmul attention ({before}): {vs_matmul:.2f}x in total, "
          f"{vs_matmul_cpu:.2f}x per CPU-second of one run")
    percore += (f"fast={fast.replace(' ', '_')} vs_bf16_centre={vs:.2f} vs_bf16_centre_cpu={vs_cpu:.2f} "
                f"vs_fp32_centre={vs_center:.2f} vs_matmul_attention={vs_matmul:.2f} "
                f"vs_matmul_attention_cpu={vs_matmul_cpu:.2f} ")
    print(f"RESULT train_throughput {res[best]['wps']:.0f} windows/s ratio={res[best]['wps'] / ref:.2f} "
          f"fp32_ratio={res['fp32']['wps'] / ref:.2f} best={best.replace(' ', '_')} reference={ref:.0f} {percore}"
          f"fp32_cpu_ratio={res['fp32']['cpu'] / ref_cpu:.2f} {parity} {f1} threads={args.threads} seconds={total:.0f}")

if __name__ == "__main__":
    main()

"""Where a Transformer training step of the paper profile goes: ``torch.profiler`` around ``rugbot.train.fit``.

The model and engine options are the paper profile's Transformer as a run spec resolves them
(``params.load("paper")``, :func:`rugbot.models.hyper_params`, :func:`rugbot.engine.config.resolve`
-- what ``runs.make_spec(...)`` stores), trained by the project's own loop (:func:`rugbot.train.fit`:
the gather, forward, weighted loss, backward, Adam and the moving average of every step) on one
torch thread, as each run of the paper's pool trains, on random windows of the paper's shapes
(W = 11, 13 features, batch 512). No evaluation runs (no validation data is given).

It trains three times, after a short warm-up: once unprofiled (the ms per step in the last line),
once under the profiler (the table: self CPU time by category), and one step with shapes recorded
for the reference. Categories, each event's self time by the first rule that matches:

* optimizer: inside ``Optimizer.step`` / ``zero_grad`` (Adam; its ``lerp_`` included);
* averaging: ``lerp`` outside the optimizer (the moving average, rugbot.engine.averaging);
* attention: inside the project's attention functions (``_FusedAttention``, the matmul core's
  head split and merge) or SDPA and softmax;
* dropout: inside the dropout functions (fused, packed) or torch's dropout;
* matmul: ``aten::mm`` / ``addmm`` / ``bmm`` / ``matmul`` / ``linear`` and what they call;
* layernorm: LayerNorm forward and backward;
* elementwise: copies, adds, multiplies, sums, fills, casts and the like;
* other: everything else (the gather of windows, the loss, views, autograd bookkeeping).

"outside ops" is the profiled wall of the steps minus the total self CPU: Python between ops.

The reference in the same run: the matrix products alone. Every ``F.linear`` of one training
step is recorded with its shapes (a ``TorchFunctionMode``); each is timed alone on tensors of its
shapes in the step's dtype, forward (``addmm``) and backward (``mm`` for the input's gradient
when the input needs one, ``mm`` for the weight's), and summed: the GEMM-only floor of a step.
The FLOPs of the step are those products' (2 M K N each); the attention core's scores and
values (about 0.1 GFLOP of the paper's 5.9) are left out of both.

    .venv/bin/python benchmarks/profile_step.py                 # ~1 min on 2 cores (AMD EPYC, fp32)
    .venv/bin/python benchmarks/profile_step.py --precision bf16_master --steps 20

The last line is ``RESULT profile_step <ms> ms/step matmul_share=<share of self CPU>
gemm_floor_ms=<ms> ratio=<step / floor> ... host=<cpu flags> precision=<resolved>``.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from collections import defaultdict

import numpy as np
import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode
from torch.profiler import ProfilerActivity, profile

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from rugbot import models, native, params  # noqa: E402
from rugbot.engine.config import resolve  # noqa: E402
from rugbot.runner import machine  # noqa: E402
from rugbot.train import fit  # noqa: E402
from rugbot.windows import Windows  # noqa: E402

CATEGORIES = ("matmul", "attention", "layernorm", "dropout", "elementwise", "optimizer", "averaging", "other")
MATMUL = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::matmul", "aten::linear", "aten::addmv",
          "aten::mv", "aten::dot"}
ATTENTION_FNS = ("_FusedAttention", "_SplitHeads", "_MergeHeads", "_Bmm")
ATTENTION_OPS = {"aten::_softmax", "aten::_softmax_backward_data", "aten::softmax", "aten::scaled_dot_product_attention",
                 "aten::_scaled_dot_product_flash_attention_for_cpu",
                 "aten::_scaled_dot_product_flash_attention_for_cpu_backward", "aten::_scaled_dot_product_attention_math"}
DROPOUT_OPS = {"aten::dropout", "aten::native_dropout", "aten::native_dropout_backward", "aten::bernoulli_",
               "aten::feature_dropout"}
ELEMENTWISE = {"aten::copy_", "aten::add_", "aten::add", "aten::mul", "aten::mul_", "aten::sum", "aten::fill_",
               "aten::zero_", "aten::_to_copy", "aten::to", "aten::div", "aten::div_", "aten::sub", "aten::sub_",
               "aten::neg", "aten::clone", "aten::contiguous", "aten::relu", "aten::threshold_backward",
               "aten::where", "aten::sqrt", "aten::addcmul_", "aten::addcdiv_", "aten::maximum", "aten::clamp",
               "aten::exp", "aten::zeros", "aten::zeros_like", "aten::ones_like", "aten::expand_as"}
LERP = {"aten::lerp_", "aten::lerp", "aten::_foreach_lerp_", "aten::_foreach_lerp"}


def _is_dropout_fn(name: str) -> bool:
    return "Dropout" in name and name.startswith(("_Fused", "_Packed"))


def category(ev) -> str:
    """The category of one profiler event's self time (the rules of the module docstring)."""
    chain, e = [], ev
    while e is not None:
        chain.append(e.name)
        e = e.cpu_parent
    if any(n.startswith("Optimizer.") for n in chain):
        return "optimizer"
    if ev.name in LERP:
        return "averaging"
    for n in chain:                                   # the innermost enclosing function or op decides
        if n.startswith(ATTENTION_FNS) or n in ATTENTION_OPS:
            return "attention"
        if _is_dropout_fn(n) or n in DROPOUT_OPS:
            return "dropout"
        if n in MATMUL:
            return "matmul"
        if "layer_norm" in n:
            return "layernorm"
    return "elementwise" if ev.name in ELEMENTWISE else "other"


class _Linears(TorchFunctionMode):
    """Records every ``F.linear`` call: (M, K, N, input needs a gradient, has bias)."""

    def __init__(self):
        super().__init__()
        self.calls: list[tuple[int, int, int, bool, bool]] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is F.linear:
            x, w = args[0], args[1]
            b = args[2] if len(args) > 2 else kwargs.get("bias")
            self.calls.append((int(np.prod(x.shape[:-1])), int(x.shape[-1]), int(w.shape[0]), bool(x.requires_grad),
                               b is not None))
        return func(*args, **kwargs)


def random_windows(n: int, width: int, n_features: int, seed: int = 0) -> tuple[Windows, np.ndarray]:
    """``n`` windows of ``width`` consecutive frames of a random (frames, features) table, and labels (every class)."""
    rng = np.random.default_rng(seed)
    frames = max(4 * n, 1000)
    feat = rng.standard_normal((frames, n_features)).astype(np.float32)
    centre = rng.integers(0, frames, n)
    k = width // 2
    idx = np.clip(centre[:, None] + np.arange(-k, k + 1)[None, :], 0, frames - 1).astype(np.int64)
    y = np.arange(n) % 7
    rng.shuffle(y)
    return Windows(feat, idx), y


def _time(fn, repeat: int) -> float:
    """Median seconds of ``fn()`` over ``repeat`` calls, after one warm call."""
    fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def gemm_floor(calls, dtype: torch.dtype, repeat: int) -> tuple[float, float]:
    """(seconds, FLOPs) of the products of ``calls`` alone, forward and backward, in ``dtype``."""
    total_s = flops = 0.0
    cache: dict[tuple, float] = {}
    for M, K, N, x_grad, bias in calls:
        key = (M, K, N, x_grad, bias)
        if key not in cache:
            g = torch.Generator().manual_seed(0)
            x = torch.randn(M, K, generator=g).to(dtype)
            w = torch.randn(N, K, generator=g).to(dtype)
            b = torch.randn(N, generator=g).to(dtype) if bias else None
            dy = torch.randn(M, N, generator=g).to(dtype)
            s = _time(lambda: F.linear(x, w, b), repeat)            # forward: addmm(b, x, w^T)
            s += _time(lambda: torch.mm(dy.t(), x), repeat)          # dW = dY^T x
            if x_grad:
                s += _time(lambda: torch.mm(dy, w), repeat)         # dX = dY W
            cache[key] = s
        total_s += cache[key]
        flops += 2.0 * M * K * N * (3 if x_grad else 2)
    return total_s, flops


def host_flags() -> str:
    flags = set(machine().get("cpu_flags", []))
    keep = [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile") if f in flags]
    return "+".join(keep) or "none"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40, help="training steps profiled (and timed unprofiled)")
    ap.add_argument("--batch", type=int, default=None, help="windows a step (default: the paper profile's, 512)")
    ap.add_argument("--precision", default=None, help="fp32 | bf16 | bf16_master | auto (default: the paper profile's, resolved)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the pool trains each run on one)")
    ap.add_argument("--repeat", type=int, default=15, help="timings of each product alone (median)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()

    p = params.load("paper")
    train = p.train.model_copy(update={k: v for k, v in (("batch_size", args.batch), ("precision", args.precision))
                                       if v is not None})
    cfg = dataclasses.replace(resolve(train, "transformer"), epochs=1)
    hyper = models.hyper_params("transformer", p)
    clf = models.build("transformer", hyper, cfg, seed=0, progress=False)
    width, n_feat, B = hyper["width"], 13, cfg.batch_size
    info = machine()
    print(f"host: {info.get('cpu_model', '?')}, {info.get('cpus')} cpus, flags {host_flags()}; torch {torch.__version__}, "
          f"{args.threads} thread(s); native kernels: {native.available()}")
    print(f"paper profile Transformer: {hyper}; engine {cfg.key()}; W={width}, F={n_feat}, batch {B}, {args.steps} steps")

    def train_steps(steps: int, prof=None) -> float:
        """Wall seconds of ``steps`` steps of fit (a fresh model, seed 0)."""
        w, y = random_windows(steps * B, width, n_feat)
        torch.manual_seed(0)
        net = clf.build(n_feat)
        t0 = time.perf_counter()
        if prof is None:
            fit(net, w, y, cfg, seed=0, progress=False)
        else:
            with prof:
                fit(net, w, y, cfg, seed=0, progress=False)
        return time.perf_counter() - t0

    train_steps(3)                                            # warm-up: kernels, allocator, the C library
    wall = train_steps(args.steps)
    step_ms = 1e3 * wall / args.steps
    prof = profile(activities=[ProfilerActivity.CPU])
    wall_prof = train_steps(args.steps, prof)

    by_cat, by_op = defaultdict(float), defaultdict(lambda: defaultdict(float))
    for ev in prof.events():
        c = category(ev)
        by_cat[c] += ev.self_cpu_time_total
        by_op[c][ev.name] += ev.self_cpu_time_total
    total_us = sum(by_cat.values())
    outside_us = max(1e6 * wall_prof - total_us, 0.0)
    per = lambda us: us / 1e3 / args.steps                   # noqa: E731  ms a step

    # the reference: one step's linears, each product timed alone
    w1, y1 = random_windows(B, width, n_feat, seed=1)
    torch.manual_seed(0)
    rec = _Linears()
    with rec:
        fit(clf.build(n_feat), w1, y1, cfg, seed=0, progress=False)
    dtype = torch.float32 if cfg.precision == "fp32" else torch.bfloat16
    floor_s, flops = gemm_floor(rec.calls, dtype, args.repeat)
    floor_ms = 1e3 * floor_s

    print(f"\nunprofiled: {step_ms:.1f} ms a step; profiled: {1e3 * wall_prof / args.steps:.1f} ms a step, "
          f"self CPU {per(total_us):.1f} ms a step in ops")
    print(f"\n{'category':12s} {'ms/step':>8s} {'share':>7s}   largest ops (ms/step)")
    for c in CATEGORIES:
        ops = sorted(by_op[c].items(), key=lambda kv: -kv[1])[:4]
        print(f"{c:12s} {per(by_cat[c]):8.2f} {by_cat[c] / total_us:7.1%}   "
              + ", ".join(f"{n} {per(t):.2f}" for n, t in ops if per(t) >= 0.005))
    print(f"{'(total)':12s} {per(total_us):8.2f} {1:7.1%}")
    print(f"{'outside ops':12s} {per(outside_us):8.2f}          (profiled wall minus self CPU: Python between ops)")

    mm_ms = per(by_op["matmul"].get("aten::mm", 0.0) + by_op["matmul"].get("aten::addmm", 0.0))
    gflop = flops / 1e9
    print(f"\nreference: the {len(rec.calls)} linear products of a step alone ({dtype}, fwd + bwd, "
          f"{gflop:.2f} GFLOP): {floor_ms:.1f} ms = {gflop / floor_s:.0f} GFLOP/s")
    print("  M x K x N: " + ", ".join(f"{M}x{K}x{N}" + ("" if xg else " (no input gradient)") for M, K, N, xg, _ in rec.calls))
    print(f"the step: {step_ms:.1f} ms = {gflop / step_ms * 1e3:.0f} GFLOP/s ({step_ms / floor_ms:.2f}x the floor); "
          f"in the profile, aten::mm + addmm took {mm_ms:.1f} ms a step = {gflop / mm_ms * 1e3:.0f} GFLOP/s")
    share = by_cat["matmul"] / total_us
    print(f"total {time.perf_counter() - t_start:.0f} s")
    print(f"RESULT profile_step {step_ms:.1f} ms/step matmul_share={share:.3f} gemm_floor_ms={floor_ms:.1f} "
          f"ratio={step_ms / floor_ms:.2f} gflops_step={gflop / step_ms * 1e3:.0f} gflops_floor={gflop / floor_s:.0f} "
          f"gflop={gflop:.2f} batch={B} steps={args.steps} threads={args.threads} host={host_flags()} "
          f"precision={cfg.precision}")


if __name__ == "__main__":
    main()

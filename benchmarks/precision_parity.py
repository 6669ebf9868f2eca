"""Speed options at full scale: the profile's Transformer against the paper's fp32 path, all seeds.

``benchmarks/train_throughput.py`` measures the engine's speed options on small data. This one
asks the question that matters for the committed paper run: at the profile's scale, does the
mixed Transformer trained with the profile's options (``params/paper.yaml``: precision auto, the
centre-token-only last layer, fused dropout masks, matmul attention) score like the paper's exact
path (fp32, full last layer, torch's dropout, SDPA), and how
much faster is it? Both are trained for every seed of ``train.seeds`` through the run store, so
runs already there (the paper run's, an earlier fp32 notebook run) are read, not retrained; the
reported seconds are each run's own measured training wall time (``RunResult.wall_s``).

Parity holds when the two seed means differ by no more than the larger of the two seed ranges
(at least 0.01), the same criterion as the small-data benchmark.

    .venv/bin/python benchmarks/precision_parity.py                    # paper profile
    .venv/bin/python benchmarks/precision_parity.py --profile quick --workers 1
    .venv/bin/python benchmarks/precision_parity.py --baseline packed     # one option against the runs it replaces
    .venv/bin/python benchmarks/precision_parity.py --baseline attention=sdpa   # any one speed option

The last line is ``RESULT precision_parity <speed-up> x fast_mean=... faithful_mean=... parity=yes|no``.
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from rugbot import data, params as params_mod, runs  # noqa: E402
from rugbot.engine.config import resolve  # noqa: E402


def faithful(p: params_mod.Params) -> params_mod.Params:
    """The same profile on the paper's exact training path."""
    return p.model_copy(update={"train": p.train.model_copy(update=params_mod.faithful_train())})


def tag(q: params_mod.Params) -> str:
    t = q.train
    cfg = resolve(t, "transformer", models=q.models, width=q.windows.width)   # what auto is on this machine
    prec, attention = cfg.precision, cfg.attention
    return "+".join([prec] + (["centre"] if t.center_token_only else [])
                    + ([t.dropout_masks] if t.dropout_masks != "torch" else [])
                    + ([f"{attention}-attention" if attention == "fused" else attention] if attention != "sdpa" else []))


def baseline(profile: str, p: params_mod.Params, name: str) -> params_mod.Params:
    """What the profile is compared with: ``faithful`` (the paper's path), ``packed`` (the profile
    with dropout_masks: packed), or ``KEY=VALUE`` (the profile with one speed option of ``train``
    at another value, validated like a params file)."""
    if name == "faithful":
        return faithful(p)
    key, value = ("dropout_masks", "packed") if name == "packed" else name.partition("=")[::2]
    if key not in params_mod.SPEED_OPTIONS or not value:
        sys.exit(f"--baseline {name}: not faithful, packed or KEY=VALUE with KEY one of {', '.join(params_mod.SPEED_OPTIONS)}")
    try:
        return params_mod.load(profile, overrides={f"train.{key}": value})
    except params_mod.ParamsError as e:
        sys.exit(f"--baseline {name}: {e}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--workers", type=int, default=None, help="default: experiments.workers of the profile")
    ap.add_argument("--baseline", default="faithful",
                    help="faithful: the paper's fp32 path; packed: the profile with dropout_masks: packed (the "
                         "previous paper-profile path); KEY=VALUE: the profile with one speed option at another "
                         "value (e.g. attention=sdpa), to check one new option against the runs it replaces")
    args = ap.parse_args()

    p = params_mod.load(args.profile)
    workers = args.workers or p.experiments.workers
    base = baseline(args.profile, p, args.baseline)          # bad input is refused before any data is made
    ft = data.frame_table(p, progress=False)
    configs = {"profile": p, "faithful": base}
    tags = {name: tag(q) for name, q in configs.items()}
    if tags["profile"] == tags["faithful"]:
        sys.exit(f"profile {args.profile} already trains on the faithful path ({tags['faithful']}); nothing to compare")

    specs = {(name, s): runs.make_spec(q, ft, "transformer", "mixed", seed=s)
             for name, q in configs.items() for s in p.train.seeds}
    results = dict(zip(specs, runs.run_many(list(specs.values()), ft, workers=workers, progress=True)))

    f1, secs = {}, {}
    for name in configs:
        f1[name] = np.array([results[(name, s)].macro_f1 for s in p.train.seeds])
        secs[name] = np.array([results[(name, s)].wall_s for s in p.train.seeds])
        for s in p.train.seeds:
            r = results[(name, s)]
            lo, hi = r.ci(p.train.bootstrap)
            print(f"{tags[name]:12s} seed {s}: test macro-F1 {r.macro_f1:.3f} [{lo:.3f}-{hi:.3f}]  "
                  f"train {r.wall_s:7.0f} s  {'(from the run store)' if r.cached else '(trained now)'}")
    spread = max(np.ptp(f1["profile"]), np.ptp(f1["faithful"]), 0.01)
    diff = f1["profile"].mean() - f1["faithful"].mean()
    parity = abs(diff) <= spread
    speed = secs["faithful"].mean() / secs["profile"].mean()
    for name in configs:
        print(f"{tags[name]:12s} mean {f1[name].mean():.3f} range {f1[name].min():.3f}-{f1[name].max():.3f} "
              f"mean train {secs[name].mean():.0f} s")
    print(f"RESULT precision_parity {speed:.2f} x fast={tags['profile']} faithful={tags['faithful']} "
          f"fast_mean={f1['profile'].mean():.3f} faithful_mean={f1['faithful'].mean():.3f} diff={diff:+.3f} "
          f"allowed={spread:.3f} parity={'yes' if parity else 'no'} seeds={len(p.train.seeds)} profile={args.profile}")


if __name__ == "__main__":
    main()

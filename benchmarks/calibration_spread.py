"""How far the ``auto`` kernels' timings move between calibrations of one host, and which kernel each
rule picks from them: ``rugbot.engine.calibration.pick`` (the paper's kernel unless the fastest is
more than MARGIN = 25 % faster, then the fastest) against the rule it replaced (the reference: the
first candidate, in the order of preference, within 5 % of the fastest), on the same times.

A rule keeps a host's choice only if its threshold lies outside the range over which the ratio of
the kernels' times moves from one calibration to the next; otherwise a fresh clone draws its kernel
by the hour, and the kernels' roundings differ (Table 2's LSTM moved 0.702 -> 0.582 when its kernel
changed, ``CHANGELOG.md``).

    .venv/bin/python benchmarks/calibration_spread.py              # 5 calibrations now, each in an empty cache
    .venv/bin/python benchmarks/calibration_spread.py --history    # every committed paper run's calibration
    .venv/bin/python benchmarks/calibration_spread.py --networks 8 # the LSTM's step time over 8 networks a kernel

``--history`` reads ``figures/MANIFEST.json`` at every commit that changed it (``git show``), keeps
the runs of this CPU model name, and groups them by the CPU's flags (hashed, as the calibration's
cache key has them: two hosts of one model name can differ) and precision. Without it, it measures
``--runs`` calibrations at the paper profile's shapes and precision, one after another in this
process, each into a new empty cache as a fresh clone's first run does. The last line is ``RESULT calibration_spread <source> runs=<n>``
then, per option, ``n`` (the runs that timed it), each candidate's time over the fastest
candidate's (min-max over those runs) and
how often each kernel was picked, by ``pick`` and (``vs_``) by the reference rule. ``--networks``
instead prints ``RESULT calibration_spread networks=<n> ... fused=<range of per-network medians>
spread=<max/min> vs_torch=<the same for torch's kernel>``.
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import subprocess
import sys
import tempfile

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from rugbot.engine import calibration  # noqa: E402

ROOT = os.path.join(os.path.dirname(__file__), "..")


def reference(seconds: dict, cands: tuple[str, ...], margin: float = 0.05) -> str:
    """The rule of ``6655ed9`` to this change: the first of ``cands`` whose median is within ``margin`` of the fastest."""
    timed = {c: seconds[c] for c in cands if seconds.get(c) is not None}
    best = min(timed.values())
    return next(c for c in cands if c in timed and timed[c] <= best * (1 + margin))


def history(cpu_model: str) -> list[dict]:
    """Per committed paper run of ``cpu_model``: {commit, flags, precision, option: {candidate: seconds}}."""
    git = ["git", "-C", ROOT]
    commits = subprocess.run(git + ["log", "--format=%h", "--", "figures/MANIFEST.json"],
                             capture_output=True, text=True, check=True).stdout.split()
    out, seen = [], set()
    for c in reversed(commits):        # oldest first: a run's MANIFEST carried over later is named by the commit that landed it
        shown = subprocess.run(git + ["show", f"{c}:figures/MANIFEST.json"], capture_output=True, text=True)
        try:
            cal = json.loads(shown.stdout).get("calibration") or {}
        except ValueError:
            continue
        run, when = {}, []
        for option, rec in cal.items():
            key, secs = rec.get("key") or {}, rec.get("seconds") or {}
            if key.get("cpu_model") == cpu_model and secs and all(secs.values()):
                run[option] = secs
                run["precision"], run["flags"] = key.get("precision"), key.get("cpu_flags")
                when.append(rec.get("measured"))
        if any(o in run for o in calibration.OPTIONS) and tuple(when) not in seen:   # a commit that only carried a run's MANIFEST over: once
            seen.add(tuple(when))
            out.append(dict(run, commit=c))
    return out[::-1]


@contextlib.contextmanager
def _empty_cache():
    """A new empty ``RUGBOT_CACHE`` and no remembered choice, as a fresh clone's first run has;
    the caller's cache setting back afterwards."""
    before = os.environ.get("RUGBOT_CACHE")
    with tempfile.TemporaryDirectory(prefix="calspread-") as d:
        os.environ["RUGBOT_CACHE"] = d
        calibration.reset()
        try:
            yield
        finally:
            calibration.reset()
            if before is None:
                os.environ.pop("RUGBOT_CACHE", None)
            else:
                os.environ["RUGBOT_CACHE"] = before


def networks(n: int, steps: int) -> str:
    """The LSTM's step time per network: ``n`` networks of each kernel built one after another at
    the paper's shapes and precision (as the calibration builds them, :func:`calibration._step`),
    each timed over ``steps`` steps after one warm-up, on one thread. Returns the RESULT fields:
    the per-network medians' range for each kernel and its max/min (torch's is the reference)."""
    sys.path.insert(0, os.path.dirname(__file__))
    from profile_step import _time           # median of timed calls after one warm-up (imports torch: only here)

    from rugbot import params
    from rugbot.engine.config import resolve
    p = params.load("paper")
    precision = resolve(p.train, "lstm", cuda_available=False, models=p.models, width=p.windows.width).precision
    shapes = calibration.Shapes.of(p.train, p.models, p.windows.width)
    medians: dict[str, list[float]] = {"torch": [], "fused": []}
    with _empty_cache(), calibration._one_thread():          # the C kernels built into a throwaway cache
        for i in range(n):
            for kernel, got in medians.items():
                got.append(_time(calibration._step("lstm_kernel", kernel, precision, shapes), steps))
            print(f"network {i + 1}/{n}: " + "  ".join(f"{k} {_ms(v[-1])} ms" for k, v in medians.items()), flush=True)
    def spread(v: list[float]) -> str:
        return f"{_ms(min(v))}-{_ms(max(v))}ms spread={max(v) / min(v):.2f}"
    return f"networks={n} steps={steps} precision={precision} fused={spread(medians['fused'])} vs_torch={spread(medians['torch'])}"


def measured(runs: int) -> list[dict]:
    """``runs`` calibrations now at the paper profile's shapes, each into a new empty cache."""
    from rugbot import params
    p = params.load("paper", overrides={"train.attention": "auto", "train.lstm_kernel": "auto"})
    out = []
    for i in range(runs):
        with _empty_cache():
            rec = calibration.manifest_record(p)
        run = {o: r["seconds"] for o, r in rec.items() if r.get("seconds")}
        key = next(iter(rec.values()))["key"]
        out.append(dict(run, commit=f"now#{i + 1}", precision=key["precision"], flags=key["cpu_flags"]))
        print(f"calibration {i + 1}/{runs}: " + "  ".join(
            f"{o}: " + ", ".join(f"{c} {_ms(s)} ms" for c, s in run[o].items()) for o in calibration.OPTIONS if o in run),
            flush=True)
    return out


def _ms(s: float | None) -> str:
    return "-" if s is None else f"{s * 1e3:.1f}"


def _order(option: str, seconds: dict) -> tuple[str, ...]:
    """The candidates timed, in the calibration's order of preference (the paper's kernel first)."""
    return tuple(c for c in calibration.CANDIDATES[option] if c in seconds)


def summary(runs: list[dict]) -> tuple[str, list[str]]:
    """The RESULT fields and one table row per run."""
    fields, rows = [], []
    for r in runs:
        rows.append(f"{r['commit']:>10} " + "  ".join(
            f"{o}: " + " ".join(f"{c}={_ms(r[o][c])}" for c in _order(o, r[o]))
            + f" -> {calibration.pick(r[o], _order(o, r[o]))} (reference: {reference(r[o], _order(o, r[o]))})"
            for o in calibration.OPTIONS if o in r))
    for option in calibration.OPTIONS:
        have = [r[option] for r in runs if option in r]
        if not have:
            continue
        cands = [c for c in calibration.CANDIDATES[option] if all(s.get(c) for s in have)]   # timed in every run
        ratios = collections.defaultdict(list)
        for s in have:
            best = min(s[c] for c in cands)
            for c in cands:
                ratios[c].append(s[c] / best)
        picks = collections.Counter(calibration.pick(s, tuple(cands)) for s in have)
        ref = collections.Counter(reference(s, tuple(cands)) for s in have)
        fields.append(f"{option} n={len(have)} " + " ".join(f"{c}={min(v):.2f}-{max(v):.2f}" for c, v in ratios.items())
                      + " picks=" + ",".join(f"{c}:{n}" for c, n in sorted(picks.items()))
                      + " vs_reference=" + ",".join(f"{c}:{n}" for c, n in sorted(ref.items())))
    return " ".join(fields), rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--history", action="store_true", help="the committed paper runs' calibrations, not new ones")
    ap.add_argument("--runs", type=int, default=5, help="calibrations to measure now (default 5)")
    ap.add_argument("--networks", type=int, default=0,
                    help="instead: time the LSTM's kernels over this many networks each (how a kernel's speed moves between networks)")
    ap.add_argument("--steps", type=int, default=8, help="with --networks: timed steps a network (default 8)")
    args = ap.parse_args(argv)
    if args.networks:
        print(f"\nRESULT calibration_spread {networks(args.networks, args.steps)}")
        return
    model = calibration._cpu()[0]
    runs = history(model) if args.history else measured(args.runs)
    if not runs:
        sys.exit(f"calibration_spread: no committed paper run's MANIFEST.json names this CPU ({model})")
    here = calibration._cpu()[1]
    print(f"host: {model}, flags {here[:8]}; pick's MARGIN {calibration.MARGIN:g}; the reference rule's margin 0.05")
    groups = collections.defaultdict(list)
    for r in runs:
        groups[(r["flags"], r["precision"])].append(r)
    line = ""
    for (flags, precision), group in groups.items():
        fields, rows = summary(group)
        print(f"\nflags {str(flags)[:8]}{' (this host)' if flags == here else ''}, {precision}, {len(group)} runs "
              "(ms a step, then pick's choice and the reference rule's):")
        print("\n".join(rows))
        line += f" flags={str(flags)[:8]} precision={precision} runs={len(group)} {fields}"
    print(f"\nRESULT calibration_spread {'history' if args.history else 'measured'}{line}")


if __name__ == "__main__":
    main()

"""Closed-loop episode cost against open loop (issue 32's budget: about 1.5x at most).

    .venv/bin/python benchmarks/closed_loop_throughput.py [--profile paper] [--episodes 6]

On the same seeded test episodes (faults drawn as notebook 11 draws them), in one process with one
torch thread, as notebook 11's workers run:
* the scripted episode (``rugbot.sim.episode.simulate``): the simulator's own whole-episode rollout;
* open loop (``rugbot.closed_loop.OpenLoop``): the same robot executed one instance at a time;
* classifier supervisors: the mixed Transformer through the causal FSM filter, and the windowed
  LogReg raw, both on the robot's features -- the stored runs of the profile when they are in the
  run store, otherwise the same architecture randomly initialised through the same loading code
  (prediction costs the same whatever the weights).
The RESULT value is the Transformer supervisor's seconds per episode over open loop's.
"""
from __future__ import annotations

import argparse
import io
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rugbot.gl import headless  # noqa: E402

headless()

import torch  # noqa: E402

from rugbot import beyond, closed_loop as C, data, models, params as P, runs  # noqa: E402
from rugbot.engine.config import resolve  # noqa: E402
from rugbot.sim import episode as E  # noqa: E402


def supervisor(p, ft, decoder, model: str, filtered: bool):
    spec = runs.make_spec(p, ft, model, "mixed", "full")
    r = runs.load(spec)
    if r is not None:
        return C.from_run(r, "robot", p, decoder if filtered else None, threshold=0.5), "stored"
    m = models.build(model, models.hyper_params(model, p), resolve(p.train, model) if model in models.NEURAL else None,
                     seed=0, progress=False)
    if model in models.NEURAL:            # random weights, loaded as a stored run's are
        buf = io.BytesIO()
        torch.save(m.build(13).state_dict(), buf)
        m = m.load_state_bytes(buf.getvalue(), 13)
    else:
        table = ft[ft["split"] == "train"].head(20_000)
        from rugbot.windows import from_frame_table
        m.fit(from_frame_table(table, spec.width), table["label"].to_numpy())
    sup = C.Classifier(m, spec.width, "full", f"{model} ({'FSM' if filtered else 'raw'}, untrained)",
                       decoder if filtered else None, 0.5, p.closed_loop.wait_frames)
    return sup, "random weights" if model in models.NEURAL else "fitted here"


def timed(fn, episodes):
    out, t0 = [], time.perf_counter()
    for i in episodes:
        out.append(fn(i))
    return time.perf_counter() - t0, out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--episodes", type=int, default=6)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    p = P.load(a.profile)
    ft = data.frame_table(p, progress=False)
    decoder = beyond.fit_decoder(ft)
    ctx = C.context(p)
    eps = range(a.episodes)
    C.run_episode(ctx, 0, C.OpenLoop())                       # warm the IK cache
    t_script, scripted = timed(lambda i: E.simulate(ctx, i, 0), eps)
    t_open, opened = timed(lambda i: C.run_episode(ctx, i, C.OpenLoop()), eps)
    f_open = sum(r.frames for r in opened)
    print(f"scripted episode: {t_script / a.episodes:.3f} s/episode ({sum(len(e.table) for e in scripted) / t_script:,.0f} frames/s)")
    print(f"open loop:        {t_open / a.episodes:.3f} s/episode ({f_open / t_open:,.0f} frames/s)")
    ratio = {}
    for model, filtered in (("transformer", True), ("logreg_window", False)):
        sup, source = supervisor(p, ft, decoder, model, filtered)
        C.run_episode(ctx, 0, sup)                            # first call: model warm-up
        t, res = timed(lambda i: C.run_episode(ctx, i, sup), eps)
        f = sum(r.frames for r in res)
        ratio[model] = t / t_open
        print(f"{sup.name} [{source}]: {t / a.episodes:.3f} s/episode ({f / t:,.0f} frames/s; {f / f_open:.2f}x open loop's "
              f"frames) = {t / t_open:.2f}x open loop per episode, {(t / f) / (t_open / f_open):.2f}x per frame")
    print(f"RESULT closed_loop_throughput {ratio['transformer']:.2f}x open_loop_s={t_open / a.episodes:.3f} "
          f"scripted_s={t_script / a.episodes:.3f} logreg_window_ratio={ratio['logreg_window']:.2f} "
          f"episodes={a.episodes} profile={a.profile}")


if __name__ == "__main__":
    main()

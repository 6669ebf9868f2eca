"""Synthetic-episode throughput: recorded frames per second, beside the bare ``mj_step`` rate.

    .venv/bin/python benchmarks/sim_throughput.py [--profile paper] [--episodes 24] [--workers 2]

Three numbers from the same model in the same run:
* the bare ``mj_step`` rate (a Python loop of ``mujoco.mj_step`` with constant controls): the
  reference the generator is measured against;
* one process: episodes simulated and recorded back to back (planning, splines, rollout,
  features, validation), in frames/s and in physics steps/s;
* the generator as the dataset runs it (``rugbot.sim.table.generate``) on ``--workers``
  processes, pool start-up included -- the RESULT value.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rugbot.gl import headless  # noqa: E402

headless()   # before mujoco is imported

import mujoco  # noqa: E402

from rugbot import params as P  # noqa: E402
from rugbot.sim import table as D  # noqa: E402
from rugbot.sim import episode as E  # noqa: E402


def bare_step_rate(model, seconds=2.0) -> float:
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(1000):
            mujoco.mj_step(model, d)
        n += 1000
    return n / (time.perf_counter() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--episodes", type=int, default=24, help="episodes for the pooled measurement")
    ap.add_argument("--single", type=int, default=8, help="episodes for the one-process measurement")
    ap.add_argument("--workers", type=int, default=None)
    a = ap.parse_args(argv)
    p = P.load(a.profile)
    workers = a.workers or p.sim.workers
    ctx = E.Context(p)
    step_rate = bare_step_rate(ctx.scene.model)
    print(f"bare mj_step: {step_rate:,.0f} steps/s (timestep {p.sim.timestep} s, {ctx.steps_per_frame} steps/frame)")

    E.run(ctx, 0, 0)    # warm the IK cache and imports
    frames, t0 = 0, time.perf_counter()
    for i in range(a.single):
        frames += len(E.simulate(ctx, i, 0).table)
    dt = time.perf_counter() - t0
    single_fps = frames / dt
    print(f"one process: {a.single} episodes, {frames} frames in {dt:.2f} s = {single_fps:,.0f} frames/s "
          f"= {single_fps * ctx.steps_per_frame:,.0f} physics steps/s ({single_fps * ctx.steps_per_frame / step_rate:.2f} x bare)")

    q = p.model_copy(update={"sim": p.sim.model_copy(update={"episodes": a.episodes, "workers": workers})})
    old = D.IN_PROCESS_BELOW
    D.IN_PROCESS_BELOW = 0          # always use the pool here
    t0 = time.perf_counter()
    df, rep = D.generate(q, progress=False)
    dt = time.perf_counter() - t0
    D.IN_PROCESS_BELOW = old
    fps = len(df) / dt
    paper_frames = 299 * len(df) / a.episodes
    print(f"generator: {a.episodes} episodes on {workers} workers, {len(df)} frames in {dt:.2f} s "
          f"({int((~rep['accepted']).sum())} rejected attempts); a 299-episode dataset would take ~{paper_frames / fps:.0f} s")
    print(f"RESULT sim_throughput {fps:.0f} frames/s mj_step_rate={step_rate:.0f} single_process_fps={single_fps:.0f} "
          f"workers={workers} steps_per_frame={ctx.steps_per_frame} episodes={a.episodes} profile={a.profile}")


if __name__ == "__main__":
    main()

"""The closed-loop experiment: one episode under a supervisor (:func:`run_episode`), every supervisor
on the same seeded episodes (:func:`run`), the thresholds chosen on validation episodes, and the tables."""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import pandas as pd

from rugbot.closed_loop.robot import (A, EPISODE_BASE, JUDGED, VAL_BASE, Cell, ClosedLoopError, Instance,
                                      KnotLedger, draw_fault, instance_verdict)
from rugbot.closed_loop.supervisors import OpenLoop, Oracle, Supervisor, from_run, stored_run
from rugbot.params import Params
from rugbot.progress import bar
from rugbot.sim import episode as E
from rugbot.taxonomy import NAMES


# --------------------------------------------------------------------------------------- episodes
@dataclass
class EpisodeResult:
    index: int
    supervisor: str
    instances: list[Instance]
    knots_tied: int
    n_knots: int
    frames: int
    seconds: float
    cell: Cell | None = None


def context(params: Params) -> E.Context:
    """The simulator context of the closed loop: the sim at ``closed_loop.joint_noise_rad``."""
    return E.Context(closed_loop_params(params))


def closed_loop_params(params: Params) -> Params:
    return params.model_copy(update={"sim": params.sim.model_copy(update={"joint_noise_rad": params.closed_loop.joint_noise_rad})})


def placement(params: Params, episodes: int) -> pd.DataFrame:
    """Why the closed loop runs at ``closed_loop.joint_noise_rad``: open loop with no fault injected, on the
    first ``episodes`` test episodes, at that placement error and at the training data's
    ``sim.joint_noise_rad`` -- the share of the knot's instances done right and the knots tied."""
    rows = []
    for what, noise in (("closed_loop.joint_noise_rad", params.closed_loop.joint_noise_rad),
                        ("sim.joint_noise_rad (training data)", params.sim.joint_noise_rad)):
        p = params.model_copy(update={"closed_loop": params.closed_loop.model_copy(update={"joint_noise_rad": noise})})
        ctx = context(p)
        res = [run_episode(ctx, i, OpenLoop(), faults=False) for i in range(episodes)]
        judged = [i for r in res for i in r.instances if i.label in JUDGED]
        rows.append({"joint noise": what, "rad": noise, "episodes": episodes,
                     "instances done right": f"{sum(i.ok for i in judged)}/{len(judged)}",
                     "knots tied": f"{sum(r.knots_tied for r in res)}/{sum(r.n_knots for r in res)}"})
    return pd.DataFrame(rows)


def knot_of_slot(plan: list[E.Segment]) -> list[int]:
    """Which knot of the run each planned instance belongs to (-1 for ADVANCE and RESET)."""
    out, k = [], 0
    for s in plan:
        out.append(k if s.label in JUDGED else -1)
        if s.label == A.BEAT:
            k += 1
    return out


def run_episode(ctx: E.Context, index: int, sup: Supervisor, faults: bool = True, base: int = EPISODE_BASE,
                fault_plan: dict | None = None, keep_cell: bool = False, cell: Cell | None = None) -> EpisodeResult:
    """One closed-loop episode under ``sup``. ``fault_plan`` ({(slot, attempt): Fault}) replaces the
    drawn faults (tests); ``faults=False`` injects none; ``cell`` is the episode's robot when given
    (it must be episode ``index``'s, fresh)."""
    t0 = time.perf_counter()
    p, cp = ctx.params, ctx.params.closed_loop
    cell = cell if cell is not None else Cell(ctx, p, index, base)
    sup.begin_episode(cell)
    plan = cell.plan
    knots = knot_of_slot(plan)
    n_knots = max(knots) + 1
    ledgers = [KnotLedger() for _ in range(n_knots)]
    attempts = [0] * len(plan)
    out: list[Instance] = []
    slot = 0
    while slot < len(plan):
        seg = plan[slot] if attempts[slot] == 0 else cell.redo_segment(plan[slot])
        if fault_plan is not None:
            fault = fault_plan.get((slot, attempts[slot]))
        else:
            fault = draw_fault(p, index, slot, attempts[slot], seg.label, base) if faults else None
        if fault is not None and fault.kind == "loop_miss":
            side = 1.0 if seg.label == A.LOOP_R else -1.0
            seg = replace(seg, shift_m=side * cp.loop_miss_m)
        judged = seg.label in JUDGED
        inst = Instance(slot, seg.label, seg.pair, knots[slot], attempts[slot], cell.n, 0, fault, 0)
        sup.begin(inst)
        inst.motion_end, inst.onset = cell.execute(seg, fault)
        redo, end = sup.judge(cell, inst) if judged else (False, inst.motion_end - 1)
        inst.end = end
        cell.commit(end)
        inst.ok, inst.why, inst.dropped = instance_verdict(cell, inst)
        if judged:
            ledgers[inst.knot].apply(inst)
        out.append(inst)
        if redo and attempts[slot] + 1 < cp.max_attempts:
            inst.redo = True
            again = slot
            if sup.redo_from_grasp(inst):
                again = max(s for s in range(slot + 1) if plan[s].label == A.GRASP and knots[s] == inst.knot)
            for s in range(again, slot + 1):
                attempts[s] += 1
            slot = again
        else:
            slot += 1
    tied = sum(1 for led in ledgers if led.tied)
    return EpisodeResult(index, sup.name, out, tied, n_knots, cell.n, time.perf_counter() - t0, cell if keep_cell else None)


# -------------------------------------------------------------------------------- the experiment
@dataclass(frozen=True)
class Config:
    """One supervisor of the comparison: ``kind`` open loop / oracle / classifier (its run key, sensor, filter)."""

    kind: str
    model: str = ""
    sensor: str = ""
    filtered: bool = False
    run_key: str = ""
    threshold: float | None = None

    @property
    def name(self) -> str:
        if self.kind != "classifier":
            return self.kind
        return f"{self.model} {'FSM' if self.filtered else 'raw'} ({self.sensor})"


def configs(params: Params, frame_table: pd.DataFrame) -> list[Config]:
    """Open loop, oracle, and every classifier of ``closed_loop.models`` x ``sensors`` x {raw, FSM}
    (its run from the store: ClosedLoopError naming it if it is missing)."""
    out = [Config("open loop"), Config("oracle")]
    for sensor in params.closed_loop.sensors:
        for model in params.closed_loop.models:
            key = stored_run(params, frame_table, model, sensor).key
            out += [Config("classifier", model, sensor, f, key) for f in (False, True)]
    return out


def supervisor_of(cfg: Config, params: Params, decoder) -> Supervisor:
    from rugbot import runs

    if cfg.kind == "open loop":
        return OpenLoop()
    if cfg.kind == "oracle":
        return Oracle()
    r = runs.load_key(cfg.run_key)
    if r is None:
        raise ClosedLoopError(f"closed loop: run {cfg.run_key} is not in the run store (or is unreadable)")
    return from_run(r, cfg.sensor, params, decoder if cfg.filtered else None, cfg.threshold)


def _rows(cfg: Config, res: EpisodeResult, split: str) -> list[dict]:
    return [{"supervisor": cfg.name, "split": split, "episode": res.index, "slot": i.slot, "label": NAMES[int(i.label)],
             "knot": i.knot, "attempt": i.attempt, "start": i.start, "motion_end": i.motion_end, "end": i.end,
             "fault": i.fault.kind if i.fault else "", "onset": i.onset, "ok": i.ok, "why": i.why, "redo": i.redo,
             "dropped": i.dropped, "score": i.score, "judged": i.label in JUDGED} for i in res.instances]


def _episodes(args) -> tuple[list[dict], list[dict]]:
    cfg, params, decoder, indices, split = args
    import torch

    torch.set_num_threads(1)
    ctx = context(params)
    sup = supervisor_of(cfg, params, decoder)
    base = EPISODE_BASE + (VAL_BASE if split == "val" else 0)
    inst, eps = [], []
    for i in indices:
        res = run_episode(ctx, i, sup, base=base)
        inst += _rows(cfg, res, split)
        eps.append({"supervisor": cfg.name, "split": split, "episode": i, "knots_tied": res.knots_tied,
                    "knots": res.n_knots, "frames": res.frames, "seconds": res.seconds})
    return inst, eps


def _pool_map(tasks: list, workers: int, progress: bool, desc: str) -> list:
    from concurrent.futures import ProcessPoolExecutor

    from rugbot.workers import pool_options

    if workers <= 1 or len(tasks) <= 1:
        return [_episodes(t) for t in bar(tasks, desc=desc, disable=not progress)]
    with ProcessPoolExecutor(min(workers, len(tasks)), **pool_options()) as ex:
        return list(bar(ex.map(_episodes, tasks), total=len(tasks), desc=desc, disable=not progress))


def choose_thresholds(val: pd.DataFrame, candidates) -> pd.DataFrame:
    """Per classifier supervisor, the recognition threshold with the best Youden J (fail-detection
    rate minus false-redo rate) over the judged instances of the validation episodes; ties go to
    the lowest (fewest redos). ``val``: instance rows with ``score`` and ``ok``."""
    out = []
    for name, g in val[val["judged"]].groupby("supervisor", sort=False):
        bad, s = ~g["ok"].to_numpy(bool), g["score"].to_numpy(float)
        best = None
        for t in candidates:
            hit = s < t
            tpr = (hit & bad).sum() / max(bad.sum(), 1)
            fpr = (hit & ~bad).sum() / max((~bad).sum(), 1)
            if best is None or tpr - fpr > best[1] + 1e-12:
                best = (t, tpr - fpr, tpr, fpr)
        out.append({"supervisor": name, "threshold": best[0], "Youden J": best[1], "val recall": best[2],
                    "val false-redo rate": best[3], "val failed": int(bad.sum()), "val instances": len(g)})
    return pd.DataFrame(out)


@dataclass
class Outcome:
    """Notebook 11's results: instance rows, episode rows, the thresholds and the configs."""

    instances: pd.DataFrame
    episodes: pd.DataFrame
    thresholds: pd.DataFrame
    configs: list[Config]
    seconds: dict


def run(params: Params, frame_table: pd.DataFrame, decoder, workers: int = 2, progress: bool = True) -> Outcome:
    """Choose every classifier's threshold on the validation episodes, then score every supervisor
    on the test episodes (the same seeded episodes and faults for all)."""
    cp = params.closed_loop
    cfgs = configs(params, frame_table)
    clf = [c for c in cfgs if c.kind == "classifier"]
    t0 = time.perf_counter()
    val = _pool_map([(c, params, decoder, range(cp.val_episodes), "val") for c in clf], workers, progress,
                    "closed loop: validation")
    val_inst = pd.DataFrame([r for rows, _ in val for r in rows])
    th = choose_thresholds(val_inst, cp.thresholds)
    t1 = time.perf_counter()
    chosen = dict(zip(th["supervisor"], th["threshold"]))
    cfgs = [replace(c, threshold=float(chosen[c.name])) if c.kind == "classifier" else c for c in cfgs]
    # longest first (the Transformer), so no core waits on one long task at the end
    order = sorted(cfgs, key=lambda c: {"transformer": 0, "conv1d": 1, "logreg_window": 2}.get(c.model, 3))
    test = _pool_map([(c, params, decoder, range(cp.test_episodes), "test") for c in order], workers, progress,
                     "closed loop: test")
    inst = pd.DataFrame([r for rows, _ in val + test for r in rows])
    eps = pd.DataFrame([e for _, es in val + test for e in es])
    return Outcome(inst, eps, th, cfgs, {"validation": t1 - t0, "test": time.perf_counter() - t1})


def _boot(values: np.ndarray, stat, n_boot: int, seed: int) -> tuple[float, float]:
    if n_boot <= 0 or len(values) < 2:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    b = np.array([stat(values[rng.integers(0, len(values), len(values))]) for _ in range(n_boot)], dtype=float)
    b = b[np.isfinite(b)]                  # a resample with nothing to measure (no redo: no precision)
    if not len(b):
        return float("nan"), float("nan")
    lo, hi = np.percentile(b, [2.5, 97.5])
    return float(lo), float(hi)


def _fmt(v: float, ci: tuple[float, float], digits: int = 2) -> str:
    if not np.isfinite(v):
        return "n/a"
    if not all(np.isfinite(ci)):
        return f"{v:.{digits}f}"
    return f"{v:.{digits}f} [{ci[0]:.{digits}f}, {ci[1]:.{digits}f}]"


def summary(out: Outcome, params: Params) -> pd.DataFrame:
    """One row per supervisor on the test episodes: knots tied per episode, fault-detection recall and
    precision, latency, false redos per episode and their rate (the share of the instances done right
    that it redid: the recall a supervisor redoing at random would have), and frames per tied knot
    against the oracle's, each
    with a 95% interval over episodes (percentile bootstrap, ``closed_loop.bootstrap``)."""
    cp = params.closed_loop
    inst = out.instances[(out.instances["split"] == "test") & out.instances["judged"]]
    eps = out.episodes[out.episodes["split"] == "test"]
    th = dict(zip(out.thresholds["supervisor"], out.thresholds["threshold"]))
    per = {}
    for name, g in inst.groupby("supervisor", sort=False):
        e = g.groupby("episode")
        per[name] = pd.DataFrame({
            "tp": e.apply(lambda d: int((~d["ok"] & d["redo"]).sum()), include_groups=False),
            "fp": e.apply(lambda d: int((d["ok"] & d["redo"]).sum()), include_groups=False),
            "fn": e.apply(lambda d: int((~d["ok"] & ~d["redo"]).sum()), include_groups=False),
            "tn": e.apply(lambda d: int((d["ok"] & ~d["redo"]).sum()), include_groups=False),
            "lat": e.apply(lambda d: float((d["end"] - d["onset"])[~d["ok"] & d["redo"]].sum()), include_groups=False),
        })
    oracle = eps[eps["supervisor"] == "oracle"].set_index("episode")
    o_rate = oracle["frames"].sum() / max(oracle["knots_tied"].sum(), 1)
    rows = []
    for k, cfg in enumerate(out.configs):
        ep = eps[eps["supervisor"] == cfg.name].set_index("episode").sort_index()
        d = per[cfg.name].reindex(ep.index).fillna(0)
        arr = np.column_stack([ep["knots_tied"], ep["frames"], d["tp"], d["fp"], d["fn"], d["lat"], d["tn"]]).astype(float)
        seed = params.seed + k
        ratio = lambda a: (a[:, 1].sum() / max(a[:, 0].sum(), 1)) / o_rate   # noqa: E731
        rec = lambda a: a[:, 2].sum() / (a[:, 2].sum() + a[:, 4].sum()) if (a[:, 2].sum() + a[:, 4].sum()) else np.nan  # noqa: E731
        prec = lambda a: a[:, 2].sum() / (a[:, 2].sum() + a[:, 3].sum()) if (a[:, 2].sum() + a[:, 3].sum()) else np.nan  # noqa: E731
        lat = lambda a: a[:, 5].sum() / a[:, 2].sum() if a[:, 2].sum() else np.nan  # noqa: E731
        tied = lambda a: a[:, 0].mean()   # noqa: E731
        fpe = lambda a: a[:, 3].mean()    # noqa: E731
        fpr = lambda a: a[:, 3].sum() / (a[:, 3].sum() + a[:, 6].sum()) if (a[:, 3].sum() + a[:, 6].sum()) else np.nan  # noqa: E731
        val = lambda f: _fmt(f(arr), _boot(arr, f, cp.bootstrap, seed))   # noqa: E731
        rows.append({"Supervisor": cfg.name, "Sensor": cfg.sensor or ("ground truth" if cfg.kind == "oracle" else "none"),
                     "Threshold": "" if cfg.kind != "classifier" else f"{th[cfg.name]:.2f}",
                     "Knots tied / episode": val(tied), "Detection recall": val(rec), "Detection precision": val(prec),
                     "Latency (frames)": _fmt(lat(arr), _boot(arr, lat, cp.bootstrap, seed), 1),
                     "False redos / episode": val(fpe), "False-redo rate": val(fpr),
                     "Time per tied knot vs oracle": val(ratio),
                     "tied": tied(arr), "recall": rec(arr), "precision": prec(arr), "false_redo_rate": fpr(arr),
                     "time_ratio": ratio(arr), "episodes": len(arr)})
    return pd.DataFrame(rows)


NO_FAULT = "no fault (placement)"   # an instance done wrong with no fault injected: the arm's own placement error


def by_fault(out: Outcome) -> pd.DataFrame:
    """Per supervisor and fault kind (and 'none' for instances done wrong with no fault injected), the
    share of the failed test instances it redid."""
    inst = out.instances[(out.instances["split"] == "test") & out.instances["judged"] & ~out.instances["ok"]]
    inst = inst.assign(fault=inst["fault"].replace("", NO_FAULT))
    t = inst.groupby(["supervisor", "fault"], sort=False)["redo"].agg(["mean", "size"]).reset_index()
    t["detected"] = [f"{m:.2f} ({int(round(m * n))}/{n})" for m, n in zip(t["mean"], t["size"])]
    wide = t.pivot(index="supervisor", columns="fault", values="detected").reindex([c.name for c in out.configs])
    return wide.fillna("").reset_index()



"""The synthetic frame table: ``sim.episodes`` accepted episodes, generated on all cores, cached.

Episode ``i`` tries attempts 0, 1, ... (each its own seed, see :func:`rugbot.sim.episode.rng_for`)
until one passes validation; each rejected attempt is kept in the validation report with its
reason. The table and the report are deterministic for ``params.seed`` whatever ``sim.workers``
is, and cached under ``cache_dir("sim")`` keyed by the sim and warp params they depend on, the
seed and :data:`CODE_VERSION` (bump it when a change here alters the episodes).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.errors import RugbotError
from rugbot.cache import atomic_path, cache_dir, data_stage, read_parquet_checked, seal
from rugbot.features import FEATURE_NAMES, FRAME_COLUMNS, validate_frame_table
from rugbot.knot import ChoreographyError, knot_of
from rugbot.params import Params, stable_hash
from rugbot.sequences import runs_of
from rugbot.taxonomy import NAMES
from rugbot.workers import pool_options

CODE_VERSION = "sim-2"   # sim-2: primitives execute the choreography of rugbot.knot
# sim keys that do not change the episodes (how many processes, the figure resolution).
_NOT_IN_KEY = ("workers", "render_width", "render_height")
IN_PROCESS_BELOW = 8      # episodes per worker below which no pool is started


class SimDatasetError(RugbotError, RuntimeError):
    """No valid episode could be made for some index; ``str()`` names it and the reasons."""


def cache_key(params: Params) -> str:
    sim = params.sim.model_dump(mode="json")
    for k in _NOT_IN_KEY:
        sim.pop(k)
    changed = params.assumptions.changed("start_pair")     # the knot's key covers assumptions.loops
    return stable_hash({"sim": sim, "warp": params.warp.model_dump(mode="json"), "seed": params.seed, "code": CODE_VERSION,
                        "knot": knot_of(params).key(params.warp), **({"assumptions": changed} if changed else {})})


def paths(params: Params) -> tuple[Path, Path]:
    key = cache_key(params)
    d = cache_dir("sim")
    return d / f"sim_{key}.parquet", d / f"sim_{key}.report.json"


# --- worker side -----------------------------------------------------------------------------
_CTX = None


def _init(params_json: str):
    global _CTX
    from rugbot.sim.episode import Context
    _CTX = Context(Params.model_validate_json(params_json))


def _episode(index: int):
    """Accepted episode ``index``: (index, table or None, attempts as report rows)."""
    from rugbot.sim.episode import EpisodeRejected, run
    rows = []
    for attempt in range(_CTX.params.sim.max_attempts):
        try:
            ep = run(_CTX, index, attempt)
        except EpisodeRejected as e:
            rows.append({"episode": episode_id(index), "attempt": attempt, "accepted": False,
                         "category": e.category, "reason": str(e), "frames": 0})
            continue
        rows.append({"episode": episode_id(index), "attempt": attempt, "accepted": True,
                     "category": "", "reason": "", "frames": len(ep.table)})
        return index, ep.table, rows
    return index, None, rows


def episode_id(index: int) -> str:
    return f"sim_{index:04d}"


# --- driver side -----------------------------------------------------------------------------
def check_choreography(params: Params, knot=None) -> None:
    """Before any episode: every point of the knot inside the warp box and in the arm's reach at every pair.

    Raises :class:`SimDatasetError` with one line naming the sub-action and the point.
    """
    from rugbot.sim.episode import Context
    from rugbot.sim.ik import IKError

    try:
        Context(params, knot=knot or knot_of(params)).lib.check_reach()
    except (IKError, ChoreographyError) as e:
        raise SimDatasetError(f"sim: the choreography cannot be executed by the SO-101: {e}") from None


def generate(params: Params, progress: bool = True) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Simulate every episode (no cache): (frame table, validation report)."""
    from rugbot.progress import bar as tqdm

    n = params.sim.episodes
    # A worker costs ~3 s to start (imports + mesh loading); an episode ~0.1-0.3 s. Small runs
    # (the quick profile) are faster in this process; the result is the same either way.
    workers = params.sim.workers if n >= IN_PROCESS_BELOW * params.sim.workers else 1
    pj = params.model_dump_json()
    check_choreography(params)
    results = []
    bar = tqdm(total=n, desc="sim episodes", unit="ep", disable=not progress)
    if workers == 1:
        _init(pj)
        it = map(_episode, range(n))
        for r in it:
            results.append(r)
            bar.update()
    else:
        # forked from the pools' server: no inherited OpenGL or MuJoCo state (rugbot.workers)
        o = pool_options(_init, pj, kind="clips")
        with o["mp_context"].Pool(workers, initializer=o["initializer"], initargs=o["initargs"]) as pool:
            for r in pool.imap(_episode, range(n), chunksize=1):
                results.append(r)
                bar.update()
    bar.close()
    report = pd.DataFrame([row for _, _, rows in results for row in rows],
                          columns=["episode", "attempt", "accepted", "category", "reason", "frames"])
    failed = [(i, rows) for i, t, rows in results if t is None]
    if failed:
        i, rows = failed[0]
        raise SimDatasetError(f"sim: no valid episode for {episode_id(i)} in {len(rows)} attempts "
                              f"(sim.max_attempts); last reason: {rows[-1]['reason']}"
                              + (f" ({len(failed) - 1} more episodes failed)" if len(failed) > 1 else ""))
    parts = []
    for i, table, _ in sorted(results, key=lambda r: r[0]):
        t = table.copy()
        t.insert(0, "split", "train")
        t.insert(0, "episode", episode_id(i))
        t.insert(0, "source", "sim")
        t.insert(0, "domain", "sim")
        parts.append(t)
    df = pd.concat(parts, ignore_index=True)[list(FRAME_COLUMNS)]
    df[list(FEATURE_NAMES)] = df[list(FEATURE_NAMES)].astype(np.float32)
    validate_frame_table(df, "sim frame table")
    return df, report


def dataset(params: Params, progress: bool = True) -> pd.DataFrame:
    """The cached synthetic frame table (domain = source = "sim", split = "train")."""
    table_path, report_path = paths(params)
    with data_stage("sim") as stage:
        if report_path.exists() and (df := read_parquet_checked(table_path, "sim cache")) is not None:
            return df
        stage["generated"] = True
        t0 = time.perf_counter()
        df, report = generate(params, progress=progress)
        wall = time.perf_counter() - t0
        with atomic_path(report_path) as tmp:      # the report first: a table is never cached without one
            Path(tmp).write_text(json.dumps({"wall_s": wall, "workers": params.sim.workers,
                                             "rows": report.to_dict(orient="records")}, indent=1) + "\n")
        with atomic_path(table_path) as tmp:
            df.to_parquet(tmp, index=False)
        seal(table_path)
        return df


def validation_report(params: Params, progress: bool = True) -> pd.DataFrame:
    """Every attempt made for the cached dataset: episode, attempt, accepted, category, reason, frames."""
    table_path, report_path = paths(params)
    if not report_path.exists():
        dataset(params, progress=progress)
    rows = json.loads(report_path.read_text())["rows"]
    return pd.DataFrame(rows, columns=["episode", "attempt", "accepted", "category", "reason", "frames"])


def replay(params: Params, index: int, ctx=None):
    """The accepted :class:`~rugbot.sim.episode.Episode` ``index`` of the cached dataset, re-simulated
    (deterministic: its table equals that episode's rows of :func:`dataset`), for figures."""
    from rugbot.sim.episode import Context, run
    rep = validation_report(params, progress=False)
    ok = rep[(rep["episode"] == episode_id(index)) & rep["accepted"]]
    if ok.empty:
        raise KeyError(f"sim: episode {episode_id(index)} is not in the dataset (sim.episodes = {params.sim.episodes})")
    return run(ctx or Context(params), index, int(ok["attempt"].iloc[0]))


def validation_counts(report: pd.DataFrame) -> pd.DataFrame:
    """One row per outcome: accepted episodes, then each rejection category with its count."""
    acc = report[report["accepted"]]
    rej = report[~report["accepted"]]
    rows = [{"outcome": "accepted", "count": len(acc), "example": ""}]
    for cat, g in rej.groupby("category", sort=True):
        rows.append({"outcome": f"rejected: {cat}", "count": len(g), "example": f"{g['episode'].iloc[0]}: {g['reason'].iloc[0]}"})
    rows.append({"outcome": "rejected (all reasons)", "count": len(rej), "example": ""})
    return pd.DataFrame(rows)


def class_counts(df: pd.DataFrame) -> pd.DataFrame:
    """Frames per class (and share, episodes containing it) of a frame table."""
    g = df.groupby("label")
    out = pd.DataFrame({"label": [str(i) for i in range(len(NAMES))], "class": list(NAMES)})
    out["frames"] = np.array([g.size().get(i, 0) for i in range(len(NAMES))], dtype=int)
    out["share"] = out["frames"] / max(1, out["frames"].sum())
    seg = _segment_lengths(df)
    out["mean_frames_per_segment"] = np.array([seg.get(i, np.nan) for i in range(len(NAMES))], dtype=float).round(1)
    tot = pd.DataFrame([{"label": "", "class": "total", "frames": int(out["frames"].sum()), "share": 1.0,
                         "mean_frames_per_segment": np.nan}])
    return pd.concat([out, tot], ignore_index=True)


def _segment_lengths(df: pd.DataFrame) -> pd.Series:
    starts, ends, labels = runs_of(df["label"].to_numpy(), df["episode"].to_numpy())
    return pd.Series(ends - starts).groupby(labels).mean()

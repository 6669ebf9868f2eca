"""The experiment grid (paper §2.6-2.8, §4): every run of every section, and where it executes.

Each section asks for its runs by name (:func:`section_specs`); all of them go through the run
store (:mod:`rugbot.runs`), so a run that several tables share -- the mixed Transformer, seed
0, all features, is the baseline of Tables 2, 3 and 4, of the seeds and of Figure 6 -- is
trained once. :func:`execute` runs what is not cached on the executor named in params:

* ``local`` (default): independent runs spread over ``experiments.workers`` processes, one
  torch thread each (:func:`rugbot.runs.run_many`);
* ``dask``: an existing ``dask.distributed`` cluster at ``experiments.dask_address``; the frame
  table is scattered once, every uncached run is one task, results are written to the local
  store as they arrive (so nothing computed is lost if the cluster goes away).
"""
from __future__ import annotations

from collections import Counter

import pandas as pd

from rugbot.errors import RugbotError
from rugbot import runs
from rugbot.params import Params
from rugbot.runs import RunResult, RunSpec

SECTIONS = ("table2", "table3", "table4", "real_only_models", "seeds", "confusion", "closed_loop", "data_volume")


class GridError(RugbotError, RuntimeError):
    """The grid cannot run (e.g. the Dask scheduler does not answer); the message names why."""


def section_specs(params: Params, frame_table: pd.DataFrame, section: str) -> dict[tuple, RunSpec]:
    """The runs one section needs, keyed by what the section calls them."""
    e = params.experiments
    spec = lambda *a, **k: runs.make_spec(params, frame_table, *a, **k)   # noqa: E731
    if section == "table2":
        return {(m,): spec(m, "mixed") for m in e.models}
    if section == "table3":
        return {(r, a): spec("transformer", r, a) for r in ("mixed", "real_only") for a in e.ablations}
    if section == "table4":
        out = {(r,): spec("transformer", r) for r in e.regimes}
        # domain-shared features (paper §5.5 future work; not in the paper's table)
        out.update({(r, "shared_only"): spec("transformer", r, "shared_only") for r in e.regimes if r != "real_only"})
        return out
    if section == "real_only_models":
        return {(m,): spec(m, "real_only") for m in e.models}
    if section == "seeds":
        return {(s,): spec("transformer", "mixed", seed=s) for s in params.train.seeds}
    if section == "confusion":
        return {("transformer",): spec("transformer", "mixed")}
    if section == "closed_loop":   # notebook 11's sensors: the mixed models on each sensor's features
        from rugbot.closed_loop import SENSORS
        cl = params.closed_loop
        return {(m, sensor): spec(m, "mixed", SENSORS[sensor]) for sensor in cl.sensors for m in cl.models}
    if section == "data_volume":   # notebook 12's curves: each model on the same frames at each size
        from rugbot.data_volume import specs
        return specs(params, frame_table)
    raise ValueError(f"unknown section {section!r} (allowed: {', '.join(SECTIONS)})")


def all_specs(params: Params, frame_table: pd.DataFrame) -> list[RunSpec]:
    """Every distinct run of the paper (shared runs once), in section order."""
    seen: dict[str, RunSpec] = {}
    for s in SECTIONS:
        for spec in section_specs(params, frame_table, s).values():
            seen.setdefault(spec.key, spec)
    return list(seen.values())


def sharing(params: Params, frame_table: pd.DataFrame) -> pd.DataFrame:
    """How many sections ask for each distinct run (the baseline is asked for most)."""
    asked = Counter()
    label = {}
    for s in SECTIONS:
        for spec in section_specs(params, frame_table, s).values():
            asked[spec.key] += 1
            label[spec.key] = spec.label()
    return (pd.DataFrame({"run": [label[k] for k in asked], "sections asking": list(asked.values())})
            .sort_values("sections asking", ascending=False, kind="stable").reset_index(drop=True))


def execute(specs: list[RunSpec], frame_table: pd.DataFrame, params: Params, progress: bool = True) -> list[RunResult]:
    """Results of ``specs`` in order: cached ones from the store, the rest on the configured executor."""
    e = params.experiments
    if e.executor == "local":
        return runs.run_many(specs, frame_table, workers=e.workers, progress=progress,
                             threads=params.train.threads)
    return _execute_dask(specs, frame_table, e.dask_address, e.dask_timeout_s, progress)


def run_section(params: Params, frame_table: pd.DataFrame, section: str, progress: bool = True) -> dict[tuple, RunResult]:
    """A section's results keyed like :func:`section_specs`."""
    specs = section_specs(params, frame_table, section)
    results = execute(list(specs.values()), frame_table, params, progress)
    return dict(zip(specs, results))


def _dask_task(spec: RunSpec, frame_table: pd.DataFrame) -> RunResult:
    return runs.run(spec, frame_table, progress=False, threads=1)


def connect(address: str | None, timeout_s: float = 10):
    """A ``distributed.Client`` for ``address``; fails fast, naming the address, when nobody answers."""
    if not address:
        raise GridError("experiments.executor is 'dask' but experiments.dask_address is not set")
    from distributed import Client

    try:
        return Client(address, timeout=f"{timeout_s}s")
    except (OSError, TimeoutError) as err:
        raise GridError(f"dask scheduler {address} did not answer within {timeout_s:g} s ({type(err).__name__}); "
                        "nothing cached was touched") from None


def _execute_dask(specs: list[RunSpec], frame_table: pd.DataFrame, address: str | None, timeout_s: float,
                  progress: bool) -> list[RunResult]:
    from distributed import as_completed
    from tqdm.auto import tqdm

    by_key = {s.key: r for s in specs if (r := runs.load(s)) is not None}
    todo = {s.key: s for s in specs if s.key not in by_key}
    if todo:
        for s in todo.values():                      # refuse bad input before anything is sent
            runs.check_frame_table(frame_table, s.regime)
        client = connect(address, timeout_s)
        try:
            table = client.scatter(frame_table, broadcast=True)
            futs = {client.submit(_dask_task, s, table, key=f"rugbot-run-{k}", pure=False): k for k, s in todo.items()}
            for fut in tqdm(as_completed(futs), total=len(futs), desc="runs (dask)", disable=not progress):
                r = fut.result()
                runs.save(r)                         # the local store keeps every result as it arrives
                by_key[futs[fut]] = r
        finally:
            client.close()
    return [by_key[s.key] for s in specs]

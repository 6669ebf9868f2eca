"""Who performed the clips, and a second person's clips (beyond the paper: §5.4, 1; notebook 09).

* :func:`demonstrators` -- each clip's person: ``A`` for the surrogate; for a recorded folder,
  its ``demonstrators.csv`` when there is one;
* :func:`second_demonstrator` -- a second surrogate person's clips (all test clips), rendered,
  tracked and cached like the first person's, and their frame table.
"""
from __future__ import annotations

from pathlib import Path

import pandas as pd

from rugbot.cache import cache_dir, data_stage, file_sha256, read_parquet_checked
from rugbot.params import Params, stable_hash
from rugbot.recordings.catalogue import RecordingsError, clips_folder
from rugbot.recordings.frame_table import build_frame_table
from rugbot.recordings.tracked import TRACKER_VERSION, clip_table, track_jobs

FIRST = "A"       # the demonstrator of the main clips (surrogate), or of clips a demonstrators.csv leaves unnamed


def second_demonstrator(params: Params, progress: bool = True) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """The second surrogate person's clips (``beyond.second_demonstrator``; all test clips): the
    clip list as :func:`rugbot.recordings.clips` gives it and their real-domain frame table (None
    when no clip is usable). They knot the same choreography; only the person's style differs.
    Rendered, tracked and cached like the first person's clips."""
    from rugbot import knot
    from rugbot.recordings import surrogate
    from rugbot.recordings.surrogate.clip import second_human
    from rugbot.tracking import write_calibration

    p = params
    if p.recordings.clips_dir is not None:
        raise RecordingsError("second_demonstrator: recorded clips name their demonstrators in "
                              f"{p.recordings.clips_dir}/demonstrators.csv; no surrogate is rendered")
    sd = p.beyond.second_demonstrator
    surr = p.recordings.surrogate.model_copy(update={"hesitation_prob": sd.hesitation_prob, "redo_loop_prob": sd.redo_loop_prob})
    pb = p.model_copy(update={"recordings": p.recordings.model_copy(update={"surrogate": surr})})
    human = second_human(sd)
    knot.knot_of(p).check(p.warp)
    key = stable_hash({"second": surrogate.surrogate_key(pb, human), "n": sd.n_clips})
    d = cache_dir("surrogate", key)
    calib = d / "calibration.json"
    if not calib.exists():
        write_calibration(calib, surrogate.calibration(pb.recordings, p.warp, p.tracking.aruco_dictionary, p.tracking.marker_ids))
    pj = pb.model_dump(mode="json")
    jobs = []
    for i in range(sd.n_clips):
        nm = f"B_clip_{i:03d}"
        jobs.append({"clip": nm, "source": "surrogate", "split": "test", "video": str(d / f"{nm}.mp4"),
                     "labels": str(d / f"{nm}.labels.csv"), "truth": str(d / f"{nm}.truth.csv"), "calibration": str(calib),
                     "render": {"params": pj, "name": nm, "dir": str(d), "index": i, "human": human,
                                "seed": int(stable_hash([p.seed, "second demonstrator", i]), 16) % (2 ** 31)}})
    with data_stage("second demonstrator") as stage:
        cl = clip_table(track_jobs(jobs, pb, p.recordings.surrogate.workers, progress, stage), "second demonstrator: ")
        use = cl[~cl["excluded"]]
        if use.empty:
            return cl, None
        fkey = stable_hash({"v": TRACKER_VERSION, "warp": p.warp.model_dump(mode="json"), "orient": p.tracking.orientation_from_aruco,
                            "clips": [[r.clip, Path(r.track).name, file_sha256(r.labels, 16)] for r in use.itertuples()]})
        path = cache_dir("real") / f"frames-second-{fkey}.parquet"
        if (df := read_parquet_checked(path, "second demonstrator frame table cache")) is not None:
            return cl, df
        stage["generated"] = True
        return cl, build_frame_table(p, use, cl, path)


def demonstrators(params: Params, cl: pd.DataFrame) -> dict[str, str]:
    """Who performed each clip of ``cl``. Surrogate: the first person, ``A``. Recorded: from
    ``<clips_dir>/demonstrators.csv`` (columns ``clip,demonstrator``) when present, else ``A``
    for every clip; a row naming a clip that is not in the folder, a duplicate or an empty name is
    refused with the file and row named."""
    names = {c: FIRST for c in cl["clip"]}
    if params.recordings.clips_dir is None:
        return names
    path = clips_folder(params) / "demonstrators.csv"
    if not path.exists():
        return names
    try:
        t = pd.read_csv(path, dtype=str, keep_default_na=False, encoding="utf-8-sig")   # a spreadsheet's BOM is fine
    except Exception as e:
        raise RecordingsError(f"{path}: unreadable ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    if list(t.columns) != ["clip", "demonstrator"]:
        raise RecordingsError(f"{path}: columns {list(t.columns)}, expected ['clip', 'demonstrator']")
    seen = set()
    for i, (clip, who) in enumerate(zip(t["clip"].str.strip(), t["demonstrator"].str.strip()), start=2):
        if clip not in names:
            raise RecordingsError(f"{path}: row {i}: clip {clip!r} is not a clip of {params.recordings.clips_dir}")
        if clip in seen:
            raise RecordingsError(f"{path}: row {i}: clip {clip!r} listed twice")
        if not who:
            raise RecordingsError(f"{path}: row {i}: clip {clip!r} has an empty demonstrator name")
        seen.add(clip)
        names[clip] = who
    return names

"""Each clip rendered (surrogate), tracked and checked, with caching: the clip list of :func:`clips`.

Each video is tracked (:func:`rugbot.tracking.track_video`, cached by the video's content hash
and the tracking parameters), its boundary file is checked against its frame count, and clips
under ``tracking.coverage_threshold`` are excluded with the reason logged. A clip that cannot be
read (bad video, boundary file or calibration) is excluded the same way, with one line naming
the file, and the others go on. A rendered clip's files are sealed; one that does not match its
seal, or cannot be read, is rendered again.
"""
from __future__ import annotations

import logging
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.cache import cache_dir, check_sealed, data_stage, file_sha256, read_parquet_checked, seal
from rugbot.params import Params, stable_hash
from rugbot.recordings.catalogue import clip_jobs
from rugbot.recordings.labels import LabelError, read_boundaries, read_review
from rugbot.workers import pool_options

log = logging.getLogger("rugbot.recordings")
CLIP_COLUMNS = ("clip", "source", "split", "video", "labels", "calibration", "truth", "frames",
                "aruco", "tape", "interp", "untracked", "coverage", "excluded", "reason", "track")
TRACKER_VERSION = 3  # bump when the tracker's output for the same inputs changes
_CLIP_FILES = ("video", "labels", "truth")   # what the surrogate renders for one clip


def _track_key(video: str, calib: str, p: Params) -> str:
    return stable_hash({"v": TRACKER_VERSION, "video": file_sha256(video, 16), "calib": file_sha256(calib, 16),
                        "tracking": p.tracking.model_dump(mode="json")})


def _clip_sealed(job: dict) -> bool:
    """A rendered clip's files are all there and each is what its seal says (else they are moved aside)."""
    return all([check_sealed(job[k], f"surrogate clip {job['clip']}") for k in _CLIP_FILES])


def _render(job: dict) -> None:
    """Render a surrogate clip afresh and seal its files."""
    from rugbot.recordings.surrogate import render_clip
    for k in _CLIP_FILES:
        Path(job[k]).unlink(missing_ok=True)
    render_clip(job["render"])
    for k in _CLIP_FILES:
        seal(job[k])


def _cached(job: dict, p: Params) -> bool:
    """Whether a clip is already rendered (surrogate) and tracked, so it needs no worker."""
    if job["render"] is not None and not _clip_sealed(job):
        return False
    if not all(Path(job[k]).is_file() for k in ("video", "calibration")):
        return False
    try:
        track = cache_dir("tracks") / f"{job['clip']}-{_track_key(job['video'], job['calibration'], p)}.parquet"
    except OSError:
        return False
    return check_sealed(track, f"track cache of {job['clip']}")


def _process(job: dict, p_json: dict) -> dict:
    """Render (surrogate, if not cached), track (if not cached) and check one clip's labels."""
    from rugbot.tracking import CalibrationError, TrackError, coverage, track_video
    p = Params.model_validate(p_json)
    rec = {k: job[k] for k in ("clip", "source", "split", "video", "labels", "calibration", "truth")}
    rec.update(frames=0, aruco=np.nan, tape=np.nan, interp=np.nan, untracked=np.nan, coverage=np.nan,
               excluded=True, reason="", track=None)
    try:
        if job["render"] is not None and not _clip_sealed(job):
            _render(job)
        if not Path(job["calibration"]).exists():
            raise CalibrationError(f"{job['calibration']}: calibration file not found")
        if not Path(job["video"]).exists():
            raise TrackError(f"{job['video']}: video file not found")
        key = _track_key(job["video"], job["calibration"], p)
        out = cache_dir("tracks") / f"{job['clip']}-{key}.parquet"
        df = read_parquet_checked(out, f"track cache of {job['clip']}")
        if df is None:
            try:
                df = track_video(job["video"], job["calibration"], out, p.tracking)
            except TrackError:
                if job["render"] is None:
                    raise
                # a rendered clip that cannot be read is a broken cache entry, not a bad clip: render it again
                log.warning("surrogate clip %s: %s is unreadable; rendering it again", job["clip"], job["video"])
                _render(job)
                out = cache_dir("tracks") / f"{job['clip']}-{_track_key(job['video'], job['calibration'], p)}.parquet"
                df = read_parquet_checked(out, f"track cache of {job['clip']}")
                if df is None:
                    df = track_video(job["video"], job["calibration"], out, p.tracking)
            seal(out)
        cov = coverage(df["source"].astype(str))
        rec.update(frames=int(len(df)), aruco=cov["aruco"], tape=cov["tape"], interp=cov["interp"],
                   untracked=cov["untracked"], coverage=cov["coverage"], track=str(out))
        read_boundaries(job["labels"], n_frames=len(df), clip=job["clip"], fsm=p.recordings.labels_fsm)
        if cov["coverage"] < p.tracking.coverage_threshold:
            rec["reason"] = f"coverage {100 * cov['coverage']:.1f}% < {100 * p.tracking.coverage_threshold:.0f}%"
        else:
            rec["excluded"] = False
    except (TrackError, CalibrationError, LabelError) as e:
        rec["reason"] = str(e)
    except Exception as e:  # a broken file must not stop the other clips
        rec["reason"] = f"{job['video']}: {type(e).__name__}: {e}".splitlines()[0]
    return rec


def track_jobs(jobs: list[dict], p: Params, workers: int, progress: bool, stage: dict) -> list[dict]:
    """One record a job (the columns of :data:`CLIP_COLUMNS`): render and track what is not
    cached in ``workers`` processes, read back the rest; ``stage["generated"]`` says whether any was not."""
    todo = [j for j in jobs if not _cached(j, p)]
    stage["generated"] = bool(todo)
    return _clip_records(jobs, todo, p.model_dump(mode="json"), workers, progress)


def clip_table(recs: list[dict], what: str = "") -> pd.DataFrame:
    """The records as the clip list (sorted by clip), each excluded clip logged with its reason."""
    df = pd.DataFrame(recs, columns=list(CLIP_COLUMNS)).sort_values("clip").reset_index(drop=True)
    for r in df.itertuples():
        if r.excluded:
            log.warning("%sexcluded %s: %s", what, r.clip, r.reason)
    return df


def clips(params: Params, progress: bool = True) -> pd.DataFrame:
    """Per clip: video, boundary file, split, coverage split, excluded-or-not and why.

    Renders (surrogate) and tracks what is not cached yet, ``recordings.surrogate.workers`` /
    ``tracking.workers`` processes at a time.
    """
    p = params
    jobs = clip_jobs(p)
    workers = p.recordings.surrogate.workers if p.recordings.clips_dir is None else p.tracking.workers
    with data_stage("recordings") as stage:
        recs = track_jobs(jobs, p, workers, progress, stage)
    for j in jobs:
        if j["source"] == "recorded":
            _warn_unreviewed(j["labels"], j["clip"])
    return clip_table(recs)


def _warn_unreviewed(labels: str, clip: str) -> None:
    """One warning when a clip's boundaries are a model's pre-labels that a person has not all confirmed
    (``rugbot prelabel``'s review file beside them): training on them trains on a model's guesses."""
    try:
        review = read_review(labels, clip)
        if review is None:
            return
        starts = {s for s, _, _ in read_boundaries(labels, clip=clip, fsm="ignore")}
    except LabelError as e:             # a bad boundary file was already named when the clip was read
        log.warning("%s: %s (ignored)", clip, e)
        return
    by, confirmed = review
    left = len(starts - confirmed)
    if left > 0:
        log.warning("%s: %d of %d boundaries in %s are pre-labels by %s that no one has confirmed "
                    "(notebooks/label_boundaries.ipynb)", clip, left, len(starts), Path(labels).name, by)


def _clip_records(jobs: list[dict], todo: list[dict], pj: dict, workers: int, progress: bool) -> list:
    """Read back the cached clips and render / track the rest (in ``workers`` processes)."""
    from rugbot.progress import bar as tqdm

    recs = []
    bar = tqdm(total=len(jobs), desc=f"clips ({jobs[0]['source'] if jobs else 'none'})", disable=not progress, leave=False)
    for j in jobs:  # cached clips: just read back, no worker processes
        if j not in todo:
            recs.append(_process(j, pj))
            bar.update()
    if workers > 1 and len(todo) > 1:
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), **pool_options(kind="clips")) as ex:
            futs = [ex.submit(_process, j, pj) for j in todo]
            for f in as_completed(futs):
                recs.append(f.result())
                bar.update()
    else:
        for j in todo:
            recs.append(_process(j, pj))
            bar.update()
    bar.close()
    return recs


def truth_error(cl: pd.DataFrame) -> pd.DataFrame:
    """Tracker error (pixels) against the rendered tip, per tracked frame of the surrogate clips.

    Reads the renderer's ground-truth sidecar: used for this statistic only, never for features.
    """
    rows = []
    for r in cl.itertuples():
        if r.truth is None or not isinstance(r.track, str) or not Path(r.truth).exists():
            continue
        tr = pd.read_parquet(r.track)
        gt = pd.read_csv(r.truth)
        n = min(len(tr), len(gt))
        err = np.hypot(tr["tip_u"].to_numpy()[:n] - gt["tip_u"].to_numpy()[:n], tr["tip_v"].to_numpy()[:n] - gt["tip_v"].to_numpy()[:n])
        rows.append(pd.DataFrame({"clip": r.clip, "frame": np.arange(n), "source": tr["source"].astype(str).to_numpy()[:n], "error_px": err}))
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame(columns=["clip", "frame", "source", "error_px"])

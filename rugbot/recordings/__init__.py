"""The real domain: overhead clips -> tracked hook -> the 13-feature frame table (paper §3.2, §3.4).

Two sources go through exactly the same code:

* **recorded** -- ``recordings.clips_dir`` names a folder of videos (``.mp4``/``.avi``), one
  boundary file per video (``<stem>.labels.csv``, see :mod:`rugbot.recordings.labels`) and a
  calibration file (``recordings.calibration`` or ``<clips_dir>/calibration.json``);
* **surrogate** -- when no folder is given, :mod:`rugbot.recordings.surrogate` renders the clips
  (video, boundary file, calibration) into the cache first.

Each video is tracked (:func:`rugbot.tracking.track_video`, cached by the video's content hash
and the tracking parameters), its boundary file is checked against its frame count, and clips
under ``tracking.coverage_threshold`` are excluded with the reason logged. A clip that cannot be
read (bad video, boundary file or calibration) is excluded the same way, with one line naming
the file, and the others go on.

Real-domain features (Table 1): hook_x, hook_y from the track, normalised to the warp-frame box;
hook_vx, hook_vy its per-frame difference; hook_engaged by the simulator's own rule
(:meth:`rugbot.warp.Warp.engaged`) applied to the tracked position; orientation, gripper and the
five joints zero. Frames the tracker could not cover hold the last tracked position (the paper
does not say; this keeps every labelled frame, so windows stay consecutive), and their velocity
is then zero.
"""
from __future__ import annotations

import hashlib
import logging
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.cache import atomic_path, cache_dir, check_sealed, data_stage, read_parquet_checked, seal
from rugbot.workers import die_with_parent
from rugbot.features import FEATURE_NAMES, FRAME_COLUMNS, validate_frame_table
from rugbot.params import Params, stable_hash
from rugbot.recordings.labels import LabelError, frame_labels, read_boundaries, write_boundaries
from rugbot.warp import Warp

log = logging.getLogger("rugbot.recordings")
VIDEO_SUFFIXES = (".mp4", ".avi")
CLIP_COLUMNS = ("clip", "source", "split", "video", "labels", "calibration", "truth", "frames",
                "aruco", "tape", "interp", "untracked", "coverage", "excluded", "reason", "track")
TRACKER_VERSION = 3  # bump when the tracker's output for the same inputs changes


class RecordingsError(ValueError):
    """A recordings folder that cannot be used at all (one line naming the folder or file)."""


def file_hash(path: str | Path, n: int = 16) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:n]


def split_of(stems: list[str], p: Params) -> dict[str, str]:
    """Clip stem -> train/val/test: the file lists in params, else name order with the split counts."""
    rp = p.recordings
    if rp.train_files is not None:
        out = {}
        for split, names in (("train", rp.train_files), ("val", rp.val_files), ("test", rp.test_files)):
            for nm in names:
                out[Path(nm).stem if Path(nm).suffix.lower() in VIDEO_SUFFIXES else nm] = split
        return {s: out[s] for s in stems if s in out}
    stems = sorted(stems)
    s = rp.split
    if len(stems) != s.train + s.val + s.test:
        raise RecordingsError(f"recordings: {len(stems)} clips found but split is {s.train}/{s.val}/{s.test}; "
                              f"set recordings.split (and n_clips) or list train_files/val_files/test_files")
    return {nm: ("train" if i < s.train else "val" if i < s.train + s.val else "test") for i, nm in enumerate(stems)}


# ---------------------------------------------------------------------------------------------
# The clip list: render (surrogate) or find (recorded), then track with caching
# ---------------------------------------------------------------------------------------------


def _jobs(p: Params) -> list[dict]:
    rp = p.recordings
    if rp.clips_dir is None:
        from rugbot import knot
        from rugbot.recordings import surrogate
        from rugbot.tracking import write_calibration
        try:                                  # a choreography the person cannot tie stops here, before any clip
            knot.KNOT.check(p.warp)
        except knot.ChoreographyError as e:
            raise RecordingsError(f"surrogate: {e}") from None
        d = cache_dir("surrogate", surrogate.surrogate_key(p))
        calib = d / "calibration.json"
        if not calib.exists():
            write_calibration(calib, surrogate.calibration(rp, p.warp, p.tracking.aruco_dictionary, p.tracking.marker_ids))
        names = [f"clip_{i:03d}" for i in range(rp.n_clips)]
        split = split_of(names, p)
        pj = p.model_dump(mode="json")
        return [{"clip": nm, "source": "surrogate", "split": split[nm], "video": str(d / f"{nm}.mp4"),
                 "labels": str(d / f"{nm}.labels.csv"), "truth": str(d / f"{nm}.truth.csv"), "calibration": str(calib),
                 "render": {"params": pj, "name": nm, "dir": str(d), "index": i,
                            "seed": int(stable_hash([p.seed, i]), 16) % (2 ** 31)}}
                for i, nm in enumerate(names)]
    folder = _folder(p)
    if not folder.is_dir():
        raise RecordingsError(f"recordings.clips_dir: {folder}: no such folder")
    videos = sorted(f for f in folder.iterdir() if f.suffix.lower() in VIDEO_SUFFIXES)
    if not videos:
        raise RecordingsError(f"recordings.clips_dir: {folder}: no .mp4/.avi videos")
    if rp.calibration:
        calib = Path(rp.calibration)
        calib = calib if calib.is_absolute() else folder / calib
    else:
        cands = [folder / f"calibration{s}" for s in (".json", ".yaml", ".yml")]
        calib = next((c for c in cands if c.exists()), cands[0])
    split = split_of([v.stem for v in videos], p)
    unlisted = [v.name for v in videos if v.stem not in split]
    if unlisted:
        log.warning("recordings: %d video(s) in no split list, skipped: %s", len(unlisted), ", ".join(unlisted[:5]))
    return [{"clip": v.stem, "source": "recorded", "split": split[v.stem], "video": str(v),
             "labels": str(v.with_name(v.stem + ".labels.csv")), "truth": None, "calibration": str(calib), "render": None}
            for v in videos if v.stem in split]


def _track_key(video: str, calib: str, p: Params) -> str:
    return stable_hash({"v": TRACKER_VERSION, "video": file_hash(video), "calib": file_hash(calib),
                        "tracking": p.tracking.model_dump(mode="json")})


_CLIP_FILES = ("video", "labels", "truth")   # what the surrogate renders for one clip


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


def clips(params: Params, progress: bool = True) -> pd.DataFrame:
    """Per clip: video, boundary file, split, coverage split, excluded-or-not and why.

    Renders (surrogate) and tracks what is not cached yet, ``recordings.surrogate.workers`` /
    ``tracking.workers`` processes at a time.
    """
    p = params
    jobs = _jobs(p)
    pj = p.model_dump(mode="json")
    workers = p.recordings.surrogate.workers if p.recordings.clips_dir is None else p.tracking.workers
    with data_stage("recordings") as stage:
        todo = [j for j in jobs if not _cached(j, p)]
        stage["generated"] = bool(todo)
        recs = _clip_records(jobs, todo, pj, workers, progress)
    df = pd.DataFrame(recs, columns=list(CLIP_COLUMNS)).sort_values("clip").reset_index(drop=True)
    for r in df.itertuples():
        if r.excluded:
            log.warning("excluded %s: %s", r.clip, r.reason)
    return df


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
        with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=get_context("spawn"),
                                 initializer=die_with_parent, initargs=(os.getpid(),)) as ex:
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


# ---------------------------------------------------------------------------------------------
# The real-domain frame table
# ---------------------------------------------------------------------------------------------


def features_from_track(track: pd.DataFrame, warp: Warp) -> np.ndarray:
    """(n, 13) float32 features of one tracked clip (Table 1: the sim-only columns are zero)."""
    xy = track[["x", "y"]].astype(float).copy()
    xy = xy.ffill().bfill().to_numpy()
    if not np.isfinite(xy).all():
        xy = np.nan_to_num(xy, nan=0.5)
    v = np.vstack([np.zeros((1, 2)), np.diff(xy, axis=0)])
    f = np.zeros((len(xy), len(FEATURE_NAMES)), dtype=np.float32)
    ix = {n: i for i, n in enumerate(FEATURE_NAMES)}
    f[:, ix["hook_x"]], f[:, ix["hook_y"]] = xy[:, 0], xy[:, 1]
    f[:, ix["hook_vx"]], f[:, ix["hook_vy"]] = v[:, 0], v[:, 1]
    f[:, ix["hook_engaged"]] = warp.engaged(xy[:, 0], xy[:, 1])
    return f


def features_with_orientation(track: pd.DataFrame, warp: Warp) -> np.ndarray:
    """Option (not in the paper): hook_dx, hook_dy from the ArUco pose (tip-to-handle, image), held between detections."""
    f = features_from_track(track, warp)
    d = track[["handle_dx", "handle_dy"]].astype(float).ffill().fillna(0.0).to_numpy()
    ix = {n: i for i, n in enumerate(FEATURE_NAMES)}
    f[:, ix["hook_dx"]], f[:, ix["hook_dy"]] = d[:, 0], d[:, 1]
    return f


def dataset(params: Params, progress: bool = True) -> pd.DataFrame:
    """The real-domain frame table (domain "real"), excluded clips absent; cached by its inputs."""
    p = params
    cl = clips(p, progress=progress)
    use = cl[~cl["excluded"]]
    key = stable_hash({"v": TRACKER_VERSION, "warp": p.warp.model_dump(mode="json"),
                       "orient": p.tracking.orientation_from_aruco,
                       "clips": [[r.clip, r.source, r.split, Path(r.track).name, file_hash(r.labels)] for r in use.itertuples()]})
    path = cache_dir("real") / f"frames-{key}.parquet"
    with data_stage("recordings") as stage:
        if (df := read_parquet_checked(path, "real frame table cache")) is not None:
            return df
        stage["generated"] = True
        return _build_frame_table(p, use, cl, path)


def _build_frame_table(p: Params, use: pd.DataFrame, cl: pd.DataFrame, path: Path) -> pd.DataFrame:
    """Features and labels of every usable clip, validated and cached at ``path``."""
    warp = Warp(p.warp)
    parts = []
    for r in use.itertuples():
        tr = pd.read_parquet(r.track)
        lab = frame_labels(read_boundaries(r.labels, n_frames=len(tr), clip=r.clip, fsm="ignore"))   # warned at clips()
        f = (features_with_orientation if p.tracking.orientation_from_aruco else features_from_track)(tr, warp)
        d = pd.DataFrame(f, columns=list(FEATURE_NAMES))
        d.insert(0, "label", lab.astype(np.int64))
        d.insert(0, "split", r.split)
        d.insert(0, "frame", np.arange(len(tr), dtype=np.int64))
        d.insert(0, "episode", r.clip)
        d.insert(0, "source", r.source)
        d.insert(0, "domain", "real")
        parts.append(d)
    if not parts:
        raise RecordingsError(f"recordings: no usable clips ({len(cl)} excluded; see the log)")
    df = pd.concat(parts, ignore_index=True)[list(FRAME_COLUMNS)]
    validate_frame_table(df, "real frame table")
    with atomic_path(path) as tmp:
        df.to_parquet(tmp, index=False)
    seal(path)
    return df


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


# ---------------------------------------------------------------------------------------------
# Beyond the paper (notebook 09): a second demonstrator and a second annotator (§5.4, 1-2)
# ---------------------------------------------------------------------------------------------
FIRST = "A"       # the demonstrator of the main clips (surrogate), or of clips a demonstrators.csv leaves unnamed


def second_demonstrator(params: Params, progress: bool = True) -> tuple[pd.DataFrame, pd.DataFrame | None]:
    """The second surrogate person's clips (``beyond.second_demonstrator``; all test clips): the
    clip list as :func:`clips` gives it and their real-domain frame table (None when no clip is
    usable). They knot the same choreography; only the person's style differs. Rendered, tracked
    and cached like the first person's clips."""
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
    knot.KNOT.check(p.warp)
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
        todo = [j for j in jobs if not _cached(j, pb)]
        stage["generated"] = bool(todo)
        recs = _clip_records(jobs, todo, pj, p.recordings.surrogate.workers, progress)
        cl = pd.DataFrame(recs, columns=list(CLIP_COLUMNS)).sort_values("clip").reset_index(drop=True)
        for r in cl.itertuples():
            if r.excluded:
                log.warning("second demonstrator: excluded %s: %s", r.clip, r.reason)
        use = cl[~cl["excluded"]]
        if use.empty:
            return cl, None
        fkey = stable_hash({"v": TRACKER_VERSION, "warp": p.warp.model_dump(mode="json"), "orient": p.tracking.orientation_from_aruco,
                            "clips": [[r.clip, Path(r.track).name, file_hash(r.labels)] for r in use.itertuples()]})
        path = cache_dir("real") / f"frames-second-{fkey}.parquet"
        if (df := read_parquet_checked(path, "second demonstrator frame table cache")) is not None:
            return cl, df
        stage["generated"] = True
        return cl, _build_frame_table(p, use, cl, path)


def demonstrators(params: Params, cl: pd.DataFrame) -> dict[str, str]:
    """Who performed each clip of ``cl``. Surrogate: the first person, ``A``. Recorded: from
    ``<clips_dir>/demonstrators.csv`` (columns ``clip,demonstrator``) when present, else ``A``
    for every clip; a row naming a clip that is not in the folder, a duplicate or an empty name is
    refused with the file and row named."""
    names = {c: FIRST for c in cl["clip"]}
    if params.recordings.clips_dir is None:
        return names
    path = _folder(params) / "demonstrators.csv"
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


def _folder(params: Params) -> Path:
    folder = Path(params.recordings.clips_dir)
    if not folder.is_absolute():
        from rugbot.params import REPO_ROOT
        folder = REPO_ROOT / folder
    return folder


def second_annotations(params: Params, cl: pd.DataFrame) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """A second annotator's per-frame labels of the usable clips of ``cl``, and the clips refused
    (clip -> one-line reason naming the file).

    Surrogate: written from each clip's true labels (its truth sidecar) by the second annotator
    of ``beyond.second_annotator`` (:func:`rugbot.recordings.surrogate.annotator.annotate_late`),
    cached and sealed. Recorded: ``<clip>.labels2.csv`` beside each video when present; a file
    that does not cover the same clip (another clip's name, rows past or short of the clip's
    frames) is refused.
    """
    from rugbot.recordings.surrogate.annotator import annotate_late

    sa = params.beyond.second_annotator
    use = cl[~cl["excluded"]]
    out, refused = {}, {}
    if params.recordings.clips_dir is None:
        d = cache_dir("annotators", stable_hash({"clips": [[r.clip, file_hash(r.truth)] for r in use.itertuples()],
                                                 "annotator": sa.model_dump(mode="json"), "seed": params.seed, "v": 1}))
    for i, r in enumerate(use.itertuples()):
        if params.recordings.clips_dir is None:
            path = d / f"{r.clip}.labels2.csv"
            if not check_sealed(path, f"second annotator of {r.clip}"):
                truth = pd.read_csv(r.truth)["label"].to_numpy().astype(np.int64)
                rng = np.random.default_rng(int(stable_hash([params.seed, "second annotator", r.clip]), 16) % (2 ** 31))
                rows = annotate_late(truth, rng, sa.delay_s * params.recordings.fps, sa.jitter_sd_frames)
                write_boundaries(path, r.clip, rows)
                seal(path)
        else:
            path = Path(r.video).with_name(Path(r.video).stem + ".labels2.csv")
            if not path.exists():
                continue
        try:
            out[r.clip] = frame_labels(read_boundaries(path, n_frames=int(r.frames), clip=r.clip, fsm="ignore"))
        except LabelError as e:
            refused[r.clip] = str(e)
            log.warning("second annotator: refused %s", e)
    return out, refused

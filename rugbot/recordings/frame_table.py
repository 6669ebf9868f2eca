"""The real-domain frame table (domain "real"): features and labels of every usable clip, cached.

The table is keyed by the warp, the orientation option, the tracker noise added (params
``assumptions.tracker_noise_mm``, only when it is not 0) and, per clip, its name, source, split,
track cache entry and boundary file's content; it is validated like the synthetic one
(:func:`rugbot.features.validate_frame_table`) and sealed.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.cache import atomic_path, cache_dir, data_stage, file_sha256, read_parquet_checked, seal
from rugbot.features import FEATURE_NAMES, FRAME_COLUMNS, validate_frame_table
from rugbot.params import Params, stable_hash
from rugbot.recordings.catalogue import RecordingsError
from rugbot.recordings.features import features_from_track, features_with_orientation, with_tracker_noise
from rugbot.recordings.labels import frame_labels, read_boundaries
from rugbot.recordings.tracked import TRACKER_VERSION, clips
from rugbot.warp import Warp


def dataset(params: Params, progress: bool = True) -> pd.DataFrame:
    """The real-domain frame table (domain "real"), excluded clips absent; cached by its inputs."""
    p = params
    cl = clips(p, progress=progress)
    use = cl[~cl["excluded"]]
    key = stable_hash({"v": TRACKER_VERSION, "warp": p.warp.model_dump(mode="json"),
                       "orient": p.tracking.orientation_from_aruco, **p.assumptions.changed("tracker_noise_mm"),
                       "clips": [[r.clip, r.source, r.split, Path(r.track).name, file_sha256(r.labels, 16)]
                                 for r in use.itertuples()]})
    path = cache_dir("real") / f"frames-{key}.parquet"
    with data_stage("recordings") as stage:
        if (df := read_parquet_checked(path, "real frame table cache")) is not None:
            return df
        stage["generated"] = True
        return build_frame_table(p, use, cl, path)


def build_frame_table(p: Params, use: pd.DataFrame, cl: pd.DataFrame, path: Path) -> pd.DataFrame:
    """Features and labels of every usable clip of ``use`` (the clips of ``cl`` not excluded),
    validated and cached at ``path``."""
    warp = Warp(p.warp)
    parts = []
    for r in use.itertuples():
        tr = pd.read_parquet(r.track)
        if p.assumptions.tracker_noise_mm > 0:
            rng = np.random.default_rng(int(stable_hash([p.seed, r.clip, "tracker_noise"]), 16))
            tr = with_tracker_noise(tr, p.assumptions.tracker_noise_mm, warp, rng)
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

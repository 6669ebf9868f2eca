"""Which clips there are: a folder of recordings, or the surrogate clips to render, and their split.

* recorded -- ``recordings.clips_dir`` names a folder of videos (``.mp4``/``.avi``), one
  boundary file per video (``<stem>.labels.csv``) and a calibration file
  (``recordings.calibration`` or ``<clips_dir>/calibration.{json,yaml,yml}``);
* surrogate -- when no folder is given, ``recordings.n_clips`` clips ``clip_000``, ... to be
  rendered into the cache (their calibration is written there now).

:func:`clip_jobs` lists them as jobs (one dict a clip: its files, split and, for the surrogate,
what to render) for :mod:`rugbot.recordings.tracked`.
"""
from __future__ import annotations

import logging
from pathlib import Path

from rugbot.errors import RugbotError
from rugbot.cache import cache_dir
from rugbot.params import Params, stable_hash

log = logging.getLogger("rugbot.recordings")
VIDEO_SUFFIXES = (".mp4", ".avi")


class RecordingsError(RugbotError, ValueError):
    """A recordings folder that cannot be used at all (one line naming the folder or file)."""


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


def videos_in(folder: str | Path, what: str) -> list[Path]:
    """The videos (``.mp4``/``.avi``) of a clips folder in name order; RecordingsError naming ``what``
    and the folder when it is not a folder or holds none."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RecordingsError(f"{what}: {folder}: no such folder")
    videos = sorted(f for f in folder.iterdir() if f.suffix.lower() in VIDEO_SUFFIXES)
    if not videos:
        raise RecordingsError(f"{what}: {folder}: no .mp4/.avi videos")
    return videos


def clips_folder(params: Params) -> Path:
    """``recordings.clips_dir`` as a folder (a relative one from the repository root)."""
    folder = Path(params.recordings.clips_dir)
    if not folder.is_absolute():
        from rugbot.params import REPO_ROOT
        folder = REPO_ROOT / folder
    return folder


def clip_jobs(p: Params) -> list[dict]:
    """One job a clip: ``clip, source, split, video, labels, truth, calibration`` and ``render``
    (what the surrogate renders; None for a recorded clip)."""
    rp = p.recordings
    if rp.clips_dir is None:
        from rugbot import knot
        from rugbot.recordings import surrogate
        from rugbot.tracking import write_calibration
        try:                                  # a choreography the person cannot tie stops here, before any clip
            knot.knot_of(p).check(p.warp)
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
    folder = clips_folder(p)
    videos = videos_in(folder, "recordings.clips_dir")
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

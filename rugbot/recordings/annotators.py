"""A second annotator's boundary files of the same clips (beyond the paper: §5.4, 2; notebook 09)."""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from rugbot.cache import cache_dir, check_sealed, file_sha256, seal
from rugbot.params import Params, stable_hash
from rugbot.recordings.labels import LabelError, frame_labels, read_boundaries, write_boundaries

log = logging.getLogger("rugbot.recordings")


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
        d = cache_dir("annotators", stable_hash({"clips": [[r.clip, file_sha256(r.truth, 16)] for r in use.itertuples()],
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

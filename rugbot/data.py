"""The one frame table the models train on: synthetic episodes + real (or surrogate) clips."""
from __future__ import annotations

import pandas as pd

from rugbot.features import FRAME_COLUMNS, validate_frame_table
from rugbot.params import Params


def frame_table(params: Params, progress: bool = True) -> pd.DataFrame:
    """Concatenate :func:`rugbot.sim.dataset` and :func:`rugbot.recordings.dataset` (both cached)."""
    from rugbot import recordings, sim

    parts = [sim.dataset(params, progress=progress), recordings.dataset(params, progress=progress)]
    df = pd.concat([p[list(FRAME_COLUMNS)] for p in parts], ignore_index=True)
    validate_frame_table(df, "frame table (sim + real)")
    return df

"""MuJoCo knot-cycle simulator of the SO-101 with a hook end-effector (paper §3.3, Figure 5).

Public API::

    rugbot.sim.dataset(params, progress=True) -> DataFrame     # cached synthetic frame table
    rugbot.sim.validation_report(params)      -> DataFrame     # every attempt, with rejection reasons
    rugbot.sim.validation_counts(report)      -> DataFrame     # accepted / rejected per reason
    rugbot.sim.class_counts(df)               -> DataFrame     # frames per class
    rugbot.sim.replay(params, index)          -> Episode       # one accepted episode again (for figures)

Modules: :mod:`.scene` (MjSpec composition, overhead camera), :mod:`.ik`, :mod:`.primitives`,
:mod:`.episode` (plan, simulate, record, validate), :mod:`.table` (the dataset), :mod:`.yarn` and
:mod:`.render` (Figure 5 and the feature trace; rendering is never needed for the features).
"""
from rugbot.sim.table import (CODE_VERSION, SimDatasetError, class_counts, dataset, replay, validation_counts,
                              validation_report)

__all__ = ["CODE_VERSION", "SimDatasetError", "class_counts", "dataset", "replay", "validation_counts", "validation_report"]

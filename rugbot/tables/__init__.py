"""Every table and figure of the model sections, one module per section of the paper.

=================  ==========  ====================================================================
module             notebook    what it builds
=================  ==========  ====================================================================
``table2``         04          §4.1 Table 2: the kinematic rows, the vision rows merged in, the run
                               summary and the training curves
``table3``         05          §4.2 Table 3: the feature ablations, their Δ figure and description
``table4``         06          §4.3 Table 4 (the training regimes) and every architecture trained
                               on real clips only, their figure and description
``seeds``          07          §4.4: the mixed Transformer per seed
``fig6``           08          §5.3 Figure 6: the confusion matrix and its per-class tables
``claims``         00          ``REPRODUCTION.md``'s claims table: one row per claim, one evaluator
``why``            10, 00      the claims' *why* column, read from notebook 10's diagnostics, and
                               notebook 10's figure
=================  ==========  ====================================================================

Each section builder takes one section's results (:func:`rugbot.grid.run_section`) and returns a
DataFrame (or a figure) with our numbers beside the paper's (:mod:`rugbot.paper`). Intervals
are 95% bootstrap intervals over test clips (:meth:`rugbot.runs.RunResult.ci`); ``n_boot = 0``
leaves them blank.
"""
from __future__ import annotations

import pandas as pd


def ci(r, n_boot: int) -> tuple[float, float]:
    """The 95% interval of ``r``'s test macro-F1, or (nan, nan) when ``n_boot`` is 0."""
    return r.ci(n_boot) if n_boot else (float("nan"), float("nan"))


def train_windows_column(values) -> pd.Series:
    """Ints, or None where nothing was trained: an object column, so .csv and .md show a blank."""
    return pd.Series([None if v is None or v != v else int(v) for v in values], dtype=object)


def signed(v: float) -> str:
    """A difference as the paper prints it: ``+0.236``, ``−0.132`` (a typographic minus)."""
    return f"{v:+.3f}".replace("-", "−")

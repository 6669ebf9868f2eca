"""Typed, validated parameters: one YAML file per profile (``params/paper.yaml``, ``params/quick.yaml``).

Every number of the paper's methods lives here and nowhere else. Loading refuses an unknown
key, a wrong type or an out-of-range value with one line that names the file, the key path
and what is allowed, e.g.::

    params/quick.yaml: train.epochs: must be >= 1 (got 0)

Each section is its own pydantic model; sections are owned by the part of ``rugbot`` that
reads them (``sim`` by :mod:`rugbot.sim`, ``tracking`` by :mod:`rugbot.tracking`, ...). One module
a job: :mod:`~rugbot.params.data` (warp, sim, recordings, tracking, the data's assumptions), :mod:`~rugbot.params.learning`
(windows, training, models, experiments), :mod:`~rugbot.params.analysis` (vision, notebooks 09-10),
:mod:`~rugbot.params.files` (YAML, base files, overrides, one-line errors); this module holds the
whole :class:`Params` and :func:`load`.
"""
from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from pydantic import Field, PrivateAttr, ValidationError, field_validator, model_validator

from rugbot.params.analysis import (BeyondParams, ClosedLoopParams, DataVolumeParams, DomainParams, FaultRates,
                                    SecondAnnotatorParams, SecondDemonstratorParams, SensitivityParams, VariantParams, VisionParams)
from rugbot.params.base import PARAMS_DIR, PROFILES, REPO_ROOT, ParamsError, _Section, stable_hash
from rugbot.params.data import (ARUCO_DICTIONARIES, AssumptionParams, RecordingsParams, SimDurations, SimParams, SplitParams,
                                SurrogateParams, TrackingParams, WarpParams)
from rugbot.params.files import _find, _one_line, _read_raw, apply_overrides
from rugbot.params.learning import (ATTENTIONS, DEVICES, FUSED_MAX_FRAMES, FUSED_MAX_HEAD_DIM, LSTM_KERNELS, MODELS,
                                    NEURAL_MODELS, REGIMES, SPEED_OPTIONS, WEIGHTS, Attention, Conv1DParams, Device,
                                    DropoutMasks, ExperimentParams, LogRegParams, LSTMParams, LstmKernel, ModelParams,
                                    Precision, TrainParams, TransformerParams, Weights, WindowParams, faithful_train)


# the package's surface: every section's class and the names other modules read from ``rugbot.params``
__all__ = ["ARUCO_DICTIONARIES", "ATTENTIONS", "AssumptionParams", "Attention", "BeyondParams", "Conv1DParams", "DEVICES", "Device",
           "DropoutMasks", "ExperimentParams", "FUSED_MAX_FRAMES", "FUSED_MAX_HEAD_DIM", "LSTMParams", "LSTM_KERNELS",
           "LogRegParams", "LstmKernel", "MODELS", "ModelParams", "NEURAL_MODELS", "PARAMS_DIR", "PROFILES", "Params",
           "ParamsError", "Precision", "REGIMES", "REPO_ROOT", "RecordingsParams", "SPEED_OPTIONS", "SecondAnnotatorParams",
           "SecondDemonstratorParams", "SensitivityParams", "ClosedLoopParams", "DataVolumeParams", "DomainParams", "FaultRates", "SimDurations", "SimParams", "SplitParams", "SurrogateParams",
           "TrackingParams", "TrainParams", "TransformerParams", "VariantParams", "VisionParams", "WEIGHTS", "WarpParams", "Weights",
           "WindowParams", "apply_overrides", "faithful_train", "load", "stable_hash"]


class Params(_Section):
    profile: str = Field(description="name of the profile this file describes (letters, digits, _ . -)")
    seed: int = Field(0, ge=0, description="master seed for data generation")
    warp: WarpParams = WarpParams()
    sim: SimParams = SimParams()
    recordings: RecordingsParams = RecordingsParams()
    tracking: TrackingParams = TrackingParams()
    assumptions: AssumptionParams = AssumptionParams()
    windows: WindowParams = WindowParams()
    train: TrainParams = TrainParams()
    models: ModelParams = ModelParams()
    experiments: ExperimentParams = ExperimentParams()
    vision: VisionParams = VisionParams()
    domain: DomainParams = DomainParams()
    beyond: BeyondParams = BeyondParams()
    sensitivity: SensitivityParams = SensitivityParams()
    closed_loop: ClosedLoopParams = ClosedLoopParams()
    data_volume: DataVolumeParams = DataVolumeParams()

    # where these params came from (set by :func:`load`): a built-in profile file, and the overrides applied
    _builtin: bool = PrivateAttr(default=False)
    _overrides: dict = PrivateAttr(default_factory=dict)

    @field_validator("profile")
    @classmethod
    def _profile_name(cls, v):
        import re
        if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}", v) or v in (".", ".."):
            raise ValueError(f"must be a name of letters, digits, '_', '.' or '-' (it names out/<profile>/), not a path (got {v!r})")
        return v

    @model_validator(mode="after")
    def _consistent(self):
        """Values that are fine one by one but not together."""
        if self.sim.knots_per_episode > self.warp.n_pairs:
            raise ValueError(f"sim.knots_per_episode ({self.sim.knots_per_episode}) exceeds warp.n_pairs "
                             f"({self.warp.n_pairs}): an episode ties its knots on consecutive pairs of one row")
        n, k = self.warp.n_pairs, self.sim.knots_per_episode
        self.assumptions.check_start(n, k)
        if self.data_volume.render_episodes > self.sim.episodes:
            raise ValueError(f"data_volume.render_episodes ({self.data_volume.render_episodes}) exceeds sim.episodes "
                             f"({self.sim.episodes}): only simulated episodes can be rendered")
        for name, var in self.sensitivity.variants.items():
            self.variant_assumptions(name).check_start(n, k, f"sensitivity.variants.{name}.start_pair")
        if self.train.attention == "fused":
            head = self.models.transformer.d_model // self.models.transformer.heads
            if self.windows.width > FUSED_MAX_FRAMES or head > FUSED_MAX_HEAD_DIM:
                raise ValueError(f"train.attention: fused takes windows.width <= {FUSED_MAX_FRAMES} and "
                                 f"models.transformer.d_model / heads <= {FUSED_MAX_HEAD_DIM} (got {self.windows.width} "
                                 f"and {head}); use matmul")
        return self

    def variant_assumptions(self, name: str) -> AssumptionParams:
        """``assumptions`` with sensitivity variant ``name``'s changes ("baseline": as they stand)."""
        if name == "baseline":
            return self.assumptions
        if name not in self.sensitivity.variants:
            raise ParamsError(f"sensitivity.variants: no variant {name!r} (defined: "
                              f"{', '.join(self.sensitivity.variants) or 'none'})")
        return self.assumptions.model_copy(update=self.sensitivity.variants[name].changes())

    def hash(self) -> str:
        """Stable hash of every value (used in the run record)."""
        return stable_hash(self.model_dump(mode="json"))

    @property
    def overrides(self) -> dict:
        """The dotted-key overrides :func:`load` applied on top of the file ({} if none)."""
        return dict(self._overrides)

    @property
    def run_name(self) -> str:
        """The output folder's name: the profile for a built-in profile as it stands, else profile-<params hash>.

        Only ``params/paper.yaml`` without overrides is named ``paper`` (and so writes ``figures/``); a
        copied file or any override gets a name of its own, so no two different runs share a folder.
        """
        return self.profile if self._builtin and not self._overrides else f"{self.profile}-{self.hash()[:8]}"


def _validate(raw: dict, name: str) -> Params:
    try:
        # JSON mode + strict: "12" is not an int and "yes" is not a bool, but YAML lists are tuples.
        return Params.model_validate_json(json.dumps(raw, default=str), strict=True)
    except ValidationError as e:
        raise ParamsError(_one_line(name, e, Params)) from None


def load(path_or_profile: str | Path, overrides: Mapping[str, Any] | None = None) -> Params:
    """Load and validate a params file, or a profile name (``"paper"``, ``"quick"``), with optional overrides.

    ``overrides`` maps dotted keys to values (``{"windows.width": 7}``); they are validated exactly
    like the file, and an unknown key or a bad value is refused with one line naming it
    (``overrides: windows.widht: unknown key (allowed: width)``).
    """
    p = _find(path_or_profile)
    name = str(path_or_profile)
    raw = _read_raw(p, name)
    params = _validate(raw, name)
    if overrides:
        params = _validate(apply_overrides(raw, overrides), "overrides")
        params._overrides = {str(k): v for k, v in overrides.items()}
    try:
        params._builtin = p.resolve() == (PARAMS_DIR / f"{params.profile}.yaml").resolve() and params.profile in PROFILES
    except OSError:
        params._builtin = False
    return params

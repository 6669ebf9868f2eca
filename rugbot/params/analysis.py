"""The analysis sections beside the models: the vision baselines (§2.5), notebook 09's beyond-the-paper
measures, notebook 06's domain classifier and notebook 10's diagnostics of why ours differs."""
from __future__ import annotations

from typing import Literal

import re

from pydantic import Field, field_validator, model_validator

from rugbot.params.base import _Section
from rugbot.params.data import Loops, SplitParams, StartPair


class VisionParams(_Section):
    """Vision baselines (paper §2.5, Table 2 Group C). Weights are local: nothing is downloaded.

    Frames are sampled deterministically from the labelled real (or surrogate) frames: evenly
    strided over the train+val clips in (clip, frame) order; the fusion sample extends the probe
    sample (or is an evenly strided subset of it), so the two share their SigLIP embeddings.
    """

    siglip_dir: str = Field("weights/siglip-base-patch16-224",
                            description="local directory of google/siglip-base-patch16-224 (relative to the repo root)")
    smolvlm_dir: str = Field("weights/SmolVLM2-256M-Video-Instruct",
                             description="local directory of HuggingFaceTB/SmolVLM2-256M-Video-Instruct (relative to the repo root)")
    probe_frames: int = Field(3500, ge=10, le=1_000_000, description="labelled real train+val frames for the SigLIP probes and the appearance baseline (paper: ~3.5K)")
    fusion_frames: int = Field(3750, ge=10, le=1_000_000, description="labelled real train+val frames for fusion (paper: ~3.75K)")
    eval_test: bool = Field(True, description="also score every head on test-clip frames (strided at the same rate), marked 'test'")
    smolvlm_frames: int = Field(64, ge=1, le=100_000, description="frames of the zero-shot smoke test (paper: 64)")
    smolvlm_split: Literal["train", "val", "test"] = Field("val", description="clips the smoke-test frames are strided from")
    smolvlm_max_new_tokens: int = Field(12, ge=1, le=512, description="greedy decoding budget for one answer (a label name is a few tokens)")
    batch_size: int = Field(32, ge=1, le=4096, description="frames per SigLIP forward pass (no effect on results)")
    probe_C: float = Field(1.0, gt=0, le=1e6, description="linear probe / fusion LogisticRegression C (scikit-learn default)")
    probe_max_iter: int = Field(1000, ge=1, le=100_000, description="lbfgs iterations of the linear probe / fusion head")
    mlp_hidden: tuple[int, ...] = Field((256,), min_length=1, max_length=4,
                                        description="hidden widths of the MLP head; (256,) = two weight layers")
    mlp_max_iter: int = Field(300, ge=1, le=100_000, description="MLPClassifier Adam epochs")
    balanced: bool = Field(True, description="class-balanced weights for every head (paper §2.1 weighted loss)")
    hog_size: tuple[int, int] = Field((128, 96), description="appearance baseline: frames resized to (width, height) before HOG")

    @field_validator("hog_size")
    @classmethod
    def _hog_size(cls, v):
        if any(s < 16 or s > 2048 or s % 8 for s in v):
            raise ValueError(f"width and height must be multiples of 8 in 16..2048 (HOG cells of 8 px), got {v}")
        return v

    @field_validator("mlp_hidden")
    @classmethod
    def _mlp_hidden(cls, v):
        if any(h < 1 or h > 65536 for h in v):
            raise ValueError(f"hidden widths must be in 1..65536, got {v}")
        return v


class SecondAnnotatorParams(_Section):
    """A second, independent annotator of the surrogate clips (paper §5.4, limitation 2), marking the
    same true boundaries as the first with its own bias and jitter. Recorded clips: a user's
    ``<clip>.labels2.csv`` beside each video is read instead."""

    delay_s: float = Field(0.20, ge=-2, le=2, description="boundaries marked late by a person's simple visual reaction "
                                                          "time (~0.2 s: pressing a key when the next sub-action is seen "
                                                          "to start, while the clip plays)")
    jitter_sd_frames: float = Field(1.5, ge=0, le=50, description="sd of where that person's mark falls around the delay "
                                                                  "(reaction times vary by ~50-75 ms, 1-1.5 frames at 20 fps)")


class SecondDemonstratorParams(_Section):
    """A second surrogate person (paper §5.4, limitation 1): the same choreography (rugbot/knot.py),
    another style. Its clips are test clips only; the models are trained on the first person's."""

    n_clips: int = Field(10, ge=1, le=1000, description="clips rendered (the first person's test split has 10)")
    tempo: float = Field(1.3, gt=0.2, le=5, description="duration of every sub-action relative to the first person "
                                                        "(a less practised weaver is slower)")
    via_scatter: float = Field(0.8, ge=0, le=3, description="sd of the miss at each via point, as a fraction of its "
                                                            "tolerance (first person: 0.5; less practised: less precise)")
    hesitation_prob: float = Field(0.30, ge=0, le=1, description="chance a sub-action pauses at a via point (first: 0.15)")
    redo_loop_prob: float = Field(0.12, ge=0, le=1, description="chance a loop misses its thread and is tied again (first: 0.06)")
    handed: Literal["right", "left"] = Field("left", description="the hand that holds the hook: left mirrors the "
                                                                 "direction of the handle (the path of the tip is the knot's)")


class DomainParams(_Section):
    """Notebook 06, the sim-to-real gap: the sizes of its domain classifier (rugbot.domain), gradient-
    boosted trees that tell sim windows from real ones, cross-validated with folds grouped by
    recording. Sizes bound the notebook's time, not what it measures."""

    folds: int = Field(5, ge=2, le=20, description="folds, grouped by recording (episode or clip)")
    max_iter: int = Field(200, ge=10, le=5000, description="boosting iterations of each tree ensemble")
    bootstrap: int = Field(200, ge=0, le=10_000, description="recording resamples for the AUC's 95% interval")
    frames_per_domain: int = Field(20_000, ge=100, le=1_000_000, description="windows of each domain drawn, at most")


class BeyondParams(_Section):
    """Notebook 09, beyond the paper: segment metrics, FSM decoding, a second annotator and demonstrator."""

    overlaps: tuple[float, ...] = Field((0.10, 0.25, 0.50), min_length=1, max_length=10,
                                        description="IoU thresholds of the segmental F1@k (MS-TCN's 10, 25, 50 %)")
    min_duration_quantile: float = Field(0.05, ge=0, le=0.5, description="FSM decoding: a class's minimum duration is "
                                                                         "this quantile of its training segment lengths")
    second_annotator: SecondAnnotatorParams = SecondAnnotatorParams()
    second_demonstrator: SecondDemonstratorParams = SecondDemonstratorParams()

    @field_validator("overlaps")
    @classmethod
    def _overlaps(cls, v):
        if not all(0 < k <= 1 for k in v):
            raise ValueError(f"overlaps must lie in (0, 1] (got {list(v)})")
        return v


class VariantParams(_Section):
    """One variant of notebook 10's sensitivity grid: the assumptions it changes (``assumptions``'
    fields; the ones left out keep their value) and why a reader should care (:mod:`rugbot.sensitivity`)."""

    start_pair: StartPair | None = None
    loops: Loops | None = None
    tracker_noise_mm: float | None = Field(None, ge=0, le=50)
    why: str = Field(min_length=10, description="the variant's physical or procedural reason (printed beside its verdicts)")

    def changes(self) -> dict:
        """The assumptions this variant sets."""
        return {k: v for k, v in self.model_dump().items() if k != "why" and v is not None}


VARIANTS = {
    "fixed_start": VariantParams(
        start_pair=2, why="every run of knots starts at pair 2 (the warp's middle for 3 knots on 8 pairs), as a demonstrator "
                          "who always knots at one place on the frame; the paper does not say where its knots were tied"),
    "same_turn": VariantParams(
        loops="same_turn", why="both wraps turned the same way round, so LOOP_L is no longer LOOP_R's mirror image; not a "
                               "Ghiordes knot (its left tail would come up outside the left thread): a counterfactual path "
                               "that measures what the loops' mirror symmetry alone costs"),
    "tracker_noise": VariantParams(
        tracker_noise_mm=2.0, why="a phone's compressed, rolling-shutter video tracked less precisely than the rendered "
                                  "clips: 2 mm sd per axis (about 3 px) added to each tracked position, about the tracker's "
                                  "own median error on the surrogate clips (figures/tracking_error.md), so roughly doubled"),
}
GRID_MODELS = ("logreg_frame", "logreg_window", "transformer")
KNOWN_GRID_MODELS = ("logreg_frame", "logreg_window", "lstm", "conv1d", "transformer")


class SensitivityParams(_Section):
    """Notebook 10, why ours differs from the paper: the sizes of its diagnostics (rugbot.diagnostics)
    and the sensitivity grid (rugbot.sensitivity).

    The diagnostics' classifiers are gradient-boosted trees cross-validated with folds grouped by
    clip (or episode); their sizes bound notebook 10's time, not what it measures. The grid runs
    the baseline (``assumptions`` as they stand) and every variant on the same reduced data:
    ``clips`` surrogate clips (clip i is the same clip at every count, so the baseline's are the
    main run's first ones), ``sim_episodes`` episodes, at most ``train_windows`` training windows
    a run, one seed, the models of ``models`` and Table 3's ablations in ``ablation_regimes``."""

    folds: int = Field(5, ge=2, le=20, description="folds, grouped by recording, of the diagnostics' classifiers")
    max_iter: int = Field(200, ge=10, le=5000, description="boosting iterations of each diagnostic tree ensemble")
    bootstrap: int = Field(200, ge=0, le=10_000, description="clip resamples for the diagnostics' 95% intervals")
    pair_frames_per_class: int = Field(4000, ge=10, le=1_000_000, description="real frames of each class drawn for a "
                                                                               "class pair's separability")
    channel_frames: int = Field(20_000, ge=100, le=1_000_000, description="frames of each domain drawn for the channel "
                                                                           "information table")
    lstm_train_windows: int = Field(20_000, ge=500, le=10_000_000, description="training windows of each LSTM candidate "
                                    "and of the stated LSTM it is compared with (mixed, first seed)")
    workers: int = Field(2, ge=1, le=256, description="one-thread processes fitting the diagnostics' folds")
    variants: dict[str, VariantParams] = Field(default_factory=lambda: dict(VARIANTS),
                                               description="name -> the assumptions it changes and why; {} = no grid")
    clips: int = Field(20, ge=3, le=10_000, description="surrogate clips of each variant (the baseline's are the main "
                                                        "run's first ones; each variant renders its own)")
    split: SplitParams = Field(SplitParams(train=12, val=2, test=6), description="the grid's clip split (name order)")
    sim_episodes: int = Field(20, ge=1, le=100_000, description="simulated episodes of each variant")
    train_windows: int = Field(8_000, ge=500, le=10_000_000, description="training windows of each run of the grid (at most)")
    models: tuple[str, ...] = Field(GRID_MODELS, min_length=1, description="Table 2's models the grid trains (mixed); "
                                    "the Transformer is every other section's model")
    ablation_regimes: tuple[Literal["mixed", "real_only"], ...] = Field(("mixed",), description="regimes whose Table 3 "
                                                                        "single-group ablations the grid trains (() = none)")

    @field_validator("variants")
    @classmethod
    def _variant_names(cls, v):
        for name, var in v.items():
            if not re.fullmatch(r"[a-z][a-z0-9_]{0,31}", name) or name == "baseline":
                raise ValueError(f"variant {name!r}: a name of lower-case letters, digits and '_' other than 'baseline' "
                                 "(the grid's row of the assumptions as they stand)")
            if not var.changes():
                raise ValueError(f"variant {name!r} changes no assumption (set start_pair, loops or tracker_noise_mm)")
        return v

    @field_validator("models")
    @classmethod
    def _grid_models(cls, v):
        bad = [m for m in v if m not in KNOWN_GRID_MODELS]
        if bad:
            raise ValueError(f"unknown model(s) {bad} (allowed: {', '.join(KNOWN_GRID_MODELS)})")
        if "transformer" not in v:
            raise ValueError("must include transformer (Tables 3 and 4 and Figure 6 read it)")
        return v

    @model_validator(mode="after")
    def _split_adds_up(self):
        s = self.split
        if s.train + s.val + s.test != self.clips:
            raise ValueError(f"split.train + split.val + split.test ({s.train}+{s.val}+{s.test}) must equal clips ({self.clips})")
        return self


class FaultRates(_Section):
    """Per commanded instance of a sub-action the fault can strike, the chance that it does
    (rugbot.closed_loop; the physical reasons are there). Rates are a design of the measurement,
    not of a real arm: about one fault a knot, so every fault kind is seen often enough in a few
    dozen episodes for its detection rate to be measured."""

    loop_miss: float = Field(0.15, ge=0, le=1, description="a loop placed beside its thread (LOOP_R, LOOP_L)")
    yarn_drop: float = Field(0.15, ge=0, le=1, description="the gripper opens as PULL starts: the yarn is dropped (PULL)")
    stall: float = Field(0.05, ge=0, le=1, description="the arm stops partway, set-points frozen (GRASP .. BEAT)")


class ClosedLoopParams(_Section):
    """Notebook 11, the classifier as the knot FSM's sensor in simulation (rugbot.closed_loop).

    Episodes are the simulator's, with their own indices (apart from the training episodes);
    thresholds are chosen on the ``val_episodes`` and everything is scored on the other
    ``test_episodes``. ``joint_noise_rad`` is the arm's placement error in these episodes: the
    SO-101's STS3215 servos resolve 4096 steps a turn (0.0015 rad) and hold to a step or two;
    the training data's ``sim.joint_noise_rad`` (0.04 rad, ~1 cm at the hook) is a spread of
    postures for learning, at which no primitive meets the knot's millimetre tolerances."""

    val_episodes: int = Field(10, ge=1, le=10_000, description="episodes the thresholds are chosen on")
    test_episodes: int = Field(30, ge=1, le=10_000, description="episodes every supervisor is scored on")
    joint_noise_rad: float = Field(0.002, ge=0, le=0.2, description="per-instance joint offset of the arm (rad, sd)")
    fault_rates: FaultRates = FaultRates()
    loop_miss_m: float = Field(0.006, gt=0, le=0.05, description="how far outside its thread a missed loop is placed (m)")
    stall_phase: tuple[float, float] = Field((0.3, 0.7), description="the stall strikes at a uniform phase of the motion in this range")
    wait_frames: int = Field(10, ge=1, le=400, description="frames a classifier supervisor waits, beyond its model's lag "
                                                           "(half a window), for the commanded sub-action before it redoes it")
    max_attempts: int = Field(3, ge=1, le=10, description="attempts of one instance before the supervisor moves on")
    thresholds: tuple[float, ...] = Field(tuple(round(0.05 * i, 2) for i in range(1, 20)), min_length=1,
                                          description="candidate recognition thresholds (share of an instance's frames)")
    models: tuple[Literal["logreg_window", "conv1d", "transformer", "lstm", "logreg_frame"], ...] = Field(
        ("logreg_window", "conv1d", "transformer"), min_length=1, description="mixed models of the run store used as sensors")
    sensors: tuple[Literal["robot", "observer"], ...] = Field(("robot", "observer"), min_length=1,
                                                              description="robot: all 13 features; observer: x, y, vx, vy, engaged")
    bootstrap: int = Field(1000, ge=0, le=100_000, description="episode resamples for the 95% intervals")
    video_frames: int = Field(240, ge=0, le=100_000, description="frames of the example episode in closed_loop_episode.mp4 (0: none)")
    video_width: int = Field(320, ge=64, le=1920, description="the video's width (pixels; height 3/4 of it)")

    @field_validator("stall_phase")
    @classmethod
    def _phase(cls, v):
        if not 0 < v[0] <= v[1] < 1:
            raise ValueError(f"must be two phases 0 < a <= b < 1 (got {list(v)})")
        return v

    @field_validator("thresholds")
    @classmethod
    def _thresholds(cls, v):
        if any(not 0 < t <= 1 for t in v):
            raise ValueError(f"every threshold must be in (0, 1] (got {list(v)})")
        return tuple(sorted(set(v)))


class DataVolumeParams(_Section):
    """Notebook 12, the data-controlled comparison of kinematic and appearance features (paper §5.4
    limitation 3, §5.5 third direction; :mod:`rugbot.data_volume`).

    Every model is trained on the same frames at each size and scored on every real test frame.
    ``real_only``: ``size`` real training frames; ``mixed``: ``sim_share`` of them rendered sim
    frames and the rest real -- the real part is real_only's at the smaller size, so mixed(n) is
    real_only(n(1 - sim_share)) plus sim frames. The render budget (``render_episodes`` episodes,
    every ``render_every``-th frame) and the sizes are chosen for time, not for the result."""

    sizes: tuple[int, ...] = Field((700, 1400, 2800, 5600, 11200), min_length=2, max_length=12,
                                   description="training frames of each point of the curves (the paper's vision rows: ~3.5K)")
    sim_share: float = Field(0.5, gt=0, lt=1, description="share of rendered sim frames in the mixed regime's training frames")
    render_episodes: int = Field(12, ge=1, le=100_000, description="sim episodes rendered from the overhead camera (evenly strided over sim.episodes)")
    render_every: int = Field(2, ge=1, le=1000, description="every k-th frame of a rendered episode is rendered")
    models: tuple[Literal["logreg_window", "conv1d", "transformer", "lstm", "logreg_frame"], ...] = Field(
        ("logreg_window", "conv1d", "transformer"), min_length=1, description="kinematic models of the curves")
    domain_frames: int = Field(3000, ge=10, le=1_000_000, description="frames of each domain for the HOG domain classifier")
    bootstrap: int = Field(1000, ge=0, le=100_000, description="test-clip resamples for the 95% intervals")

    @field_validator("sizes")
    @classmethod
    def _sizes(cls, v):
        if any(s < 20 or s > 10_000_000 for s in v) or list(v) != sorted(set(v)):
            raise ValueError(f"must be increasing training sizes, each in 20..10000000 (got {list(v)})")
        return v

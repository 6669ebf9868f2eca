"""Typed, validated parameters: one YAML file per profile (``params/paper.yaml``, ``params/quick.yaml``).

Every number of the paper's methods lives here and nowhere else. Loading refuses an unknown
key, a wrong type or an out-of-range value with one line that names the file, the key path
and what is allowed, e.g.::

    params/quick.yaml: train.epochs: must be >= 1 (got 0)

Each section is its own pydantic model; sections are owned by the part of ``rugbot`` that
reads them (``sim`` by :mod:`rugbot.sim`, ``tracking`` by :mod:`rugbot.tracking`, ...).
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from collections.abc import Mapping
from typing import Any, Literal, get_args

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator, model_validator

from rugbot.errors import RugbotError
from rugbot.features import ABLATIONS

REPO_ROOT = Path(__file__).resolve().parent.parent
PARAMS_DIR = REPO_ROOT / "params"
PROFILES = ("paper", "quick")


class ParamsError(RugbotError, ValueError):
    """A params file that does not validate; ``str()`` is the one-line reason."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class WarpParams(_Section):
    """The miniature warp (shared by the simulator, the surrogate scene and calibration files).

    Defaults describe a small tabletop frame: 8 knot positions, each a pair of vertical warp
    threads, lying flat under an overhead camera.
    """

    n_pairs: int = Field(8, ge=1, le=64, description="warp-thread pairs = knots per row")
    pair_pitch_m: float = Field(0.028, gt=0, le=0.2, description="centre-to-centre distance of pairs")
    thread_gap_m: float = Field(0.010, gt=0, le=0.1, description="distance of the two threads of a pair")
    frame_width_m: float = Field(0.28, gt=0, le=2.0)
    frame_height_m: float = Field(0.20, gt=0, le=2.0)
    knot_row_y: float = Field(0.55, ge=0, le=1, description="knot row, as a fraction of frame height")
    engage_radius: float = Field(0.012, gt=0, le=0.5,
                                 description="hook tip within this normalised x-distance of a thread counts as engaged")
    engage_band: float = Field(0.15, gt=0, le=1,
                               description="... and within this normalised y-distance of the knot row")

    @model_validator(mode="after")
    def _fits(self):
        span = (self.n_pairs - 1) * self.pair_pitch_m + self.thread_gap_m
        if span >= self.frame_width_m:
            raise ValueError(f"n_pairs * pair_pitch_m ({span:.3f} m) must fit inside frame_width_m ({self.frame_width_m} m)")
        return self


class SimDurations(_Section):
    """Mean duration of each motion primitive (s): the robot's pace along the knot's paths.

    The paths are the task's (:mod:`rugbot.knot`); the pace is the robot's. One episode is one
    run of three knots -- the run the person's clips hold, so both domains knot the same pairs
    (:func:`rugbot.knot.start_pair`) -- in the paper's ~950 frames an episode (283,968 frames /
    299 episodes): 3 x 13.7 s + 2 ADVANCE + RESET = 47.5 s. Within a knot cycle the time goes
    where the robot must be careful: the loops carry the yarn around and under a thread (~5 cm of
    path at ~1.5 cm/s, so the servos stay within the knot's 3 mm tolerances), GRASP descends
    onto the yarn and waits ~0.3 s for the STS3215 jaw to close, PULL draws the tails 4 cm at
    ~2 cm/s so the knot tightens without the yarn slipping from the jaw; the 4 cm ADVANCE hop
    takes 1.6 s (2.4 cm/s), and BEAT's 14 cm of strokes and RESET's 22 cm return carry no yarn
    and go faster (6-7 cm/s). Path lengths: :func:`rugbot.knot.path_length_m`.
    """

    grasp: float = Field(2.6, gt=0.1, le=30, description="GRASP: take the yarn at the feeder (s)")
    loop_r: float = Field(3.25, gt=0.1, le=30, description="LOOP_R: loop around the right thread (s)")
    loop_l: float = Field(3.25, gt=0.1, le=30, description="LOOP_L: loop around the left thread (s)")
    pull: float = Field(2.3, gt=0.1, le=30, description="PULL: both tails toward the weaver (s)")
    beat: float = Field(2.3, gt=0.1, le=30, description="BEAT: two strokes against the previous row (s)")
    advance: float = Field(1.6, gt=0.1, le=30, description="ADVANCE: hop to the next pair (s)")
    reset: float = Field(3.2, gt=0.1, le=30, description="RESET: back to the rest pose (s)")


class SimParams(_Section):
    """Scripted SO-101 episodes (paper §3.3), read by :mod:`rugbot.sim`.

    Frame budget: an episode of 3 knots lasts 3 x 13.7 s + 2 ADVANCE + 1 RESET = 47.5 s, i.e.
    ~950 frames at 20 fps, so 299 episodes give ~284K frames (paper: 283,968 synthetic windows).
    """

    episodes: int = Field(299, ge=1, le=100_000, description="accepted episodes in the dataset")
    knots_per_episode: int = Field(3, ge=1, le=64, description="full knot cycles tied per episode, on consecutive "
                                   "pairs (rugbot.knot.start_pair); the same run as the person's clips hold; <= warp.n_pairs")
    fps: int = Field(20, ge=1, le=240, description="recording rate")
    timestep: float = Field(0.002, gt=0, le=0.02, description="physics step (s); 1 / (fps * timestep) must be a whole number")
    joint_noise_rad: float = Field(0.04, ge=0, le=1.0, description="sigma of the joint offset drawn per primitive "
                                   "instance and added to all its IK waypoints (rad)")
    feature_noise: float = Field(0.003, ge=0, le=1.0, description="sigma of Gaussian noise added to the continuous "
                                 "features at recording (engagement is recomputed from the noisy position)")
    durations_s: SimDurations = SimDurations()
    duration_jitter: float = Field(0.15, ge=0, lt=0.9, description="each primitive instance lasts its mean "
                                   "duration times a uniform factor in 1 +/- this")
    max_attempts: int = Field(8, ge=1, le=1000, description="fresh seeds tried for one episode before giving up")
    gripper_closed_below: float = Field(0.3, gt=0, le=1, description="validation: PULL needs gripper_open below this on every frame")
    joint_limit_margin_rad: float = Field(0.01, ge=0, le=0.5, description="validation: an arm joint this close to its limit is a limit hit")
    max_jump: float = Field(0.25, gt=0, le=1, description="validation: largest hook step per frame (normalised units); 0.25 = 70 mm in 50 ms, faster than the STS3215 servos can move the tip (~1.4 m/s)")
    workers: int = Field(2, ge=1, le=256, description="processes generating episodes")
    render_width: int = Field(640, ge=32, le=4096, description="overhead camera image width (px), also for Figure 5")
    render_height: int = Field(480, ge=32, le=4096, description="overhead camera image height (px)")

    @model_validator(mode="after")
    def _whole_steps_per_frame(self):
        spf = 1.0 / (self.fps * self.timestep)
        if abs(spf - round(spf)) > 1e-6:
            raise ValueError(f"timestep: 1 / (fps * timestep) must be a whole number of physics steps per frame "
                             f"(fps {self.fps}, timestep {self.timestep} give {spf:.3f})")
        return self


class SplitParams(_Section):
    train: int = Field(35, ge=1)
    val: int = Field(5, ge=1)
    test: int = Field(10, ge=1)


class SurrogateParams(_Section):
    """The surrogate demonstrator's human behaviour (rugbot.recordings.surrogate; geometry is documented there).

    Each value is set from the physical task, never tuned toward the paper's result numbers.
    """

    workers: int = Field(2, ge=1, le=256, description="processes rendering and tracking clips")
    tempo_sigma: float = Field(0.12, ge=0, le=2, description="lognormal sd of a per-clip tempo factor (a person is quicker or slower on a given day)")
    hesitation_prob: float = Field(0.15, ge=0, le=1, description="chance a sub-action pauses at a via point (a person checks the yarn)")
    redo_loop_prob: float = Field(0.06, ge=0, le=1, description="chance a loop misses the thread and is tied again (the label then repeats)")
    finger_occlusion_rate_hz: float = Field(0.25, gt=0, le=20, description="rate at which the index finger shifts over the fins (grip adjustments)")
    annotator_jitter_frames: int = Field(2, ge=0, le=50, description="max frames a human annotator's boundary differs from the true one")
    blur_samples: int = Field(3, ge=1, le=16, description="renders averaged into each frame (motion blur): the shutter is open (n-1)/(n*fps) s, "
                              "1/30 s at 3 and 20 fps, a typical indoor phone exposure; 1 = no blur")


class RecordingsParams(_Section):
    """Overhead clips: a user's own recordings, or the surrogate demonstrator (paper §3.2)."""

    clips_dir: str | None = Field(None, description="folder of recorded clips (mp4/avi + <clip>.labels.csv); null = render the surrogate")
    calibration: str | None = Field(None, description="warp calibration file for recorded clips (default: <clips_dir>/calibration.json)")
    n_clips: int = Field(50, ge=3, le=10_000)
    split: SplitParams = SplitParams()
    train_files: tuple[str, ...] | None = Field(None, description="clip file stems of the training split; null = the first split.train stems in name order")
    val_files: tuple[str, ...] | None = Field(None, description="validation clip stems; null = the next split.val stems")
    test_files: tuple[str, ...] | None = Field(None, description="test clip stems; null = the last split.test stems")
    fps: int = Field(20, ge=1, le=240)
    frames_per_clip: int = Field(335, ge=20, le=100_000, description="surrogate: target clip length (the clip holds as many whole knots as fit)")
    width: int = Field(640, ge=64, le=4096, description="surrogate render width; 640 px gives the 18 mm markers ~29 px, 320 px only ~14 px (too few to decode when tilted)")
    height: int = Field(480, ge=64, le=4096)
    surrogate: SurrogateParams = SurrogateParams()
    labels_fsm: Literal["warn", "refuse", "ignore"] = Field(
        "warn", description="boundary rows in an order the FSM of Figure 3 forbids: warn naming the rows, refuse the clip, or ignore")

    @model_validator(mode="after")
    def _split_adds_up(self):
        s = self.split
        if s.train + s.val + s.test != self.n_clips:
            raise ValueError(f"split.train + split.val + split.test ({s.train}+{s.val}+{s.test}) must equal n_clips ({self.n_clips})")
        lists = [self.train_files, self.val_files, self.test_files]
        if any(x is not None for x in lists):
            if any(x is None for x in lists):
                raise ValueError("train_files, val_files and test_files must be given together (or all null)")
            seen = [f for x in lists for f in x]
            dup = sorted({f for f in seen if seen.count(f) > 1})
            if dup:
                raise ValueError(f"clip(s) {dup} listed in more than one split")
        return self


ARUCO_DICTIONARIES = ("DICT_4X4_50", "DICT_4X4_100", "DICT_5X5_50", "DICT_5X5_100", "DICT_6X6_50", "DICT_ARUCO_ORIGINAL")


class TrackingParams(_Section):
    """Hook tracker (paper §3.2): ArUco fins, orange-tape fallback, gap filling."""

    aruco_dictionary: Literal[ARUCO_DICTIONARIES] = "DICT_4X4_50"
    marker_ids: tuple[int, int, int] = Field((0, 1, 2), description="ids printed on the three fins")
    tape_hsv_low: tuple[int, int, int] = Field((5, 150, 110), description="OpenCV HSV lower bound of the orange tape (H 0-179); "
                                               "S >= 150: PVC tape is > 200, the fringe where skin blurs into red yarn is 120-150")
    tape_hsv_high: tuple[int, int, int] = Field((22, 255, 255), description="OpenCV HSV upper bound of the orange tape")
    tape_min_area_px: int = Field(40, ge=1, le=100_000, description="smallest tape blob accepted (pixels): a partly hidden 18 x 6.6 mm band "
                                  "still shows >= 40 px at 1.6 px/mm; smaller blobs are noise")
    tape_min_solidity: float = Field(0.6, ge=0, le=1, description="smallest blob area / convex-hull area: a taped band is a solid blob, "
                                     "the thin orange fringe where a moving hand's edge blurs into red yarn is not")
    max_gap: int = Field(5, ge=0, le=100, description="interpolate gaps of at most this many frames")
    coverage_threshold: float = Field(0.80, ge=0, le=1, description="clips below this coverage are excluded")
    orientation_from_aruco: bool = Field(False, description="fill hook orientation from the ArUco pose (not in the paper)")
    workers: int = Field(2, ge=1, le=256, description="processes tracking recorded clips")

    @model_validator(mode="after")
    def _ranges(self):
        if len(set(self.marker_ids)) != 3:
            raise ValueError(f"marker_ids must be three different ids (got {list(self.marker_ids)})")
        for lo, hi, name in zip(self.tape_hsv_low, self.tape_hsv_high, "HSV"):
            if not (0 <= lo <= hi <= (179 if name == "H" else 255)):
                raise ValueError(f"tape_hsv_low/high {name}: need 0 <= low <= high <= {179 if name == 'H' else 255} (got {lo}, {hi})")
        return self


class WindowParams(_Section):
    width: int = Field(11, ge=1, le=201, description="W = 2k+1 frames centred on the labelled frame")

    @field_validator("width")
    @classmethod
    def _odd(cls, v):
        if v % 2 != 1:
            raise ValueError(f"must be odd (W = 2k+1), got {v}")
        return v


# The training engine's options: each list of names is read from its type, never typed again.
Precision = Literal["fp32", "bf16", "bf16_master", "auto"]
DropoutMasks = Literal["torch", "packed", "fused"]
Attention = Literal["sdpa", "matmul", "fused"]
LstmKernel = Literal["torch", "fused"]
Device = Literal["auto", "cpu", "cuda"]
Weights = Literal["last", "best_val", "swa", "ema"]
ATTENTIONS, LSTM_KERNELS, DEVICES, WEIGHTS = (get_args(t) for t in (Attention, LstmKernel, Device, Weights))


class TrainParams(_Section):
    """Neural training (paper §2.4): Adam 1e-3, batch 512, 12 epochs, weighted cross-entropy."""

    batch_size: int = Field(512, ge=1, le=1_000_000)
    lr: float = Field(1e-3, gt=0, le=1)
    epochs: int = Field(12, ge=1, le=10_000)
    seeds: tuple[int, ...] = Field((0, 1, 2), min_length=1, max_length=100)

    @field_validator("seeds")
    @classmethod
    def _seeds(cls, v):
        if any(x < 0 or x > 2 ** 31 - 1 for x in v):
            raise ValueError(f"seeds must be integers from 0 to 2^31-1 (got {list(v)})")
        dup = sorted({x for x in v if v.count(x) > 1})
        if dup:
            raise ValueError(f"seed(s) {dup} listed twice (each seed is one run)")
        return v
    precision: Precision = Field(
        "fp32", description="fp32 is the paper's; bf16 = per-op autocast; bf16_master = bf16 compute from fp32 master "
                            "weights cast once a step; auto = bf16_master where the CPU has native bf16 "
                            "(avx512_bf16/AMX), else fp32, and bf16 autocast on CUDA (named speed options, "
                            "rugbot/engine/)")
    center_token_only: bool = Field(False, description="Transformer: compute only the centre token in the last layer")
    dropout_masks: DropoutMasks = Field(
        "torch", description="Transformer dropout masks: torch's Bernoulli; the same Bernoulli(1-p) from packed random "
                             "bits; or fused: drawn, applied and recomputed in one C pass (needs a C compiler)")
    attention: Attention = Field(
        "sdpa", description="Transformer attention: F.scaled_dot_product_attention; two batched matmuls with the "
                            "softmax over keys in a key-major layout (faster for T = 11 on CPU; the same function); "
                            "or fused: the whole core (scores, softmax, dropout, values) in one C pass a direction, "
                            "read from and written to the projections' layouts (the same function; its dropout draws "
                            "like dropout_masks: fused; needs a C compiler, windows of at most 64 frames, "
                            "d_model / heads at most 128)")
    lstm_kernel: LstmKernel = Field(
        "torch", description="LSTM: torch's nn.LSTM (oneDNN on the CPU), or fused: each layer's input and weight-"
                             "gradient products as one matmul over all frames and the cells in C (the same function; "
                             "needs a C compiler)")
    device: Device = Field(
        "auto", description="auto = CUDA when torch sees a GPU, else the CPU; on CUDA the CPU-only options are left out")
    weights: Weights = Field(
        "last", description="which weights a run keeps: the last epoch's (the paper's), the epoch with the best "
                            "validation macro-F1, the mean of the last swa_epochs epochs' weights, or an exponential "
                            "moving average over ema_epochs epochs (named stabilising options, rugbot/engine/averaging.py)")
    swa_epochs: int = Field(4, ge=1, le=10_000, description="weights=swa: average the weights at the end of the last N "
                                                            "epochs (all epochs when there are fewer)")
    ema_epochs: float = Field(1.0, gt=0, le=10_000, description="weights=ema: the moving average's horizon in epochs "
                                                                "(decay 1 - 1/(ema_epochs x batches per epoch))")
    max_train_windows: int | None = Field(None, ge=1, description="subsample training windows (quick profile only)")
    bootstrap: int = Field(1000, ge=0, le=100_000, description="bootstrap resamples over test clips for the 95% interval")
    threads: int | None = Field(None, ge=1, le=1024, description="torch threads for one run; null = all cores")
    eval_batch_size: int = Field(8192, ge=1, le=1_000_000, description="windows per forward pass at evaluation (no effect on results)")


# the named speed options of train: each one's default in TrainParams is the paper's path (the
# faithful path is the code's default), so that path is read from there, never typed again
SPEED_OPTIONS = ("precision", "center_token_only", "dropout_masks", "attention", "lstm_kernel")

# the largest shape attention: fused computes (MAXK, MAXD in rugbot/native/attention.c, in vectors of 8 floats)
FUSED_MAX_FRAMES, FUSED_MAX_HEAD_DIM = 64, 128


def faithful_train() -> dict:
    """The paper's exact training path: every speed option at its default."""
    return {k: TrainParams.model_fields[k].default for k in SPEED_OPTIONS}


class LogRegParams(_Section):
    """scikit-learn LogisticRegression behind a StandardScaler, class_weight='balanced' (paper §2.4)."""

    C: float = Field(1.0, gt=0, le=1e6, description="inverse regularisation strength (scikit-learn default)")
    max_iter: int = Field(300, ge=1, le=100_000, description="lbfgs iterations")


class LSTMParams(_Section):
    hidden: int = Field(192, ge=1, le=8192)
    layers: int = Field(2, ge=1, le=16)


class Conv1DParams(_Section):
    channels: tuple[int, int] = (64, 128)
    kernel: int = Field(3, ge=1, le=51)

    @field_validator("channels")
    @classmethod
    def _sizes(cls, v):
        if not all(1 <= c <= 8192 for c in v):
            raise ValueError(f"channels must be between 1 and 8192 (got {list(v)})")
        return v


class TransformerParams(_Section):
    d_model: int = Field(128, ge=1, le=8192)
    layers: int = Field(2, ge=1, le=48)
    heads: int = Field(4, ge=1, le=128)
    ff: int = Field(256, ge=1, le=32768)
    dropout: float = Field(0.1, ge=0, lt=1, description="encoder dropout (PyTorch nn.TransformerEncoderLayer default; the paper names none)")
    positional: Literal["sinusoidal", "none"] = Field(
        "sinusoidal", description="position encoding added after the embedding (Vaswani et al. 2017: sinusoidal)")

    @model_validator(mode="after")
    def _heads_divide(self):
        if self.d_model % self.heads:
            raise ValueError(f"d_model ({self.d_model}) must be divisible by heads ({self.heads})")
        return self


class ModelParams(_Section):
    logreg: LogRegParams = LogRegParams()
    lstm: LSTMParams = LSTMParams()
    conv1d: Conv1DParams = Conv1DParams()
    transformer: TransformerParams = TransformerParams()


MODELS = ("logreg_frame", "logreg_window", "lstm", "conv1d", "transformer")
NEURAL_MODELS = ("lstm", "conv1d", "transformer")   # trained by rugbot.train
REGIMES = ("mixed", "real_only", "synthetic_only")


class ExperimentParams(_Section):
    models: tuple[Literal[MODELS], ...] = Field(MODELS, min_length=1)
    regimes: tuple[Literal[REGIMES], ...] = Field(REGIMES, min_length=1)
    ablations: tuple[Literal[tuple(ABLATIONS)], ...] = Field(tuple(ABLATIONS), min_length=1)

    @field_validator("models", "regimes", "ablations")
    @classmethod
    def _distinct(cls, v):
        dup = sorted({x for x in v if v.count(x) > 1})
        if dup:
            raise ValueError(f"listed twice: {', '.join(dup)}")
        return v

    @model_validator(mode="after")
    def _baseline_present(self):
        if "full" not in self.ablations:
            raise ValueError("ablations must include 'full' (every ablation is scored against it)")
        return self

    executor: Literal["local", "dask"] = "local"
    dask_address: str | None = Field(None, description="scheduler address of an existing Dask cluster")
    dask_timeout_s: float = Field(10, gt=0, le=600, description="give up on a Dask scheduler that does not answer within this")
    workers: int = Field(2, ge=1, le=256, description="local executor: independent runs in parallel")
    whole_grid_first: bool = Field(
        True, description="notebook 04 trains every section's runs in one pool, longest first, so no core idles "
                          "at the end of a section while another section's runs wait (05-08 then read the run store)")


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


class SensitivityParams(_Section):
    """Notebook 10, why ours differs from the paper: the sizes of its diagnostics (rugbot.diagnostics).

    The diagnostics' classifiers are gradient-boosted trees cross-validated with folds grouped by
    clip (or episode); their sizes bound notebook 10's time, not what it measures."""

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


class Params(_Section):
    profile: str = Field(description="name of the profile this file describes (letters, digits, _ . -)")
    seed: int = Field(0, ge=0, description="master seed for data generation")
    warp: WarpParams = WarpParams()
    sim: SimParams = SimParams()
    recordings: RecordingsParams = RecordingsParams()
    tracking: TrackingParams = TrackingParams()
    windows: WindowParams = WindowParams()
    train: TrainParams = TrainParams()
    models: ModelParams = ModelParams()
    experiments: ExperimentParams = ExperimentParams()
    vision: VisionParams = VisionParams()
    beyond: BeyondParams = BeyondParams()
    sensitivity: SensitivityParams = SensitivityParams()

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
        if self.train.attention == "fused":
            head = self.models.transformer.d_model // self.models.transformer.heads
            if self.windows.width > FUSED_MAX_FRAMES or head > FUSED_MAX_HEAD_DIM:
                raise ValueError(f"train.attention: fused takes windows.width <= {FUSED_MAX_FRAMES} and "
                                 f"models.transformer.d_model / heads <= {FUSED_MAX_HEAD_DIM} (got {self.windows.width} "
                                 f"and {head}); use matmul")
        return self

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


def stable_hash(obj, n: int = 16) -> str:
    """A short hash of a JSON-serialisable object that does not depend on dict order."""
    blob = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:n]


def _one_line(path: str, err: ValidationError) -> str:
    e = err.errors()[0]
    loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
    msg = e["msg"].removeprefix("Value error, ")
    if e["type"] == "extra_forbidden":
        parent = e["loc"][:-1]
        model = Params
        for p in parent:
            f = model.model_fields.get(str(p))
            model = f.annotation if f is not None and isinstance(f.annotation, type) else None
            if model is None:
                break
        allowed = ", ".join(model.model_fields) if model is not None else "see rugbot/params.py"
        msg = f"unknown key (allowed: {allowed})"
    elif e["type"] == "missing":
        msg = "required key is missing"
    else:
        got = e.get("input")
        if not isinstance(got, (dict, list)) and "got" not in msg:
            msg = f"{msg} (got {got!r})"
    extra = f" ({len(err.errors()) - 1} more)" if len(err.errors()) > 1 else ""
    return f"{path}: {loc}: {msg}{extra}"


def apply_overrides(raw: dict, overrides: Mapping[str, Any]) -> dict:
    """``raw`` (a params mapping) with dotted keys set: ``{"windows.width": 7, "train.epochs": 4}``."""
    if not isinstance(overrides, Mapping):
        raise ParamsError(f"overrides: must be a mapping of dotted keys to values (got {type(overrides).__name__})")
    out = json.loads(json.dumps(raw, default=str))
    for key, value in overrides.items():
        parts = str(key).split(".")
        if not all(parts):
            raise ParamsError(f"overrides: {key!r}: not a dotted key like 'train.epochs'")
        node = out
        for i, part in enumerate(parts[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ParamsError(f"overrides: {key}: {'.'.join(parts[:i + 1])} is a value, not a section")
            node = nxt
        node[parts[-1]] = json.loads(json.dumps(value, default=str))
    return out


def _validate(raw: dict, name: str) -> Params:
    try:
        # JSON mode + strict: "12" is not an int and "yes" is not a bool, but YAML lists are tuples.
        return Params.model_validate_json(json.dumps(raw, default=str), strict=True)
    except ValidationError as e:
        raise ParamsError(_one_line(name, e)) from None


def _find(path_or_profile: str | Path, relative_to: Path | None = None) -> Path:
    """The file of a profile name, a path (relative to ``relative_to``, the cwd or the repository)."""
    p = Path(path_or_profile)
    if str(path_or_profile) in PROFILES:
        return PARAMS_DIR / f"{path_or_profile}.yaml"
    if not p.is_absolute() and relative_to is not None and (relative_to / p).exists():
        return relative_to / p
    if not p.is_absolute() and not p.exists() and (REPO_ROOT / p).exists():
        return REPO_ROOT / p          # a repository-relative path, from anywhere (sections run in notebooks/)
    return p


def _merge(base: dict, top: dict) -> dict:
    """``top`` over ``base``, section by section (a mapping merges, anything else replaces)."""
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


class _StrictLoader(yaml.SafeLoader):
    """YAML for params files: a key given twice is an error (PyYAML keeps the last one silently),
    and ``1e-3`` is a float as in YAML 1.2 (PyYAML's YAML 1.1 rule wants ``1.0e-3``)."""


def _no_duplicates(loader, node, deep=False):
    seen = {}
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} given twice (lines {seen[key] + 1} and {key_node.start_mark.line + 1})",
                key_node.start_mark)
        seen[key] = key_node.start_mark.line
    return loader.construct_mapping(node, deep=deep)


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _no_duplicates)
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    __import__("re").compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"), list("-+0123456789"))


def _read_raw(p: Path, name: str, seen: tuple = ()) -> dict:
    """The file's mapping, with its ``base:`` (a profile or a file it states only differences
    from, e.g. ``quick.yaml``: ``base: paper``) merged underneath; one-line errors naming the file."""
    try:
        raw = yaml.load(p.read_bytes().decode("utf-8-sig"), Loader=_StrictLoader)
    except IsADirectoryError:
        raise ParamsError(f"{name}: is a folder, not a params file") from None
    except (FileNotFoundError, NotADirectoryError):
        raise ParamsError(f"{name}: no such params file (profiles: {', '.join(PROFILES)})") from None
    except PermissionError:
        raise ParamsError(f"{name}: not readable (permission denied)") from None
    except UnicodeDecodeError as e:
        raise ParamsError(f"{name}: not a text (UTF-8) params file (byte {e.start}: {e.reason})") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise ParamsError(f"{name}:{where}: not valid YAML ({getattr(e, 'problem', e)})") from None
    if not isinstance(raw, dict):
        raise ParamsError(f"{name}: (top level): must be a mapping of sections")
    if "base" not in raw:
        return raw
    base = raw.pop("base")
    if not isinstance(base, str) or not base:
        raise ParamsError(f"{name}: base: must be a profile name or a params file (got {base!r})")
    bp = _find(base, relative_to=p.parent)
    key = str(bp.resolve()) if bp.exists() else str(bp)
    if key in seen or str(p.resolve()) == key:
        raise ParamsError(f"{name}: base: {base} leads back to itself")
    if len(seen) >= 4:
        raise ParamsError(f"{name}: base: more than 4 levels of base files")
    return _merge(_read_raw(bp, f"{name}: base {base}", (*seen, str(p.resolve()))), raw)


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

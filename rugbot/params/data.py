"""The data sections: the warp, the simulator's episodes, the recordings and the surrogate person,
the tracker (paper §3.2, §3.3), read by :mod:`rugbot.sim`, :mod:`rugbot.recordings` and :mod:`rugbot.tracking`."""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from rugbot.params.base import _Section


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


StartPair = Literal["cycle"] | Annotated[int, Field(ge=0, le=63)]
Loops = Literal["mirrored", "same_turn"]


class AssumptionParams(_Section):
    """What both performers' data assume where the paper is silent (notebook 10 varies each one,
    :mod:`rugbot.sensitivity`; the defaults are the companion's behaviour, each with its reason).

    * ``start_pair`` -- where a recording's run of knots starts: ``cycle`` (recording i at pair
      i mod (n_pairs - knots + 1), :func:`rugbot.knot.start_pair`: the warp covered evenly) or one
      pair for every recording (a demonstrator who always knots at the same place on the frame).
      The paper does not say where its knots were tied.
    * ``loops`` -- ``mirrored`` (LOOP_L is LOOP_R mirrored across the pair's centre: the two tails
      of a Ghiordes knot both come up between the pair's threads) or ``same_turn`` (both wraps
      turn the same way round, so the left tail comes up outside its thread: not a Ghiordes knot,
      a counterfactual path that shows what the mirror symmetry alone costs; :class:`rugbot.knot.Knot`).
    * ``tracker_noise_mm`` -- Gaussian noise (sd per axis, mm at the warp) added to every tracked
      hook position of a real clip before its features are computed: the surrogate's rendered
      video is cleaner than a phone's (no compression, no rolling shutter, steady light), so the
      tracker's own error here is a lower bound of a real one's.
    """

    start_pair: StartPair = Field("cycle", description="cycle: recordings cycle over the start pairs; an integer: every "
                                                       "recording (and episode) starts its run of knots at that pair")
    loops: Loops = Field("mirrored", description="mirrored: the Ghiordes knot's two wraps; same_turn: both wraps turned "
                                                 "the same way (a counterfactual, not a Ghiordes knot)")
    tracker_noise_mm: float = Field(0.0, ge=0, le=50, description="sd of Gaussian noise (mm, per axis) added to each "
                                                                  "tracked hook position before the real features")

    def changed(self, *names: str) -> dict:
        """The fields among ``names`` that differ from the defaults (what a cache key adds: {} at the defaults)."""
        d = AssumptionParams()
        return {n: getattr(self, n) for n in names if getattr(self, n) != getattr(d, n)}

    def check_start(self, n_pairs: int, n_knots: int, key: str = "assumptions.start_pair") -> None:
        """A fixed start pair must leave room for the run of knots (one line naming ``key``)."""
        if self.start_pair != "cycle" and self.start_pair > n_pairs - n_knots:
            raise ValueError(f"{key}: pair {self.start_pair} leaves no room for a run of {n_knots} knots on {n_pairs} "
                             f"pairs (allowed: cycle or 0..{n_pairs - n_knots})")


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

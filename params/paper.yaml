# Paper scale: every number of the paper's methods. Validated by rugbot/params/;
# check with `rugbot params check params/paper.yaml`.
profile: paper
seed: 0

warp:                       # the miniature warp (not given in the paper; a tabletop frame)
  n_pairs: 8
  pair_pitch_m: 0.028
  thread_gap_m: 0.010
  frame_width_m: 0.28
  frame_height_m: 0.20
  knot_row_y: 0.55
  engage_radius: 0.012
  engage_band: 0.15

sim:                        # §3.3
  episodes: 299
  knots_per_episode: 3          # one run of 3 knots, as the person's clips (rugbot/knot.py); ~950 frames an episode
  fps: 20
  timestep: 0.002
  joint_noise_rad: 0.04
  feature_noise: 0.003
  durations_s:              # the robot's pace along the knot's paths (reasons: rugbot/params/data.py SimDurations)
    grasp: 2.6
    loop_r: 3.25
    loop_l: 3.25
    pull: 2.3
    beat: 2.3
    advance: 1.6
    reset: 3.2
  duration_jitter: 0.15     # each instance lasts mean x U(0.85, 1.15)
  max_attempts: 8           # fresh seeds per episode before the dataset gives up
  gripper_closed_below: 0.3 # validation: PULL keeps gripper_open below this
  joint_limit_margin_rad: 0.01
  max_jump: 0.25            # validation: hook step per frame, normalised units (70 mm in 50 ms: an outlier)
  workers: 2
  render_width: 640
  render_height: 480

recordings:                 # §3.2
  clips_dir: null           # null: render the surrogate demonstrator; else a folder of mp4/avi + <clip>.labels.csv
  calibration: null         # null: <clips_dir>/calibration.json
  n_clips: 50
  split: {train: 35, val: 5, test: 10}
  train_files: null         # null: split by file name order (first train, next val, last test)
  val_files: null
  test_files: null
  fps: 20
  frames_per_clip: 335     # surrogate: a clip holds as many whole knots as fit
  width: 640                # 640x480: the 18 mm markers get ~29 px (at 320x240 ~14 px, too few when tilted)
  height: 480
  labels_fsm: warn          # boundary rows in an order the FSM forbids: warn (naming the rows), refuse, ignore
  surrogate:                # the demonstrator's behaviour; reasons in rugbot/params/ and rugbot/recordings/surrogate/motion.py
    workers: 2
    tempo_sigma: 0.12
    hesitation_prob: 0.15
    redo_loop_prob: 0.06
    finger_occlusion_rate_hz: 0.25
    annotator_jitter_frames: 2
    blur_samples: 3         # motion blur: 3 renders over a 1/30 s exposure per frame

tracking:                   # §3.2
  aruco_dictionary: DICT_4X4_50
  marker_ids: [0, 1, 2]
  tape_hsv_low: [5, 150, 110]  # S >= 150: tape is > 200; blurred skin-over-red-yarn fringes are 120-150
  tape_hsv_high: [22, 255, 255]
  tape_min_area_px: 40      # a partly hidden tape band still shows >= 40 px at 640x480
  tape_min_solidity: 0.6    # a tape band is a solid blob; blurred skin/yarn fringes are thin rings
  max_gap: 5
  coverage_threshold: 0.80
  orientation_from_aruco: false
  workers: 2

assumptions:                # what the data assume where the paper is silent; notebook 10 varies each (rugbot/sensitivity.py)
  start_pair: cycle         # cycle: recording i starts its run of knots at pair i mod (n_pairs - knots + 1); an integer: always there
  loops: mirrored           # mirrored: LOOP_L is LOOP_R's mirror image (the Ghiordes knot); same_turn: both wraps turn one way (not a knot)
  tracker_noise_mm: 0.0     # extra Gaussian noise (sd per axis, mm) on each tracked hook position of a real clip

windows:                    # §2.1, §3.4
  width: 11

train:                      # §2.4
  batch_size: 512
  lr: 0.001
  epochs: 12
  seeds: [0, 1, 2]
  # measured speed options, and the LSTM's kernel (the paper's path is fp32 / false / torch / sdpa / torch):
  # F1 parity over the three seeds and speed-up in benchmarks/precision_parity.py, per option
  # on small data in benchmarks/train_throughput.py; why each exists: docs/engine.md
  precision: auto           # bf16 compute from fp32 master weights where the CPU has native bf16 (avx512_bf16/AMX), else fp32 (bf16 is emulated there, half the speed)
  center_token_only: true   # last layer: the centre token only (the same function)
  dropout_masks: fused      # the same Bernoulli(1-p) masks, drawn and applied in one C pass (falls back to packed without a C compiler)
  attention: auto           # sdpa (the paper's) unless the fastest of matmul / fused (one C pass a direction) is more than 25 % faster on this machine; then the fastest;
                            # timed once at these shapes, cached (rugbot/engine/calibration.py; the same function; fused on the AMD host without AMX, docs/performance.md)
  lstm_kernel: torch        # torch's nn.LSTM, the paper's. auto (fused unless torch's is within 25 % of it) drew either kernel on the AVX-512 AMD host, whose
                            # torch/fused ratio was 0.99-1.26 over its calibrations, and the two kernels' roundings train to different F1s (0.582 / 0.702
                            # for Table 2's LSTM); benchmarks/calibration_spread.py, docs/performance.md. fused trained at 1.45x on the host without AMX
  device: auto              # CUDA when present (then bf16 autocast, torch dropout, SDPA), else the CPU
  # which weights a run keeps: last = the paper's. Every run also scores best_val, swa and ema from
  # the same training (notebook 07, figures/seeds_weights); validation picks ema at this scale. Set
  # weights: ema for the stabilised numbers (no extra training; the tables then are not the paper's method).
  weights: last
  swa_epochs: 4             # swa: the last 4 of 12 epochs (a third)
  ema_epochs: 1.0           # ema: a one-epoch horizon
  max_train_windows: null
  threads: null              # null = all cores for one run
  eval_batch_size: 8192
  bootstrap: 1000

models:                     # §2.4
  logreg: {C: 1.0, max_iter: 300, threads: null}   # threads: BLAS threads of a fit; null = one per core, as the committed runs (1: benchmarks/logreg_threads.py)
  lstm: {hidden: 192, layers: 2}
  conv1d: {channels: [64, 128], kernel: 3}
  transformer: {d_model: 128, layers: 2, heads: 4, ff: 256, dropout: 0.1, positional: sinusoidal}

experiments:                # §2.6-2.8
  models: [logreg_frame, logreg_window, lstm, conv1d, transformer]
  regimes: [mixed, real_only, synthetic_only]
  ablations: [full, no_hook_pos, no_hook_orient, no_hook_engaged, no_hook_vel, no_hook_kin, no_arm_joints]
  executor: local
  dask_address: null
  dask_timeout_s: 10
  workers: 2
  whole_grid_first: true    # notebook 04 trains all sections' runs in one pool (no idle core between sections)

vision:                     # §2.5
  siglip_dir: weights/siglip-base-patch16-224
  smolvlm_dir: weights/SmolVLM2-256M-Video-Instruct
  probe_frames: 3500
  fusion_frames: 3750
  eval_test: true           # also score on test-clip frames (marked 'test'); the paper reports validation (*)
  smolvlm_frames: 64        # paper: a 64-frame smoke test
  smolvlm_split: val
  smolvlm_max_new_tokens: 12
  batch_size: 32             # frames per SigLIP forward pass
  probe_C: 1.0               # scikit-learn default
  probe_max_iter: 1000
  mlp_hidden: [256]          # two-layer MLP head: 768 -> 256 -> 7
  mlp_max_iter: 300
  balanced: true             # class-balanced heads, as the kinematic models (§2.1)
  hog_size: [128, 96]        # offline appearance baseline: HOG on 128x96 grey frames

domain:                     # notebook 06's domain classifier: sim windows against real ones (rugbot/domain.py); sizes bound its time
  folds: 5                  # folds grouped by recording (episode or clip)
  max_iter: 200             # boosting iterations of each tree ensemble
  bootstrap: 200            # recording resamples for the AUC's 95% interval
  frames_per_domain: 20000  # windows of each domain, at most

beyond:                     # notebook 09, beyond the paper (§5.3, §5.4 limitations 1-2); reasons in rugbot/params/
  overlaps: [0.10, 0.25, 0.50]   # F1@{10,25,50}, as MS-TCN reports
  min_duration_quantile: 0.05    # FSM decoding: minimum duration = 5th percentile of training segment lengths
  second_annotator:
    delay_s: 0.20                # marks late by a simple visual reaction time
    jitter_sd_frames: 1.5
  second_demonstrator:
    n_clips: 10
    tempo: 1.3
    via_scatter: 0.8
    hesitation_prob: 0.30
    redo_loop_prob: 0.12
    handed: left

sensitivity:                # notebook 10, why ours differs (rugbot/diagnostics.py); sizes bound its time, not what it measures
  folds: 5                  # folds grouped by clip (or episode)
  max_iter: 200             # boosting iterations of each tree ensemble
  bootstrap: 200            # clip resamples for the 95% intervals
  pair_frames_per_class: 4000
  channel_frames: 20000     # frames of each domain for the channel table
  lstm_train_windows: 10000 # each LSTM candidate, and the stated LSTM beside it (mixed, seed 0); bounds notebook 10's time
  workers: 2
  # the sensitivity grid: the baseline (assumptions above) and each variant on the same reduced data and runs
  variants:
    fixed_start:
      start_pair: 2
      why: every run of knots starts at pair 2 (the warp's middle for 3 knots on 8 pairs), as a demonstrator who always knots at one place on the frame; the paper does not say where its knots were tied
    same_turn:
      loops: same_turn
      why: both wraps turned the same way round, so LOOP_L is no longer LOOP_R's mirror image; not a Ghiordes knot (its left tail would come up outside the left thread), a counterfactual path that measures what the loops' mirror symmetry alone costs
    tracker_noise:
      tracker_noise_mm: 2.0
      why: a phone's compressed, rolling-shutter video tracked less precisely than the rendered clips; 2 mm sd per axis (about 3 px) added to each tracked position, about the tracker's own median error on the surrogate clips (figures/tracking_error.md), so roughly doubled
  clips: 20                 # surrogate clips of each variant (the baseline's are the main run's clips 0-19)
  split: {train: 12, val: 2, test: 6}
  sim_episodes: 20          # 20 x ~950 frames: the real clips are a sixth of the mixed windows, so a capped run still sees ~1,400 of them
  train_windows: 8000       # at most, per run of the grid (one seed)
  models: [logreg_frame, logreg_window, transformer]
  ablation_regimes: [mixed] # Table 3's single-group ablations trained in these regimes

closed_loop:                # notebook 11, the classifier as the knot FSM's sensor in simulation (rugbot/closed_loop/)
  val_episodes: 10          # the recognition thresholds are chosen on these ...
  test_episodes: 30         # ... and every supervisor is scored on these (other episodes)
  joint_noise_rad: 0.002    # the arm's placement error here: an STS3215 holds to a step or two of 0.0015 rad
  fault_rates:              # per instance a fault can strike: about one fault a knot, so each kind is seen often
    loop_miss: 0.15         # LOOP_R / LOOP_L placed loop_miss_m outside its thread: the wrap goes round nothing
    yarn_drop: 0.15         # the gripper opens as PULL starts (a release sent early): the tails are not drawn
    stall: 0.05             # GRASP .. BEAT: the set-points freeze partway (the servo's overload cut-out)
  loop_miss_m: 0.006        # twice the 3 mm tolerance of the thread points: clearly beside the thread
  stall_phase: [0.3, 0.7]
  wait_frames: 10           # half a second beyond the model's lag before the supervisor redoes
  max_attempts: 3
  models: [logreg_window, conv1d, transformer]
  sensors: [robot, observer]
  bootstrap: 1000
  video_frames: 240         # 12 s of the example episode, from a little before its first detected fault
  video_width: 320          # OSMesa: 240 frames at 320 px took 85 s here, 400 at 480 px 2.5 min (a 2-core EPYC, loaded)

data_volume:                # notebook 12, kinematics against appearance on equal data (§5.4 limitation 3, §5.5); rugbot/data_volume.py
  sizes: [700, 1400, 2800, 5600, 11200]   # training frames, doubling so mixed(n)'s real half is a real_only size; the paper's
                            # vision rows had ~3.5K; 11,200 ~ every real training frame (11,496)
  sim_share: 0.5            # mixed: half rendered sim frames, half real (the real half is real_only's at half the size)
  render_episodes: 12       # the render budget, chosen for time: 12 episodes ...
  render_every: 2           # ... every 2nd frame: 5,670 frames, enough for the largest mixed size's 5,600
  models: [logreg_window, conv1d, transformer]
  domain_frames: 3000       # frames of each domain for the HOG domain classifier
  bootstrap: 1000

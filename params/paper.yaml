# Paper scale: every number of the paper's methods. Validated by rugbot/params.py;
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
  knots_per_episode: 4
  fps: 20
  timestep: 0.002
  joint_noise_rad: 0.04
  feature_noise: 0.003
  workers: 2
  render_width: 640
  render_height: 480

recordings:                 # §3.2
  clips_dir: null           # null: render the surrogate demonstrator
  calibration: null
  n_clips: 50
  split: {train: 35, val: 5, test: 10}
  fps: 20
  frames_per_clip: 335
  width: 320
  height: 240

tracking:                   # §3.2
  aruco_dictionary: DICT_4X4_50
  marker_ids: [0, 1, 2]
  tape_hsv_low: [5, 120, 110]
  tape_hsv_high: [22, 255, 255]
  max_gap: 5
  coverage_threshold: 0.80
  orientation_from_aruco: false

windows:                    # §2.1, §3.4
  width: 11

train:                      # §2.4
  batch_size: 512
  lr: 0.001
  epochs: 12
  seeds: [0, 1, 2]
  precision: fp32
  center_token_only: false
  max_train_windows: null
  bootstrap: 1000

models:                     # §2.4
  lstm: {hidden: 192, layers: 2}
  conv1d: {channels: [64, 128], kernel: 3}
  transformer: {d_model: 128, layers: 2, heads: 4, ff: 256}

experiments:                # §2.6-2.8
  models: [logreg_frame, logreg_window, lstm, conv1d, transformer]
  regimes: [mixed, real_only, synthetic_only]
  ablations: [full, no_hook_pos, no_hook_orient, no_hook_engaged, no_hook_vel, no_hook_kin, no_arm_joints]
  executor: local
  dask_address: null
  workers: 2

vision:                     # §2.5
  siglip_dir: weights/siglip-base-patch16-224
  smolvlm_dir: weights/SmolVLM2-256M-Video-Instruct
  probe_frames: 3500
  fusion_frames: 3750
  smolvlm_frames: 64
  batch_size: 32

# Quick scale: the paper profile, small, so the whole paper runs in minutes (CI). This file states
# only what differs from params/paper.yaml; loading merges it over that file (`base`). Validated
# by rugbot/params/; check with `rugbot params check params/quick.yaml`.
base: paper
profile: quick

sim:                        # §3.3
  episodes: 6
  knots_per_episode: 2      # quick: 2 knots, as the quick clips (rugbot/knot.py); ~640 frames an episode
  render_width: 320
  render_height: 240

recordings:                 # §3.2
  n_clips: 6
  split: {train: 3, val: 1, test: 2}
  frames_per_clip: 240      # surrogate: whole knots that fit; 240 gives two, so real clips hold ADVANCE too
  surrogate:
    blur_samples: 1         # quick: one render a frame, a third of the renders (the blur is tested on its own:
                            # tests/test_recordings.py::test_a_blurred_frame_is_the_mean_of_its_exposures_renders)

models:
  logreg: {threads: 1}      # one BLAS thread a fit, in each of the pool's workers: 6x faster at paper scale (benchmarks/logreg_threads.py); the paper profile keeps null, as its committed runs

train:                      # §2.4
  batch_size: 128           # smaller than the paper's 512 so a couple of thousand windows still give ~30 steps
  epochs: 2
  seeds: [0, 1]
  precision: fp32           # the paper's path, so the quick runs (and CI) exercise it
  center_token_only: false
  dropout_masks: torch
  attention: sdpa
  max_train_windows: 2000   # quick: 16 steps an epoch at batch 128; bounds the suite's time
  bootstrap: 100

vision:                     # §2.5
  probe_frames: 200
  fusion_frames: 214        # 3750/3500 of probe_frames
  smolvlm_frames: 4         # paper: a 64-frame smoke test

domain:                     # quick: the sizes of notebook 10's quick diagnostics (sensitivity, below)
  folds: 2
  max_iter: 10
  bootstrap: 50

beyond:
  second_demonstrator:
    n_clips: 2

sensitivity:                # quick: each size near its floor (the diagnostics' trees, frames and runs: notebook 10's time)
  folds: 2
  max_iter: 10
  bootstrap: 50
  pair_frames_per_class: 50
  channel_frames: 300
  lstm_train_windows: 500
  clips: 3                  # quick: one clip a split (each variant renders its own three)
  split: {train: 1, val: 1, test: 1}
  sim_episodes: 2
  train_windows: 500
  models: [logreg_frame, transformer]
  ablation_regimes: []

closed_loop:
  val_episodes: 1           # quick: one episode (and one per noise level in the placement table); each classifier still meets
                            # failed instances there (2 of 10) to choose its threshold, as tests/test_notebooks.py checks
  test_episodes: 3
  bootstrap: 50
  video_frames: 20
  video_width: 160

data_volume:
  sizes: [40, 80]           # quick: two sizes, the fewest a curve has (8 runs in notebook 04's grid)
  render_episodes: 2        # two recordings, so the domain classifier's folds can be grouped
  render_every: 16          # enough sim frames for the largest mixed size's 40 (the HOG domain AUC then reads 40 sim, 200 real)
  models: [logreg_window, transformer]
  domain_frames: 200
  bootstrap: 50

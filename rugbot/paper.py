"""What the paper reports, in one place: every table cell and quoted statistic we compare against.

These are the paper's numbers, typed in from the text (``shared/seed``), section by section.
Nothing here is used to compute a result; they stand beside ours in tables and in
``REPRODUCTION.md``.
"""
from __future__ import annotations

# Table 2: test macro-F1 of the kinematic models (mixed training), validation (*) for vision rows.
TABLE2 = {
    "logreg_frame": 0.791,
    "logreg_window": 0.855,
    "lstm": 0.134,
    "conv1d": 0.878,
    "transformer": 0.880,
    "siglip_linear": 0.670,   # validation
    "siglip_mlp": 0.643,      # validation
    "fusion": 0.709,          # validation
    "smolvlm": 0.035,         # 64-frame smoke test
    "transformer_sim_only": 0.112,
}
TABLE2_TRAIN_WINDOWS = {"kinematic": 295_186, "siglip": 3_500, "fusion": 3_750, "sim_only": 283_968}
# Table 2's row groups, as printed.
TABLE2_GROUPS = {"kinematic": "Kinematic (Group A)", "vision": "Vision (Group C)", "sim_to_real": "Sim-to-real (Group E)"}
# Table 2's vision rows (Group C), as the paper names them, each with its key in TABLE2.
VISION_ROWS = {"SigLIP + Linear": "siglip_linear", "SigLIP + MLP": "siglip_mlp", "Fusion (SigLIP+kin)": "fusion",
               "SmolVLM zero-shot": "smolvlm"}

# §3.4: the window width W of the sequence models and of windowed logistic regression.
WINDOW = 11

# Table 3: Transformer F1 per ablation, mixed and real-only regimes.
TABLE3 = {
    "mixed": {"full": 0.880, "no_hook_pos": 0.875, "no_hook_orient": 0.877, "no_hook_engaged": 0.869,
              "no_hook_vel": 0.845, "no_hook_kin": 0.829, "no_arm_joints": 0.749},
    "real_only": {"full": 0.644, "no_hook_pos": 0.575, "no_hook_orient": 0.642, "no_hook_engaged": 0.657,
                  "no_hook_vel": 0.571, "no_hook_kin": 0.045, "no_arm_joints": 0.627},
}
# Table 3's Δ columns as printed (and quoted in §4.2). Two differ from the difference of the printed
# F1s by 0.001 (no_hook_orient and no_arm_joints, mixed): the paper rounded after subtracting.
TABLE3_DELTA = {
    "mixed": {"no_hook_pos": -0.005, "no_hook_orient": -0.004, "no_hook_engaged": -0.011, "no_hook_vel": -0.035,
              "no_hook_kin": -0.051, "no_arm_joints": -0.132},
    "real_only": {"no_hook_pos": -0.069, "no_hook_orient": -0.002, "no_hook_engaged": 0.013, "no_hook_vel": -0.073,
                  "no_hook_kin": -0.599, "no_arm_joints": -0.017},
}

# Table 4: Transformer by training regime, tested on the real test split.
TABLE4 = {"real_only": 0.644, "synthetic_only": 0.112, "mixed": 0.880}
TABLE4_TRAIN_WINDOWS = {"real_only": 11_218, "synthetic_only": 283_968, "mixed": 295_186}

# §4.3: real-only test macro-F1 of every architecture (the LSTM's is not reported).
REAL_ONLY_BY_MODEL = {"logreg_frame": 0.409, "logreg_window": 0.546, "conv1d": 0.614, "transformer": 0.644}

# §4.4: three seeds of the mixed Transformer.
SEEDS = {"mean": 0.877, "spread": 0.003, "min": 0.874, "max": 0.879, "weakest_class": "RESET",
         "weakest_f1_range": (0.731, 0.743)}

# §4.1 / §5.3 / Figure 6: per-class F1 and recall of the mixed Transformer, top confusions.
PER_CLASS_F1 = {"LOOP_R": 0.96, "BEAT": 0.95, "LOOP_L": 0.95, "GRASP": 0.77, "RESET": 0.74}
PER_CLASS_HIGHEST, PER_CLASS_LOWEST = ("LOOP_R", "BEAT", "LOOP_L"), ("GRASP", "RESET")   # §4.1, as ordered there
PER_CLASS_RECALL = {"LOOP_R": 0.966, "BEAT": 0.963, "LOOP_L": 0.935, "GRASP": 0.796, "PULL": 0.792}
TOP_CONFUSIONS = {("PULL", "GRASP"): 0.151, ("RESET", "GRASP"): 0.150}

# §3.2: the representative clip's tracking coverage (335 frames). As printed, the four parts add
# up to 102.7 %, not 100 % (87.2 % covered + 15.5 % untracked); ours always add up to 100 %.
COVERAGE = {"frames": 335, "covered": 0.872, "aruco": 0.436, "tape": 0.409, "interpolated": 0.027, "untracked": 0.155}

# §3.3: data volumes.
DATA = {"sim_episodes": 299, "sim_windows": 283_968, "real_windows": 11_218, "real_clips": 50,
        "clips_split": (35, 5, 10), "real_frames_approx": 11_000}

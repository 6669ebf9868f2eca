"""The 13-feature contract (paper Table 1, §3.4) and the frame table every data path writes.

Both domains produce the same 13 columns in the same order.

The paper counts the sim-only channels two ways. §3.4: "hook orientation (d_x, d_y) and all five
arm joint angles are sim-only (zeroed in real clips), so seven of thirteen dimensions are
unavailable" -- that is ``SIM_ONLY_MASK`` (7 dims). Table 1 also marks *gripper open* with the
dagger "zero in real clips"; a hand-held hook has no gripper, so real rows carry 0 there too --
``REAL_ZERO_MASK`` (8 dims) is what the real-domain path writes. Both are kept so the
discrepancy stays visible instead of being silently resolved.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rugbot.errors import RugbotError
from rugbot.taxonomy import N_CLASSES


@dataclass(frozen=True)
class Feature:
    name: str
    group: str
    description: str
    sim_only: bool           # §3.4's count of channels unavailable in real clips
    zero_in_real: bool       # Table 1's dagger: written as 0 by the real-domain path


FEATURES: tuple[Feature, ...] = (
    Feature("hook_x", "hook_pos", "hook tip x in the warp-frame box of the image, [0, 1]", False, False),
    Feature("hook_y", "hook_pos", "hook tip y in the warp-frame box of the image, [0, 1]", False, False),
    Feature("hook_vx", "hook_vel", "per-frame difference of hook_x", False, False),
    Feature("hook_vy", "hook_vel", "per-frame difference of hook_y", False, False),
    Feature("hook_dx", "hook_orient", "unit direction of the hook shaft in the image, x", True, True),
    Feature("hook_dy", "hook_orient", "unit direction of the hook shaft in the image, y", True, True),
    Feature("hook_engaged", "hook_engaged", "1 when the hook tip engages a warp thread, else 0", False, False),
    Feature("gripper_open", "gripper", "gripper opening, 0 closed .. 1 open", False, True),
    Feature("j0_shoulder_pan", "arm_joints", "SO-101 shoulder_pan (rad)", True, True),
    Feature("j1_shoulder_lift", "arm_joints", "SO-101 shoulder_lift (rad)", True, True),
    Feature("j2_elbow_flex", "arm_joints", "SO-101 elbow_flex (rad)", True, True),
    Feature("j3_wrist_flex", "arm_joints", "SO-101 wrist_flex (rad)", True, True),
    Feature("j4_wrist_roll", "arm_joints", "SO-101 wrist_roll (rad)", True, True),
)
N_FEATURES = len(FEATURES)
FEATURE_NAMES: tuple[str, ...] = tuple(f.name for f in FEATURES)
GROUPS: tuple[str, ...] = tuple(dict.fromkeys(f.group for f in FEATURES))
SIM_ONLY_MASK = np.array([f.sim_only for f in FEATURES])       # 7 dims (§3.4)
REAL_ZERO_MASK = np.array([f.zero_in_real for f in FEATURES])  # 8 dims (Table 1)

# Table 1 rows: the paper lists the groups with their dimension and whether real clips have them.
TABLE1_LABELS = {
    "hook_pos": "Hook position (x, y)",
    "hook_vel": "Hook velocity (v_x, v_y)",
    "hook_orient": "Hook orientation (d_x, d_y)",
    "hook_engaged": "Hook engaged",
    "gripper": "Gripper open",
    "arm_joints": "Arm joints (j0-j4)",
}

# Table 3 ablations: each zeroes these groups, in training and at test time. A column that is
# zero in every row gives a model nothing, so zeroing is training without it.
ABLATIONS: dict[str, tuple[str, ...]] = {
    "full": (),
    "no_hook_pos": ("hook_pos",),
    "no_hook_orient": ("hook_orient",),
    "no_hook_engaged": ("hook_engaged",),
    "no_hook_vel": ("hook_vel",),
    "no_hook_kin": ("hook_pos", "hook_vel", "hook_orient", "hook_engaged"),
    "no_arm_joints": ("arm_joints",),
    # Not in the paper (§5.5 future work): only the domain-shared columns real clips carry.
    "shared_only": ("hook_orient", "gripper", "arm_joints"),
}
ABLATION_LABELS = {
    "full": "Full baseline",
    "no_hook_pos": "No hook pos.",
    "no_hook_orient": "No hook orient.",
    "no_hook_engaged": "No hook engag.",
    "no_hook_vel": "No hook vel.",
    "no_hook_kin": "No hook kin. (all)",
    "no_arm_joints": "No arm joints",
    "shared_only": "Domain-shared only (x, y, vx, vy, engaged)",
}


def group_columns(*groups: str) -> list[int]:
    """Column indices of the named feature groups, in contract order."""
    unknown = set(groups) - set(GROUPS)
    if unknown:
        raise ValueError(f"unknown feature group(s) {sorted(unknown)} (allowed: {', '.join(GROUPS)})")
    return [i for i, f in enumerate(FEATURES) if f.group in groups]


def ablation_mask(name: str) -> np.ndarray:
    """A float mask of length 13: 0 for the columns the ablation zeroes, 1 elsewhere."""
    if name not in ABLATIONS:
        raise ValueError(f"unknown ablation {name!r} (allowed: {', '.join(ABLATIONS)})")
    m = np.ones(N_FEATURES, dtype=np.float32)
    m[group_columns(*ABLATIONS[name])] = 0.0
    return m


# ---------------------------------------------------------------------------------------------
# The frame table: one row per frame, the same for both domains (Parquet in the cache).
# ---------------------------------------------------------------------------------------------
DOMAINS = ("sim", "real")
SPLITS = ("train", "val", "test")
META_COLUMNS: tuple[str, ...] = ("domain", "source", "episode", "frame", "split", "label")
FRAME_COLUMNS: tuple[str, ...] = META_COLUMNS + FEATURE_NAMES


class FrameTableError(RugbotError, ValueError):
    """A frame table that breaks the contract; ``str()`` names the table and the problem."""


def validate_frame_table(df, name: str = "frame table") -> None:
    """Refuse a table that breaks the contract, with one line naming the table and what is wrong.

    Checks the columns, feature values (finite), labels (0..6), domains and splits, and that
    frames are consecutive within each episode (so windows can be built as index views).
    """
    missing = [c for c in FRAME_COLUMNS if c not in df.columns]
    if missing:
        raise FrameTableError(f"{name}: missing column(s) {missing}; a frame table has {len(FRAME_COLUMNS)} columns: {', '.join(FRAME_COLUMNS)}")
    if len(df) == 0:
        raise FrameTableError(f"{name}: has no rows")
    x = df[list(FEATURE_NAMES)].to_numpy(dtype=np.float64)
    bad = ~np.isfinite(x)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        row = df.iloc[r]
        raise FrameTableError(
            f"{name}: {int(bad.sum())} non-finite feature value(s), first in column {FEATURE_NAMES[c]} "
            f"at episode {row['episode']!r} frame {int(row['frame'])}")
    lab = df["label"].to_numpy()
    out = (lab < 0) | (lab >= N_CLASSES)
    if out.any():
        row = df[out].iloc[0]
        raise FrameTableError(f"{name}: label {row['label']} outside 0..{N_CLASSES - 1} at episode {row['episode']!r} frame {int(row['frame'])}")
    for col, allowed in (("domain", DOMAINS), ("split", SPLITS)):
        odd = sorted(set(df[col].unique()) - set(allowed))
        if odd:
            raise FrameTableError(f"{name}: unknown {col} value(s) {odd} (allowed: {', '.join(allowed)})")
    keys = df["domain"].astype(str) + "/" + df["episode"].astype(str)
    step = np.diff(df["frame"].to_numpy())
    same = keys.to_numpy()[1:] == keys.to_numpy()[:-1]
    if (same & (step != 1)).any():
        i = int(np.argmax(same & (step != 1))) + 1
        raise FrameTableError(f"{name}: frames not consecutive within episode {df['episode'].iloc[i]!r} at frame {int(df['frame'].iloc[i])} (sort by episode, frame)")


def engaged(x: np.ndarray, y: np.ndarray, thread_x: np.ndarray, y_range: tuple[float, float], radius: float) -> np.ndarray:
    """The engagement rule, shared by the simulator and the tracker (it reads only position).

    The hook tip (x, y), normalised to the warp-frame box, engages a warp thread when it lies
    within ``radius`` (normalised x) of any thread line and inside the threads' y extent.
    Returns a float array of 0/1.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    d = np.abs(x[..., None] - np.asarray(thread_x)[None, :]).min(axis=-1)
    inside = (y >= y_range[0]) & (y <= y_range[1])
    return ((d <= radius) & inside & np.isfinite(x)).astype(np.float32)


def table1():
    """Paper Table 1 as a DataFrame: one row per feature group, with dims, columns and real-clip availability."""
    import pandas as pd

    rows = []
    for g in GROUPS:
        cols = [f for f in FEATURES if f.group == g]
        rows.append({
            "Feature": TABLE1_LABELS[g],
            "Group": g,
            "Dim": len(cols),
            "Real?": ("no (sim-only, zero in real clips)" if cols[0].sim_only
                      else "no (zero in real clips, Table 1)" if cols[0].zero_in_real else "yes"),
            "Columns": ", ".join(f.name for f in cols),
        })
    return pd.DataFrame(rows)

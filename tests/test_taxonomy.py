import numpy as np
import pytest

from rugbot import features, taxonomy
from rugbot.taxonomy import SubAction


def test_fixed_ids_and_abbrevs():
    assert [(c.id, c.name, c.abbrev) for c in taxonomy.CLASSES] == [
        (0, "GRASP", "GR"), (1, "LOOP_R", "LR"), (2, "LOOP_L", "LL"), (3, "PULL", "PL"),
        (4, "BEAT", "BT"), (5, "ADVANCE", "AD"), (6, "RESET", "RS")]
    assert len(set(taxonomy.COLOURS)) == 7


def test_fsm_is_one_cycle_through_every_state():
    # From GRASP, following transitions, every state is reachable and every state leads back to GRASP.
    seen, frontier = set(), [SubAction.GRASP]
    while frontier:
        s = frontier.pop()
        if s not in seen:
            seen.add(s)
            frontier += taxonomy.TRANSITIONS[s]
    assert seen == set(SubAction)
    for s in SubAction:
        t, steps = s, 0
        while t != SubAction.GRASP or steps == 0:
            t = taxonomy.TRANSITIONS[t][0]
            steps += 1
            assert steps <= 7
    assert taxonomy.is_allowed(SubAction.BEAT, SubAction.ADVANCE)
    assert not taxonomy.is_allowed(SubAction.LOOP_L, SubAction.LOOP_R)


def test_row_sequence_follows_the_fsm():
    seq = taxonomy.row_sequence(3)
    assert len(seq) == 18 and seq[-1] == SubAction.RESET and seq.count(SubAction.ADVANCE) == 2
    assert all(taxonomy.is_allowed(a, b) for a, b in zip(seq, seq[1:]))


@pytest.mark.parametrize("text,expected", [("LOOP_R", 1), ("loop_r", 1), ("LR", 1), ("rs", 6), ("3", 3), (" Beat ", 4)])
def test_label_of(text, expected):
    assert taxonomy.label_of(text) == expected


def test_label_of_refuses_junk():
    with pytest.raises(ValueError, match="unknown sub-action 'KNOT'"):
        taxonomy.label_of("KNOT")


def test_feature_contract():
    assert features.N_FEATURES == 13 and len(set(features.FEATURE_NAMES)) == 13
    assert int(features.SIM_ONLY_MASK.sum()) == 7   # §3.4: "seven of thirteen dimensions"
    assert [f.name for f in features.FEATURES if f.sim_only] == [
        "hook_dx", "hook_dy", "j0_shoulder_pan", "j1_shoulder_lift", "j2_elbow_flex", "j3_wrist_flex", "j4_wrist_roll"]
    # Table 1 also daggers the gripper: the real-domain path writes 0 in these 8 columns.
    assert np.flatnonzero(features.REAL_ZERO_MASK).tolist() == [4, 5, 7, 8, 9, 10, 11, 12]
    assert features.GROUPS == ("hook_pos", "hook_vel", "hook_orient", "hook_engaged", "gripper", "arm_joints")
    t1 = features.table1()
    assert t1["Dim"].sum() == 13


def test_ablation_masks_zero_exactly_their_groups():
    assert features.ablation_mask("full").sum() == 13
    assert np.flatnonzero(features.ablation_mask("no_hook_vel") == 0).tolist() == [2, 3]
    assert np.flatnonzero(features.ablation_mask("no_arm_joints") == 0).tolist() == [8, 9, 10, 11, 12]
    assert np.flatnonzero(features.ablation_mask("no_hook_kin") == 0).tolist() == [0, 1, 2, 3, 4, 5, 6]
    with pytest.raises(ValueError, match="unknown ablation"):
        features.ablation_mask("no_yarn")

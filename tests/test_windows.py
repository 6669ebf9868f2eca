"""Windows: centre and edge padding exact, never crossing clips, index views (no copies)."""
import numpy as np
import pytest

from rugbot import toy
from rugbot.features import FEATURE_NAMES, FrameTableError, ablation_mask
from rugbot.windows import Windows, from_frame_table, window_index


def test_centre_and_edge_padding_exact_at_clip_ends():
    keys = np.array(["a"] * 4 + ["b"] * 3)
    idx = window_index(keys, 3)
    assert idx.tolist() == [[0, 0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 3], [4, 4, 5], [4, 5, 6], [5, 6, 6]]
    idx5 = window_index(keys, 5)
    assert idx5[0].tolist() == [0, 0, 0, 1, 2] and idx5[3].tolist() == [1, 2, 3, 3, 3]
    assert idx5[4].tolist() == [4, 4, 4, 5, 6] and idx5[5].tolist() == [4, 4, 5, 6, 6]
    assert idx5[6].tolist() == [4, 5, 6, 6, 6]
    assert (idx5[:, 2] == np.arange(7)).all()            # centre (position k) is the labelled frame


def test_an_episode_shorter_than_the_window_pads_both_ends():
    idx = window_index(np.array(["x", "y", "y"]), 5)
    assert idx.tolist() == [[0, 0, 0, 0, 0], [1, 1, 1, 2, 2], [1, 1, 2, 2, 2]]


def test_no_window_crosses_clips():
    rng = np.random.default_rng(1)
    lengths = rng.integers(1, 30, 40)
    keys = np.repeat(np.arange(40), lengths)
    idx = window_index(keys, 11)
    assert idx.shape == (lengths.sum(), 11)
    assert (keys[idx] == keys[:, None]).all()
    assert (np.diff(idx, axis=1) >= 0).all() and (np.diff(idx, axis=1) <= 1).all()


def test_windows_from_a_frame_table_are_index_views_over_the_features():
    df = toy.frame_table(n_sim=2, n_real=(1, 1, 1), frames=40)
    w = from_frame_table(df, 11)
    assert w.shape == (len(df), 11, 13) and w.features.shape == (len(df), 13)
    sub = w.subset(np.arange(10, 50))
    assert np.shares_memory(sub.features, w.features)     # no copy of the data per window
    x = df[list(FEATURE_NAMES)].to_numpy(np.float32)
    i = 45                                                # frame 5 of the 2nd episode: padded on the left
    expect = np.stack([x[min(max(i + d, 40), 79)] for d in range(-5, 6)])
    assert np.array_equal(w.batch([i])[0], expect)
    assert np.array_equal(w.flat()[i], expect.reshape(-1))               # the 143-d LogReg form
    assert w.flat().shape == (len(df), 143)
    assert np.array_equal(w.center(), x)


def test_feature_mask_zeroes_its_group_only():
    df = toy.frame_table(n_sim=1, n_real=(1, 1, 1), frames=30)
    m = ablation_mask("no_hook_vel")
    w = from_frame_table(df, 11, mask=m)
    assert (w.features[:, [2, 3]] == 0).all()
    assert np.array_equal(w.features[:, 0], df["hook_x"].to_numpy(np.float32))


def test_bad_shapes_refused():
    with pytest.raises(ValueError, match="odd"):
        window_index(np.zeros(5), 4)
    with pytest.raises(FrameTableError, match="'a' is not contiguous"):
        window_index(np.array(["a", "a", "b", "a"]), 3)
    with pytest.raises(ValueError, match="float32"):
        Windows(np.zeros((3, 13)), window_index(np.zeros(3), 3))

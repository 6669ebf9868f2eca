"""Segment metrics (rugbot.segments), the FSM decoder (rugbot.decoding), annotator agreement
(rugbot.agreement) and the run-length helper (rugbot.sequences), on hand-worked cases and brute force."""
import itertools

import numpy as np
import pytest

from rugbot import agreement, decoding
from rugbot import segments as sg
from rugbot.sequences import runs_of
from rugbot.taxonomy import N_CLASSES, TRANSITIONS, SubAction, is_allowed, row_sequence

CYCLE3 = {0: (1,), 1: (2,), 2: (0,)}                 # toy cyclic FSM 0 -> 1 -> 2 -> 0
BRANCH3 = {0: (1, 2), 1: (2,), 2: (0,)}              # toy FSM with a branch out of 0
ALL3 = {0: (1, 2), 1: (0, 2), 2: (0, 1)}             # every transition allowed


def _interior_ok(y, min_dur):
    """Every segment but the first and the last lasts >= min_dur of its class."""
    return all(e - s >= min_dur[lab] for lab, s, e in sg.segments(y)[1:-1])


# --------------------------------------------------------------------------- segments, Edit, F1@k

def test_segments_runs_end_exclusive():
    assert sg.segments([0, 0, 1, 1, 1, 2]) == [(0, 0, 2), (1, 2, 5), (2, 5, 6)]
    assert sg.segments([3]) == [(3, 0, 1)]


def test_runs_of_ends_exclusive_and_breaks_at_episodes():
    starts, ends, values = runs_of([0, 0, 1, 1, 1, 2])
    assert starts.tolist() == [0, 2, 5] and ends.tolist() == [2, 5, 6] and values.tolist() == [0, 1, 2]
    assert starts.dtype == ends.dtype == np.int64
    # a run also ends where the episode changes, even with the same label on both sides
    starts, ends, values = runs_of([4, 4, 4, 4, 5], np.array(["a", "a", "b", "b", "b"], dtype=object))
    assert starts.tolist() == [0, 2, 4] and ends.tolist() == [2, 4, 5] and values.tolist() == [4, 4, 5]
    starts, ends, values = runs_of(np.zeros(0, np.int64))
    assert starts.size == ends.size == values.size == 0 and starts.dtype == np.int64
    # brute force: the runs tile the sequence, each one value, neighbours different
    rng = np.random.default_rng(0)
    for _ in range(50):
        y = rng.integers(0, 3, rng.integers(1, 30))
        starts, ends, values = runs_of(y)
        assert starts[0] == 0 and ends[-1] == len(y) and (starts[1:] == ends[:-1]).all()
        assert all((y[s:e] == v).all() for s, e, v in zip(starts, ends, values)) and (values[1:] != values[:-1]).all()


def test_worked_example_edit_and_f1():
    y_true = [0, 0, 0, 1, 1, 1, 2, 2, 2, 2]
    y_pred = [0, 0, 1, 1, 1, 1, 2, 2, 0, 2]
    # true segments: (0, 0-3) (1, 3-6) (2, 6-10)             -> labels [0, 1, 2]
    # pred segments: (0, 0-2) (1, 2-6) (2, 6-8) (0, 8-9) (2, 9-10) -> labels [0, 1, 2, 0, 2]
    assert sg.segments(y_pred) == [(0, 0, 2), (1, 2, 6), (2, 6, 8), (0, 8, 9), (2, 9, 10)]
    # Levenshtein([0,1,2,0,2], [0,1,2]) = 2 (delete the trailing 0 and 2); Edit = 1 - 2/max(5, 3) = 0.6
    assert sg._levenshtein([0, 1, 2, 0, 2], [0, 1, 2]) == 2
    assert sg.edit_score(y_true, y_pred) == pytest.approx(0.6)
    # IoU of each pred segment with its best same-label true segment, in order:
    #   (0,0-2) vs (0,0-3): 2/3     (1,2-6) vs (1,3-6): 3/4     (2,6-8) vs (2,6-10): 2/4
    #   (0,8-9) vs (0,0-3): disjoint -> FP always
    #   (2,9-10) vs (2,6-10): 1/4, but that true segment is already matched by (2,6-8) when k <= 0.5
    # k = 0.10, 0.25, 0.50: TP 3, FP 2, FN 0 -> F1 = 2*3 / (2*3 + 2 + 0) = 0.75
    for k in (0.10, 0.25, 0.50):
        assert sg.f1_at_k_counts(y_true, y_pred, k) == (3, 2, 0)
        assert sg.f1_at_k(y_true, y_pred, k) == pytest.approx(0.75)
    # k = 0.60: TP (0,0-2) 2/3 and (1,2-6) 3/4; (2,6-8) 1/2 < 0.6 FP; (2,9-10) 1/4 FP -> TP 2, FP 3, FN 1
    #   F1 = 4 / (4 + 3 + 1) = 0.5
    assert sg.f1_at_k_counts(y_true, y_pred, 0.60) == (2, 3, 1)
    assert sg.f1_at_k(y_true, y_pred, 0.60) == pytest.approx(0.5)
    # k = 0.70: only (1,2-6) 3/4 -> TP 1, FP 4, FN 2; F1 = 2 / (2 + 4 + 2) = 0.25
    assert sg.f1_at_k_counts(y_true, y_pred, 0.70) == (1, 4, 2)
    assert sg.f1_at_k(y_true, y_pred, 0.70) == pytest.approx(0.25)


def test_matching_in_prediction_order():
    y_true = [1] * 10                                # one true segment (1, 0-10)
    y_pred = [1, 1, 0, 1, 1, 1, 1, 1, 1, 1]          # (1, 0-2) IoU 0.2, (0, 2-3) no label-0 truth, (1, 3-10) IoU 0.7
    # k = 0.1: (1,0-2) TP (0.2 >= 0.1), (0,2-3) FP, (1,3-10) FP (already matched) -> (1, 2, 0)
    assert sg.f1_at_k_counts(y_true, y_pred, 0.1) == (1, 2, 0)
    # k = 0.5: (1,0-2) FP (0.2 < 0.5), (0,2-3) FP, (1,3-10) TP -> (1, 2, 0); F1 = 2 / (2 + 2) = 0.5
    assert sg.f1_at_k_counts(y_true, y_pred, 0.5) == (1, 2, 0)
    assert sg.f1_at_k(y_true, y_pred, 0.5) == pytest.approx(0.5)
    # Edit: [1, 0, 1] vs [1]: distance 2, 1 - 2/3
    assert sg.edit_score(y_true, y_pred) == pytest.approx(1 / 3)


def test_perfect_prediction():
    y = [0, 0, 1, 1, 1, 2, 3, 3, 4, 5, 5, 0]
    assert sg.edit_score(y, y) == 1.0
    for k in (0.1, 0.25, 0.5, 1.0):
        assert sg.f1_at_k(y, y, k) == 1.0
        assert sg.f1_at_k_counts(y, y, k) == (7, 0, 0)


def test_over_segmented_prediction():
    y_true = [0] * 5 + [1] * 5                       # (0, 0-5) (1, 5-10)
    y_pred = [0, 1] * 5                              # ten one-frame segments 0,1,0,1,...
    # Levenshtein([0,1]*5, [0,1]) = 8 deletions; Edit = 1 - 8/10 = 0.2
    assert sg.edit_score(y_true, y_pred) == pytest.approx(0.2)
    # k = 0.1: (0,0-1) IoU 1/5 TP; (1,5-6) IoU 1/5 TP; the other 8 are FP (disjoint, or truth already matched)
    #   -> (2, 8, 0); F1 = 4 / (4 + 8) = 1/3
    assert sg.f1_at_k_counts(y_true, y_pred, 0.1) == (2, 8, 0)
    assert sg.f1_at_k(y_true, y_pred, 0.1) == pytest.approx(1 / 3)
    # k = 0.25: every IoU <= 1/5 -> (0, 10, 2), F1 = 0
    assert sg.f1_at_k_counts(y_true, y_pred, 0.25) == (0, 10, 2)
    assert sg.f1_at_k(y_true, y_pred, 0.25) == 0.0


def test_wrong_label():
    y_true = [0] * 4 + [1] * 4
    y_pred = [0] * 4 + [2] * 4
    # Edit: [0, 2] vs [0, 1]: one substitution -> 1 - 1/2 = 0.5
    assert sg.edit_score(y_true, y_pred) == pytest.approx(0.5)
    # (0,0-4) TP; (2,4-8) FP (no true segment of label 2); (1,4-8) never matched -> FN
    #   -> (1, 1, 1), F1 = 2 / (2 + 1 + 1) = 0.5 at every k
    for k in (0.1, 0.5, 1.0):
        assert sg.f1_at_k_counts(y_true, y_pred, k) == (1, 1, 1)
        assert sg.f1_at_k(y_true, y_pred, k) == pytest.approx(0.5)


def test_pooled_f1_sums_counts_over_clips():
    a_true = a_pred = [0, 0, 1, 1, 2, 2]             # clip "a": perfect, 3 segments: (3, 0, 0), Edit 1
    b_true, b_pred = [0] * 5 + [1] * 5, [0, 1] * 5   # clip "b": over-segmented case above, Edit 0.2
    # k=0.10: a (3,0,0), b (2,8,0) -> pooled (5,8,0): F1 = 10/18 = 5/9  (mean of per-clip F1 = (1 + 1/3)/2 = 2/3)
    # k=0.25: a (3,0,0), b (0,10,2) -> pooled (3,10,2): F1 = 6/18 = 1/3 (mean of per-clip F1 = 0.5)
    # k=0.50: same as 0.25
    # Edit pooled = mean over clips = (1 + 0.2)/2 = 0.6
    y_true = np.array(b_true + a_true)
    y_pred = np.array(b_pred + a_pred)
    clips = np.array(["b"] * 10 + ["a"] * 6)
    # riffle the two clips together, keeping each clip's own frame order
    rng = np.random.default_rng(0)
    slots = rng.permutation(np.array([0] * 10 + [1] * 6))
    perm = np.empty(16, dtype=int)
    perm[slots == 0], perm[slots == 1] = np.arange(10), np.arange(10, 16)
    for t, p, c in [(y_true, y_pred, clips), (y_true[perm], y_pred[perm], clips[perm])]:
        res = sg.segment_scores(t, p, c)
        per = res["per_clip"]
        assert list(per.columns) == ["clip", "edit", "f1@10", "f1@25", "f1@50"]
        per = per.set_index("clip")
        assert per.loc["a"].tolist() == pytest.approx([1.0, 1.0, 1.0, 1.0])
        assert per.loc["b"].tolist() == pytest.approx([0.2, 1 / 3, 0.0, 0.0])
        assert res["edit"] == pytest.approx(0.6)
        assert res["f1@10"] == pytest.approx(5 / 9)
        assert res["f1@25"] == pytest.approx(1 / 3)
        assert res["f1@50"] == pytest.approx(1 / 3)
    assert sg.segment_scores(y_true, y_pred, clips)["per_clip"]["clip"].tolist() == ["b", "a"]   # first appearance


def test_segment_ci_matches_direct_bootstrap():
    rng = np.random.default_rng(1)
    ys, ps, cs = [], [], []
    for i in range(4):
        y = np.repeat(rng.integers(0, 7, 6), rng.integers(2, 6, 6))
        p = np.where(rng.random(len(y)) < 0.2, rng.integers(0, 7, len(y)), y)
        ys.append(y), ps.append(p), cs.append(np.full(len(y), i))
    y_true, y_pred, clips = map(np.concatenate, (ys, ps, cs))
    n_boot, seed = 40, 3
    ci = sg.segment_ci(y_true, y_pred, clips, n_boot=n_boot, seed=seed)
    assert set(ci) == {"edit", "f1@10", "f1@25", "f1@50"}
    # the same resamples, scored from scratch on concatenated clips (new ids so repeats stay separate)
    draw = np.random.default_rng(seed)
    boot = {k: [] for k in ci}
    for _ in range(n_boot):
        pick = draw.integers(0, 4, 4)
        res = sg.segment_scores(np.concatenate([ys[i] for i in pick]), np.concatenate([ps[i] for i in pick]),
                                np.concatenate([np.full(len(ys[i]), j) for j, i in enumerate(pick)]))
        for k in boot:
            boot[k].append(res[k])
    for k in ci:
        assert ci[k] == pytest.approx(tuple(np.quantile(boot[k], [0.025, 0.975])))
        assert ci[k][0] <= ci[k][1]
    assert all(np.isnan(v).all() for v in sg.segment_ci(y_true, y_pred, clips, n_boot=0).values())


# --------------------------------------------------------------------------- durations

def test_segment_lengths_drop_edges():
    clips = [np.array([0, 0, 1, 1, 1, 2, 2, 0]),     # segments 0:2 1:3 2:2 0:1 -> interior 1:3, 2:2
             np.array([1, 1, 2, 2, 2, 2, 0]),        # segments 1:2 2:4 0:1     -> interior 2:4
             np.array([3, 3, 3])]                    # one segment: edge only
    inner = decoding.segment_lengths(clips)
    assert set(inner) == set(range(N_CLASSES))
    assert {c: v.tolist() for c, v in inner.items()} == {0: [], 1: [3], 2: [2, 4], 3: [], 4: [], 5: [], 6: []}
    every = decoding.segment_lengths(iter(clips), drop_edges=False)          # any iterable
    assert {c: v.tolist() for c, v in every.items()} == {0: [2, 1, 1], 1: [3, 2], 2: [2, 4], 3: [3], 4: [], 5: [], 6: []}
    # quantile 0 = the minimum, 1 = the maximum; classes with no complete segment get the floor
    assert decoding.min_durations(inner, quantile=0.0).tolist() == [1, 3, 2, 1, 1, 1, 1]
    assert decoding.min_durations(inner, quantile=1.0).tolist() == [1, 3, 4, 1, 1, 1, 1]
    assert decoding.min_durations(inner, quantile=0.0, floor=3).tolist() == [3, 3, 3, 3, 3, 3, 3]


def test_min_durations_ignore_a_few_jittered_segments():
    # one 1-frame slip among 39 segments of 20 frames: the minimum is 1, the 5% quantile is 20
    # (numpy "lower": index floor(0.05 * 39) = 1 of the sorted lengths)
    lengths = {0: np.array([1] + [20] * 39), 1: np.array([7, 9, 8])}
    assert decoding.min_durations(lengths).tolist() == [20, 7]
    assert decoding.min_durations(lengths, quantile=0.0).tolist() == [1, 7]
    assert decoding.min_durations(lengths, n_classes=3).tolist() == [20, 7, 1]


# --------------------------------------------------------------------------- the decoder: parameters

def test_decoder_parameters_by_hand():
    # min_dur 2 with mean length 5: extra frames geometric with mean 3 -> p_leave = 1/(5 - 2 + 1) = 1/4
    # mean below min_dur: p_leave = 1/max(L - m + 1, 1) = 1
    counts = np.zeros((7, 7))
    counts[SubAction.BEAT, SubAction.ADVANCE] = 3                     # BEAT -> ADVANCE 3 times, -> RESET once
    counts[SubAction.BEAT, SubAction.RESET] = 1
    counts[SubAction.LOOP_L, SubAction.GRASP] = 9                     # forbidden: ignored
    d = decoding.FsmDecoder([2, 1, 1, 1, 3, 1, 1], [5, 1, 1, 1, 2, 1, 4], counts)
    assert d.p_leave[0] == pytest.approx(1 / 4)
    assert d.p_leave[4] == pytest.approx(1.0)
    assert d.p_leave[6] == pytest.approx(1 / 4)
    # add-one smoothing: BEAT -> ADVANCE (3 + 1) / 6, -> RESET (1 + 1) / 6; single successors get 1
    assert d.exit_prob[SubAction.BEAT, SubAction.ADVANCE] == pytest.approx(4 / 6)
    assert d.exit_prob[SubAction.BEAT, SubAction.RESET] == pytest.approx(2 / 6)
    assert d.exit_prob[SubAction.LOOP_L].tolist() == [0, 0, 0, 1, 0, 0, 0]
    assert d.n_states == 10 and d.state_class.tolist() == [0, 0, 1, 2, 3, 4, 4, 4, 5, 6]


def test_fit_from_label_sequences():
    rng = np.random.default_rng(0)
    clips, durs = [], {c: [] for c in range(7)}
    for _ in range(6):
        seq = row_sequence(3)                                       # GR LR LL PL BT AD ... BT RS
        d = rng.integers(8, 15, len(seq))
        for c, n in list(zip(seq, d))[1:-1]:
            durs[int(c)].append(n)
        clips.append(np.repeat(np.array(seq, dtype=int), d))
    dec = decoding.FsmDecoder.fit(clips, quantile=0.0)
    # RESET only ends clips (edge): min_dur and mean_len come from its edge segments, not the floor 1
    resets = [int(np.sum(y == 6)) for y in clips]
    assert dec.min_dur.tolist() == [min(durs[c]) for c in range(6)] + [min(resets)]
    assert min(resets) >= 8
    assert dec.mean_len[:6] == pytest.approx([np.mean(durs[c]) for c in range(6)])
    assert dec.mean_len[6] == pytest.approx(np.mean([np.sum(y == 6) for y in clips]))
    # per clip BEAT -> ADVANCE twice and BEAT -> RESET once: (12 + 1) / (12 + 1 + 6 + 1)
    assert dec.exit_prob[4, 5] == pytest.approx(13 / 20)
    assert dec.exit_prob[4, 6] == pytest.approx(7 / 20)


# --------------------------------------------------------------------------- the decoder: Viterbi

def test_viterbi_avoids_a_forbidden_jump():
    # frames 0-2 favour class 0, frames 3-5 class 2 (frame 3 a little of class 1): 0 -> 2 is forbidden
    p = np.array([[0.9, 0.05, 0.05]] * 3 + [[0.05, 0.3, 0.65]] + [[0.05, 0.05, 0.9]] * 2)
    assert p.argmax(1).tolist() == [0, 0, 0, 2, 2, 2]
    d = decoding.FsmDecoder([1, 1, 1], [2.0, 2.0, 2.0], transitions=CYCLE3, n_classes=3)
    # allowed candidates through class 1: 0 0 0 1 2 2 (emissions .9^3 * .3 * .9^2) beats
    # 0 0 1 2 2 2 (.9^2 * .05 * .65 * .9^2) with the same transitions (2 exits, 3 stays)
    assert d.decode(p).tolist() == [0, 0, 0, 1, 2, 2]


def test_min_duration_removes_one_frame_noise():
    # every transition allowed, so only the duration model can remove the flicker at frame 4
    y = np.array([0] * 10 + [1] * 10)
    p = np.full((20, 3), 0.1)
    p[np.arange(20), y] = 0.8
    p[4] = [0.001, 0.998, 0.001]
    # min_dur 1: flicker gain log(.998/.001) = 6.9 > cost of two exits instead of two stays
    #   2 * (log(.1 * .5) - log(.9)) = 5.8, so the flicker stays
    loose = decoding.FsmDecoder([1, 1, 1], [10.0, 10.0, 10.0], transitions=ALL3, n_classes=3)
    assert loose.decode(p).tolist() == p.argmax(1).tolist()
    # min_dur 3: a class-1 segment must last 3 frames (frames 5, 6 cost 2 * log 8 more): removed
    strict = decoding.FsmDecoder([3, 3, 3], [10.0, 10.0, 10.0], transitions=ALL3, n_classes=3)
    assert strict.decode(p).tolist() == y.tolist()


def _path_logprob(y, dec, logp, transitions, start):
    """Log-probability of label sequence y along the one sub-state path that starts at sub-state
    ``start`` of class y[0] (the chain makes the rest deterministic); -inf if not allowed."""
    md = dec.min_dur
    with np.errstate(divide="ignore"):
        lp = -np.log(dec.n_states) + logp[0, y[0]]
        pos = start
        for t in range(1, len(y)):
            a, b = y[t - 1], y[t]
            if a == b:
                if pos < md[a] - 1:
                    pos += 1                                # chain, probability 1
                else:
                    lp += np.log(1 - dec.p_leave[a])        # self-loop of the last sub-state
            else:
                if pos < md[a] - 1 or b not in transitions[a]:
                    return -np.inf
                lp += np.log(dec.p_leave[a] * dec.exit_prob[a, b])
                pos = 0
            lp += logp[t, b]
    return lp


@pytest.mark.parametrize("min_dur,mean_len,transitions", [
    ([1, 1, 1], [2.0, 3.0, 1.5], CYCLE3),
    ([1, 2, 2], [2.5, 3.0, 4.0], BRANCH3),
    ([2, 1, 2], [1.5, 4.0, 2.0], BRANCH3),        # class 0: mean below min_dur -> p_leave 1
    ([2, 2, 1], [3.0, 2.0, 5.0], CYCLE3),
])
def test_viterbi_equals_brute_force(min_dur, mean_len, transitions):
    counts = np.array([[0, 5, 1], [0, 0, 0], [0, 0, 0]])
    dec = decoding.FsmDecoder(min_dur, mean_len, counts, transitions=transitions, n_classes=3)
    rng = np.random.default_rng(sum(min_dur))
    seqs = [np.array(s) for s in itertools.product(range(3), repeat=6)]
    for _ in range(8):
        p = rng.dirichlet(np.full(3, 0.7), size=6)
        logp = np.log(np.maximum(p, 1e-12))
        scores = [max(_path_logprob(s, dec, logp, transitions, j) for j in range(min_dur[s[0]])) for s in seqs]
        best = seqs[int(np.argmax(scores))]
        assert np.isfinite(max(scores))
        assert dec.decode(p).tolist() == best.tolist()
        assert _interior_ok(best, min_dur)


def _fit_real():
    rng = np.random.default_rng(5)
    clips = []
    for _ in range(8):
        seq = row_sequence(int(rng.integers(2, 5)))
        y = np.repeat(np.array(seq, dtype=int), rng.integers(15, 60, len(seq)))
        clips.append(y[int(rng.integers(0, 20)):])
    return decoding.FsmDecoder.fit(clips)


def test_random_probabilities_respect_fsm_and_durations():
    dec = _fit_real()
    assert dec.min_dur.min() >= 1 and dec.min_dur.max() > 5
    rng = np.random.default_rng(0)
    for alpha in (0.3, 1.0):
        for _ in range(3):
            p = rng.dirichlet(np.full(7, alpha), size=335)
            z = dec.decode(p)
            assert z.shape == (335,) and z.dtype == np.int64
            assert all(is_allowed(a, b) for a, b in zip(z[:-1], z[1:]))
            assert _interior_ok(z, dec.min_dur)


def test_decode_clips_aligns_with_input():
    dec = _fit_real()
    rng = np.random.default_rng(2)
    p = rng.dirichlet(np.ones(7), size=300)
    clips = np.array([2] * 100 + [0] * 120 + [1] * 80)
    riffle = rng.permutation(300)                      # clips interleaved; each clip's frames in riffle order
    pr, cr = p[riffle], clips[riffle]
    for causal, run in ((False, dec.decode), (True, dec.filter)):
        out = decoding.decode_clips(dec, pr, cr, causal=causal)
        for c in (0, 1, 2):
            m = cr == c
            assert out[m].tolist() == run(pr[m]).tolist()
        assert out.shape == (300,)


# --------------------------------------------------------------------------- the decoder: causal filter

def test_filter_is_causal():
    dec = _fit_real()
    rng = np.random.default_rng(4)
    p = rng.dirichlet(np.full(7, 0.5), size=120)
    base = dec.filter(p)
    for t in (0, 1, 17, 60, 118):
        q = p.copy()
        q[t + 1:] = rng.dirichlet(np.full(7, 0.5), size=len(q) - t - 1)
        assert dec.filter(q)[:t + 1].tolist() == base[:t + 1].tolist()


def test_the_forward_filter_resumes_where_it_stopped():
    """Fed in pieces with its belief carried over, the filter gives what one call gives (the closed
    loop feeds it frame by frame); its posteriors are distributions whose argmax is ``filter``."""
    dec = _fit_real()
    p = np.random.default_rng(5).dirichlet(np.full(7, 0.5), size=90)
    whole, alpha = dec.forward(p)
    parts, a = [], None
    for lo, hi in ((0, 1), (1, 2), (2, 30), (30, 31), (31, 90)):
        post, a = dec.forward(p[lo:hi], a)
        parts.append(post)
    np.testing.assert_allclose(np.vstack(parts), whole, rtol=0, atol=1e-12)
    np.testing.assert_allclose(a, alpha, rtol=0, atol=1e-12)
    np.testing.assert_allclose(whole.sum(axis=1), 1.0, atol=1e-9)
    assert whole.argmax(axis=1).tolist() == dec.filter(p).tolist()
    restarted, _ = dec.forward(p[40:])                  # None: a fresh start, as a clip's first frame
    assert restarted.argmax(axis=1).tolist() == dec.filter(p[40:]).tolist()


def test_filter_equals_brute_force_posterior():
    transitions = BRANCH3
    dec = decoding.FsmDecoder([1, 2, 2], [2.5, 3.0, 4.0], [[0, 5, 1], [0, 0, 0], [0, 0, 0]],
                        transitions=transitions, n_classes=3)
    rng = np.random.default_rng(7)
    p = rng.dirichlet(np.ones(3), size=5)
    logp = np.log(p)
    out = dec.filter(p)
    for t in range(5):
        mass = np.zeros(3)                              # P(frames 0..t, class at t = c), summed over paths
        for s in itertools.product(range(3), repeat=t + 1):
            s = np.array(s)
            mass[s[-1]] += sum(np.exp(_path_logprob(s, dec, logp[:t + 1], transitions, j))
                               for j in range(dec.min_dur[s[0]]))
        assert out[t] == int(np.argmax(mass))


# --------------------------------------------------------------------------- boundaries and agreement

def test_boundary_latency_by_hand():
    y_true = [0, 0, 0, 1, 1, 1, 1, 2, 2, 2]
    # boundary t=3 (-> 1, segment 3..6): first pred 1 at s=5 -> 2; boundary t=7 (-> 2): never -> NaN
    lat = sg.boundary_latency(y_true, [0, 0, 0, 0, 0, 1, 1, 1, 1, 1])
    assert lat[0] == 2 and np.isnan(lat[1]) and len(lat) == 2
    # predicted early: the search starts at the boundary -> 0; class 2 reached one frame late -> 1
    assert sg.boundary_latency(y_true, [0, 1, 1, 1, 1, 1, 1, 1, 2, 2]).tolist() == [0, 1]
    # a 2 predicted only before the true segment does not count
    assert np.isnan(sg.boundary_latency(y_true, [2, 2, 2, 1, 1, 1, 1, 1, 1, 1])[1])
    assert sg.boundary_latency([1, 1, 1], [0, 0, 0]).shape == (0,)


def test_boundary_offsets_by_hand():
    a = [0] * 5 + [1] * 5 + [2] * 5                  # boundaries 5 (0->1), 10 (1->2)
    b = [0] * 8 + [1] * 5 + [2] * 2                  # shifted late by 3: 8 (0->1), 13 (1->2)
    assert agreement.boundary_offsets(a, b).tolist() == [3, 3]
    assert agreement.boundary_offsets(b, a).tolist() == [-3, -3]
    # b has no 1 -> 2 boundary: NaN
    off = agreement.boundary_offsets(a, [0] * 4 + [1] * 11)
    assert off[0] == -1 and np.isnan(off[1])
    # nearest boundary with the same pair: b's 0->1 at 3 and 7 (its 1->0 at 6 does not count); tie -> earlier
    a2 = [0, 0, 0, 0, 0, 1, 1, 1, 1, 1]              # 0->1 at 5
    b2 = [0, 0, 0, 1, 1, 1, 0, 1, 1, 1]              # 0->1 at 3, 1->0 at 6, 0->1 at 7
    assert agreement.boundary_offsets(a2, b2).tolist() == [-2]


def test_cohen_kappa_equals_sklearn():
    from sklearn.metrics import cohen_kappa_score
    rng = np.random.default_rng(0)
    for n, agree in ((50, 0.0), (300, 0.6), (1000, 0.9)):
        a = rng.integers(0, 7, n)
        b = np.where(rng.random(n) < agree, a, rng.integers(0, 5, n))
        assert agreement.cohen_kappa(a, b) == pytest.approx(cohen_kappa_score(a, b))
    a = rng.integers(0, 7, 40)
    assert agreement.cohen_kappa(a, a) == pytest.approx(1.0)
    assert np.isnan(agreement.cohen_kappa([2, 2, 2], [2, 2, 2]))          # p_e = 1: undefined


def test_top_confusions_by_hand():
    y_true = [0] * 10 + [1] * 10 + [2] * 4
    y_pred = [0] * 7 + [1] * 3 + [1] * 8 + [2] * 2 + [0] + [2] * 3
    # row-normalised off-diagonal: GRASP->LOOP_R 3/10, LOOP_R->LOOP_L 2/10, LOOP_L->GRASP 1/4
    assert sg.top_confusions(y_true, y_pred) == [("GRASP", "LOOP_R", pytest.approx(0.3)),
                                                 ("LOOP_L", "GRASP", pytest.approx(0.25))]
    assert [(t, p) for t, p, _ in sg.top_confusions(y_true, y_pred, k=5)] == [
        ("GRASP", "LOOP_R"), ("LOOP_L", "GRASP"), ("LOOP_R", "LOOP_L")]          # zero entries left out


# --------------------------------------------------------------------------- bad input

def test_bad_input_names_the_argument():
    y = [0, 1, 1, 2]
    with pytest.raises(ValueError, match="y_pred.*length 3"):
        sg.edit_score(y, [0, 1, 1])
    with pytest.raises(ValueError, match="y_pred"):
        sg.f1_at_k(y, [0, 1, 1], 0.5)
    with pytest.raises(ValueError, match="y_true: empty"):
        sg.edit_score([], [])
    with pytest.raises(ValueError, match="labels: empty"):
        sg.segments([])
    with pytest.raises(ValueError, match="y_true: label 7 is outside 0..6"):
        sg.f1_at_k([0, 7], [0, 1], 0.5)
    with pytest.raises(ValueError, match="y_pred: label -1"):
        sg.edit_score(y, [0, 1, -1, 2])
    with pytest.raises(ValueError, match="y_true: expected a 1-d"):
        sg.edit_score([[0, 1]], [[0, 1]])
    with pytest.raises(ValueError, match="y_true: labels must be integer"):
        sg.edit_score([0.5, 1], [0, 1])
    with pytest.raises(ValueError, match="overlaps"):
        sg.f1_at_k(y, y, 0.0)
    with pytest.raises(ValueError, match="clips: length 3"):
        sg.segment_scores(y, y, [0, 0, 1])
    with pytest.raises(ValueError, match="b: length"):
        agreement.cohen_kappa(y, [0, 1])
    with pytest.raises(ValueError, match="b: length"):
        agreement.boundary_offsets(y, [0, 1])
    with pytest.raises(ValueError, match=r"labels_by_clip\[1\]: empty"):
        decoding.segment_lengths([[0, 1], []])
    with pytest.raises(ValueError, match="labels_by_clip: no clips"):
        decoding.FsmDecoder.fit([])
    with pytest.raises(ValueError, match="min_dur"):
        decoding.FsmDecoder([0, 1, 1, 1, 1, 1, 1], np.full(7, 5.0))
    with pytest.raises(ValueError, match="mean_len"):
        decoding.FsmDecoder(np.ones(7, int), [np.nan] * 7)
    dec = decoding.FsmDecoder(np.ones(7, int), np.full(7, 5.0))
    p = np.full((4, 7), 1 / 7)
    bad = p.copy()
    bad[2, 3] = np.nan
    for run in (dec.decode, dec.filter):
        with pytest.raises(ValueError, match="proba: contains NaN"):
            run(bad)
        with pytest.raises(ValueError, match=r"proba: expected shape \(T, 7\)"):
            run(p[:, :6])
        with pytest.raises(ValueError, match="proba: empty"):
            run(p[:0])
        with pytest.raises(ValueError, match="proba: values must be probabilities"):
            run(-p)
    with pytest.raises(ValueError, match="clips: length"):
        decoding.decode_clips(dec, p, [0, 0, 1])


def test_real_fsm_is_the_default():
    d = decoding.FsmDecoder(np.ones(7, int), np.full(7, 3.0))
    for a in range(7):
        assert set(np.flatnonzero(d.exit_prob[a])) == {int(b) for b in TRANSITIONS[SubAction(a)]}

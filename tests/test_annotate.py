"""Annotated videos, filmstrips and model pre-labels (rugbot.annotate, ``rugbot annotate`` / ``prelabel``),
and the labelling tool's review of pre-labels (rugbot.labelling)."""
import json
import shutil

import cv2
import numpy as np
import pandas as pd
import pytest

from rugbot import annotate, cli, params
from rugbot.decoding import FsmDecoder
from rugbot.labelling import LabelSession
from rugbot.recordings.labels import LabelError, read_boundaries, review_path
from rugbot.taxonomy import COLOURS, COLOURS_BGR, SubAction, row_sequence

P = params.load("quick")


def _toy_labels(seg=12, knots=2):
    """A run of knots as the FSM orders it, every segment ``seg`` frames (ids, one a frame)."""
    return np.repeat(np.array([int(a) for a in row_sequence(knots)]), seg)


def _prediction(truth, raw, causal=None):
    n = len(truth)
    track = pd.DataFrame({"tip_u": np.linspace(20, 140, n), "tip_v": np.linspace(30, 90, n)})
    onehot = np.eye(7)[raw]
    return annotate.ClipPrediction("toy", track, onehot, np.asarray(raw), np.asarray(raw if causal is None else causal),
                                   np.asarray(raw), "toy/model")


def test_the_colours_are_the_figures_colours_in_opencvs_order():
    assert COLOURS[0] == "#4C72B0" and COLOURS_BGR[0] == (0xB0, 0x72, 0x4C)


def test_an_annotated_frame_shows_each_rows_class_colour_at_the_cursor_column():
    truth = _toy_labels()
    raw = np.roll(truth, 5)                      # late by five frames: rows differ near each boundary
    causal = np.full(len(truth), int(SubAction.RESET))
    pred = _prediction(truth, raw, causal)
    frame = np.zeros((120, 400, 3), np.uint8)                        # wider than the clip: every frame has a column
    for k in (0, 13, 40, 59, 60, len(truth) - 1):
        img = annotate.annotated_frame(frame, k, pred, truth)
        assert img.shape[1] == 400 and img.shape[0] > 120
        x = annotate.cursor_x(400, pred.n, k)
        for i, labels in enumerate((truth, raw, causal)):          # rows: true, model, FSM
            y = 120 + 2 * annotate.STRIP_GAP + i * (annotate.STRIP_ROW + annotate.STRIP_GAP) + annotate.STRIP_ROW // 2
            assert tuple(int(c) for c in img[y, x]) == COLOURS_BGR[int(labels[k])], (k, i)
        assert (img[120, x] == 255).all()                          # the cursor tick above the rows
    without = annotate.annotated_frame(frame, 3, pred)                # no labels: two rows
    assert without.shape[0] == 120 + annotate.strip(400, pred.n, [("a", raw), ("b", raw)]).shape[0]


def test_prelabels_from_a_perfect_model_reproduce_the_true_boundaries(tmp_path):
    truth = _toy_labels()
    decoder = FsmDecoder.fit([truth, truth])
    proba = np.full((len(truth), 7), 0.01)
    proba[np.arange(len(truth)), truth] = 0.94
    decoded = decoder.decode(proba)
    np.testing.assert_array_equal(decoded, truth)
    path = annotate.write_prelabels(tmp_path / "toy.labels.csv", "toy", decoded, "toy/model")
    assert read_boundaries(path, n_frames=len(truth), clip="toy") == annotate.boundary_rows(truth)
    s = annotate.saving(truth, decoded)
    assert s["within ±2 frames"] == s["true boundaries"] == len(annotate.boundary_rows(truth)) - 1
    assert s["to place or move"] == s["to delete"] == s["edits"] == 0


def test_saving_matches_boundaries_one_to_one_within_the_tolerance():
    y = np.array([0] * 10 + [1] * 10 + [2] * 10 + [3] * 10)          # true boundaries at 10 (->1), 20 (->2), 30 (->3)
    q = np.array([0] * 11 + [1] * 14 + [2] * 3 + [3] * 2 + [2] * 10)  # at 11 (->1), 25 (->2), 28 (->3), 30 (->2)
    s = annotate.saving(y, q)                # kept: 10~11 and 30~28; 20 has none within 2 (25); delete 25 and 30
    assert (s["true boundaries"], s["pre-label boundaries"], s["within ±2 frames"]) == (3, 4, 2)
    assert (s["to place or move"], s["to delete"], s["edits"]) == (1, 2, 3)
    t = annotate.saving_table([("a", y, q), ("b", y, y)])
    assert list(t["clip"]) == ["a", "b", "all"] and t.iloc[-1]["within ±2 frames"] == 5


def test_the_labelling_tool_reviews_prelabels_and_refuses_another_clips_file(tmp_path):
    truth = _toy_labels()
    path = annotate.write_prelabels(tmp_path / "a.labels.csv", "a", truth, "toy/model")
    s = LabelSession.from_file(path, "a", len(truth))
    starts = [r[0] for r in annotate.boundary_rows(truth)]
    assert s.prelabelled_by == "toy/model" and s.unconfirmed() == starts
    assert "? pre-label, not confirmed" in s.summary() and s.progress().startswith("0 of")
    assert s.confirm(starts[1] + 3) == starts[1]                     # the boundary that starts this segment
    s.unmark(starts[2])
    s.mark(starts[2] + 1, s.starts.get(starts[2], int(truth[starts[2]])))   # moved one frame: placed by a person
    s.save(path)
    again = LabelSession.from_file(path, "a", len(truth))
    assert again.confirmed == {starts[1], starts[2] + 1} and again.prelabelled_by == "toy/model"
    hand = tmp_path / "h.labels.csv"
    shutil.copy(path, hand)
    with_hand = LabelSession.from_file(hand, "a", len(truth))        # no review file: a person's own labels
    assert with_hand.prelabelled_by is None and with_hand.unconfirmed() == []
    with pytest.raises(LabelError, match="b"):
        LabelSession.from_file(path, "b", len(truth))                # a pre-label file of another clip
    review_path(path).write_text(json.dumps({"clip": "z", "confirmed": [], "prelabelled_by": "m"}))
    with pytest.raises(LabelError, match="review"):
        LabelSession.from_file(path, "a", len(truth))


# --- the command line on a quick-scale surrogate clip (the quick paper's run store) ---------------------
@pytest.fixture
def quick_clip(quick_paper, quick_cache, monkeypatch):
    from rugbot import recordings
    monkeypatch.setenv("RUGBOT_CACHE", str(quick_cache))
    cl = recordings.clips(P, progress=False)
    return cl[(cl["split"] == "test") & ~cl["excluded"]].iloc[0]


def test_rugbot_annotate_writes_a_readable_mp4_of_the_clips_frames_and_a_filmstrip(quick_clip, tmp_path, capsys):
    out, png = tmp_path / "a.mp4", tmp_path / "a.png"
    rc = cli.main(["annotate", quick_clip["video"], "--calib", quick_clip["calibration"], "--labels", quick_clip["labels"],
                   "--params", "quick", "--out", str(out), "--filmstrip", str(png), "--model", "transformer/mixed/full/seed0"])
    assert rc == 0, capsys.readouterr().err
    cap = cv2.VideoCapture(str(out))
    n_in = int(cv2.VideoCapture(quick_clip["video"]).get(cv2.CAP_PROP_FRAME_COUNT))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == n_in and cap.read()[0]
    im = cv2.imread(str(png))
    assert im is not None and im.shape[1] == 4 * 320
    assert "agrees with the labels" in capsys.readouterr().out


def test_the_annotated_predictions_are_the_stored_runs_on_that_clip(quick_clip, quick_cache, monkeypatch):
    from rugbot import beyond, data
    ft = data.frame_table(P, progress=False)
    run = annotate.find_run(P, ft, "transformer/mixed/full/seed0")
    pred = annotate.predict_track(pd.read_parquet(quick_clip["track"]), quick_clip["clip"], run, P, beyond.fit_decoder(ft))
    np.testing.assert_array_equal(pred.raw, run.y_pred[run.clips == quick_clip["clip"]])
    assert annotate.find_run(P, ft, run.key[:10]).key == run.key
    best = annotate.find_run(P, ft)                                   # default: the best mixed model by validation
    assert best.spec["regime"] == "mixed" and best.val_macro_f1 >= run.val_macro_f1


@pytest.mark.parametrize("argv, msg", [
    (["--model", "transformer/mixed/full/seed9"], "--model transformer/mixed/full/seed9: not a run of profile quick"),
    (["--model", "deadbeef00"], "--model deadbeef00: no stored run(s) with that key"),
    (["--model", "best"], "neither a run label"),
    (["--out", "VIDEO"], "is one of the inputs"),
])
def test_annotate_refuses_bad_input_with_one_line(quick_clip, tmp_path, capsys, argv, msg):
    argv = [quick_clip["video"] if a == "VIDEO" else a for a in argv]
    base = ["annotate", quick_clip["video"], "--calib", quick_clip["calibration"], "--params", "quick"]
    rc = cli.main(base + (argv if "--out" in argv else argv + ["--out", str(tmp_path / "x.mp4")]))
    err = capsys.readouterr().err.strip().splitlines()      # progress lines first; the error is the last, one line
    assert rc == 2 and msg in err[-1] and err[-1].startswith("rugbot annotate: ")
    assert not (tmp_path / "x.mp4").exists()


def test_annotate_refuses_labels_longer_than_the_video_naming_the_row(quick_clip, tmp_path, capsys):
    bad = tmp_path / "long.labels.csv"
    rows = read_boundaries(quick_clip["labels"])
    annotate.write_prelabels(bad, quick_clip["clip"], np.repeat([r[2] for r in rows], [r[1] - r[0] + 1 + 50 * (i == len(rows) - 1)
                                                                                       for i, r in enumerate(rows)]), "m")
    rc = cli.main(["annotate", quick_clip["video"], "--calib", quick_clip["calibration"], "--params", "quick",
                   "--labels", str(bad), "--out", str(tmp_path / "x.mp4")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "row" in err and "\n" not in err and str(bad) in err   # refused before any model is read


def test_annotate_refuses_a_calibration_of_another_image_size_and_an_unreadable_video(tmp_path, capsys):
    from rugbot.recordings import surrogate
    from rugbot.tracking import write_calibration
    calib = tmp_path / "calibration.json"                       # the quick set-up's calibration: 640 x 480
    write_calibration(calib, surrogate.calibration(P.recordings, P.warp, P.tracking.aruco_dictionary, P.tracking.marker_ids))
    small = tmp_path / "small.mp4"                              # a real video of another size
    vw = cv2.VideoWriter(str(small), cv2.VideoWriter_fourcc(*"mp4v"), 20, (320, 240))
    for _ in range(5):
        vw.write(np.zeros((240, 320, 3), np.uint8))
    vw.release()
    broken = tmp_path / "broken.mp4"
    broken.write_bytes(b"not a video")
    for video, name in ((small, "calibration.json"), (broken, "broken.mp4")):
        rc = cli.main(["annotate", str(video), "--calib", str(calib), "--params", "quick", "--out", str(tmp_path / "x.mp4")])
        err = capsys.readouterr().err.strip()
        assert rc == 2 and name in err and "\n" not in err, err
    assert not (tmp_path / "x.mp4").exists()


def test_prelabel_writes_labels_then_prelabels_beside_a_persons_file(quick_clip, tmp_path, capsys):
    d = tmp_path / "clips"
    d.mkdir()
    shutil.copy(quick_clip["video"], d / "mine.mp4")
    shutil.copy(quick_clip["calibration"], d / "calibration.json")
    (d / "broken.mp4").write_bytes(b"not a video")
    assert cli.main(["prelabel", str(d), "--params", "quick", "--model", "transformer/mixed/full/seed0"]) == 0
    err = capsys.readouterr().err
    assert "skipped broken" in err
    labels = d / "mine.labels.csv"
    first = labels.read_text()
    session = LabelSession.from_file(labels, "mine", int(cv2.VideoCapture(str(d / "mine.mp4")).get(cv2.CAP_PROP_FRAME_COUNT)))
    assert session.prelabelled_by == "transformer/mixed/full/seed0" and session.unconfirmed()
    assert cli.main(["prelabel", str(d), "--params", "quick", "--model", "transformer/mixed/full/seed0"]) == 0
    assert labels.read_text() == first and (d / "mine.prelabels.csv").exists()      # never overwritten


def test_unconfirmed_prelabels_are_warned_when_a_clip_is_read(tmp_path, caplog):
    from rugbot.recordings.tracked import _warn_unreviewed
    truth = _toy_labels()
    path = annotate.write_prelabels(tmp_path / "c.labels.csv", "c", truth, "toy/model")
    with caplog.at_level("WARNING", logger="rugbot.recordings"):
        _warn_unreviewed(str(path), "c")
    n = len(annotate.boundary_rows(truth))
    assert f"c: {n} of {n} boundaries in c.labels.csv are pre-labels by toy/model" in caplog.text
    s = LabelSession.from_file(path, "c", len(truth))
    for k in list(s.starts):
        s.confirm(k)
    s.save(path)
    caplog.clear()
    with caplog.at_level("WARNING", logger="rugbot.recordings"):
        _warn_unreviewed(str(path), "c")
    assert caplog.text == ""


def test_an_order_the_fsm_forbids_is_saved_with_its_warning_named(tmp_path):
    """The labelling tool saves what a person saw, and names each transition the knot FSM forbids."""
    from rugbot.recordings.labels import read_boundaries
    s = LabelSession("a", 30)
    for f, lab in ((0, "GRASP"), (10, "PULL"), (20, "BEAT")):
        s.mark(f, lab)
    assert s.order_warnings() == ["rows 1-2: GRASP then PULL is not a transition of the FSM (Figure 3; frame 10)"]
    path = s.save(tmp_path / "a.labels.csv")
    assert read_boundaries(path, n_frames=30, clip="a", fsm="ignore") == [(0, 9, 0), (10, 19, 3), (20, 29, 4)]
    s.mark(10, "LOOP_R")
    s.mark(15, "LOOP_L")
    assert s.order_warnings() == ["rows 3-4: LOOP_L then BEAT is not a transition of the FSM (Figure 3; frame 20)"]

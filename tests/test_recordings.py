"""Real-domain clips: boundary files, the labelling tool, the surrogate demonstrator, ingestion, notebook 02."""
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from rugbot import features, params, recordings
from rugbot.labelling import LabelSession
from rugbot.recordings import surrogate
from rugbot.recordings.labels import LabelError, frame_labels, read_boundaries, write_boundaries
from rugbot.taxonomy import SubAction, is_allowed
from rugbot.tracking import read_frames
from rugbot.warp import Warp

P = params.load("quick")


# ---------------------------------------------------------------------------------------------
# boundary files
# ---------------------------------------------------------------------------------------------
def _file(tmp_path, body, name="c.labels.csv"):
    f = tmp_path / name
    f.write_text("clip,start_frame,end_frame,label\n" + body)
    return f


def test_boundary_file_round_trip(tmp_path):
    rows = [(0, 9, 0), (10, 19, 1), (20, 24, 1), (25, 39, 2)]   # a loop tied twice: same label twice
    f = write_boundaries(tmp_path / "c.labels.csv", "c", rows)
    assert read_boundaries(f, n_frames=40, clip="c") == rows
    lab = frame_labels(rows)
    assert len(lab) == 40 and lab[0] == 0 and lab[39] == 2
    # names, abbreviations and ids are all accepted
    assert read_boundaries(_file(tmp_path, "c,0,4,LR\nc,5,9,2\n", "d.csv"), 10)[0][2] == SubAction.LOOP_R


@pytest.mark.parametrize("body,n,msg", [
    ("c,0,9,GRASP\nc,8,19,LOOP_R\n", 20, "row 2: frames 8..19 overlap the previous row (which ends at 9)"),
    ("c,0,9,GRASP\nc,12,19,LOOP_R\n", 20, "row 2: gap: frames 10..11 have no label"),
    ("c,3,19,GRASP\n", 20, "row 1: gap: frames 0..2"),
    ("c,0,9,GRASP\nc,10,19,KNOT\n", 20, "row 2: unknown label 'KNOT'"),
    ("c,0,9,GRASP\nc,10,25,LOOP_R\n", 20, "row 2: end_frame 25 is past the clip end (the clip has 20 frames"),
    ("c,0,9,GRASP\nc,10,15,LOOP_R\n", 20, "row 2: gap: frames 16..19 at the clip end"),
    ("c,0,x,GRASP\n", 20, "row 1: start_frame/end_frame must be plain integers"),
    ("c,0,1_9,GRASP\n", 20, "row 1: start_frame/end_frame must be plain integers 0-9 (got '0', '1_9')"),
    ("c,0,\u0661\u0669,GRASP\n", 20, "row 1: start_frame/end_frame must be plain integers"),     # Arabic-Indic 19
    ("c,0,+19,GRASP\n", 20, "row 1: start_frame/end_frame must be plain integers"),
    ("c,0,19,\u0661\n", 20, "row 1: unknown label"),                                            # a non-ASCII 1
    ("c,0,9\n", 20, "row 1: expected 4 fields"),
    ("c,9,3,GRASP\n", 20, "row 1: need 0 <= start_frame <= end_frame"),
    ("other,0,19,GRASP\n", 20, "row 1: clip 'other' does not match the video 'c'"),
])
def test_label_loader_refuses_each_malformed_case_naming_file_and_row(tmp_path, body, n, msg):
    f = _file(tmp_path, body)
    with pytest.raises(LabelError) as e:
        read_boundaries(f, n_frames=n, clip="c")
    assert str(e.value).startswith(str(f)) and msg in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_labels_are_never_written_over_a_video(tmp_path):
    v = tmp_path / "c.mp4"
    v.write_bytes(b"video bytes")
    with pytest.raises(LabelError, match="a boundary file is a .csv"):
        write_boundaries(v, "c", [(0, 9, 0)])
    assert v.read_bytes() == b"video bytes"
    from rugbot.labelling import labelling_widget
    with pytest.raises(ValueError, match="labels file: .* is one of the inputs"):
        labelling_widget(v, v)


def test_label_files_with_a_byte_order_mark_are_read(tmp_path):
    f = tmp_path / "c.labels.csv"           # Excel's "CSV UTF-8" writes EF BB BF first
    f.write_bytes(b"\xef\xbb\xbfclip,start_frame,end_frame,label\r\nc,0,9,GRASP\r\nc,10,19,LOOP_R\r\n")
    assert read_boundaries(f, n_frames=20, clip="c") == [(0, 9, 0), (10, 19, 1)]


def test_an_order_the_fsm_forbids_is_warned_naming_the_rows_or_refused(tmp_path, caplog):
    f = _file(tmp_path, "c,0,9,GRASP\nc,10,19,LOOP_L\nc,20,29,PULL\nc,30,39,GRASP\n")
    with caplog.at_level("WARNING"):
        rows = read_boundaries(f, n_frames=40, clip="c")
    assert len(rows) == 4
    msgs = [r.getMessage() for r in caplog.records]
    assert any("rows 1-2: GRASP then LOOP_L is not a transition of the FSM" in m for m in msgs), msgs
    assert any("rows 3-4: PULL then GRASP" in m for m in msgs) and len(msgs) == 2
    with pytest.raises(LabelError, match=r"rows 1-2: GRASP then LOOP_L"):
        read_boundaries(f, n_frames=40, clip="c", fsm="refuse")
    caplog.clear()
    ok = _file(tmp_path, "c,0,9,BEAT\nc,10,19,RESET\nc,20,29,GRASP\nc,30,39,LOOP_R\nc,40,45,LOOP_R\n", "ok.csv")
    with caplog.at_level("WARNING"):
        read_boundaries(ok, n_frames=46, clip="c", fsm="refuse")       # allowed, a redone loop included
    assert not caplog.records


def test_label_loader_refuses_missing_empty_and_bad_header(tmp_path):
    for f, msg in ((tmp_path / "nope.csv", "not found"), (_file(tmp_path, "", "e.csv"), "no rows"),):
        with pytest.raises(LabelError, match=msg):
            read_boundaries(f, 10)
    bad = tmp_path / "h.csv"
    bad.write_text("clip,start,end,label\nc,0,9,GRASP\n")
    with pytest.raises(LabelError, match="h.csv: header"):
        read_boundaries(bad, 10)


def test_labelling_session_marks_boundaries_and_saves_a_file_the_loader_accepts(tmp_path):
    s = LabelSession("c", 30)
    s.mark(5, "LOOP_R")
    with pytest.raises(LabelError, match="frames 0..4 have no label"):
        s.save(tmp_path / "c.labels.csv")
    s.mark(0, SubAction.GRASP)
    s.mark(12, "LL")
    s.mark(20, 3)
    s.mark(25, "PULL")
    s.unmark(25)
    assert s.label_at(4) == 0 and s.label_at(11) == 1 and s.label_at(29) == 3
    f = s.save(tmp_path / "c.labels.csv")
    assert read_boundaries(f, 30, "c") == [(0, 4, 0), (5, 11, 1), (12, 19, 2), (20, 29, 3)]
    again = LabelSession.from_file(f, "c", 30)
    assert again.rows() == s.rows()
    with pytest.raises(ValueError, match="frame 30 outside"):
        s.mark(30, "BEAT")


# ---------------------------------------------------------------------------------------------
# the surrogate demonstrator's motion and labels (no rendering)
# ---------------------------------------------------------------------------------------------
def test_demonstrator_timeline_follows_the_fsm_and_moves_like_a_person():
    rp = params.load("paper").recordings
    lengths, redone = [], 0
    for seed in range(12):
        demo = surrogate.Demonstrator(rp, P.warp, np.random.default_rng(seed))
        segs, n_knots = demo.timeline()
        labs = [s.label for s in segs]
        assert labs[0] == SubAction.GRASP and labs[-1] == SubAction.RESET and n_knots == 3
        assert all(is_allowed(a, b) for a, b in zip(labs, labs[1:]))
        redone += sum(a == b for a, b in zip(labs, labs[1:]))      # a missed loop tied again: the label repeats
        n = int(np.ceil(segs[-1].t1 * rp.fps))
        lengths.append(n)
        tip, roll, az, el, lab = demo.poses(segs, n)
        assert np.isfinite(tip).all() and tip[:, 2].min() > 0
        speed = np.linalg.norm(np.diff(tip, axis=0), axis=1) * rp.fps
        assert speed.max() < 2.0                                 # a hand, not a jump: human reaches peak under ~2 m/s
    assert 280 < np.median(lengths) < 390 and len(set(lengths)) > 6    # "about 335 frames", stochastic
    for seed in range(12, 40):                                   # redone loops: ~6% of loops, so look at more clips
        labs = [s.label for s in surrogate.Demonstrator(rp, P.warp, np.random.default_rng(seed)).timeline()[0]]
        redone += sum(a == b for a, b in zip(labs, labs[1:]))
    assert redone > 0
    # tremor: the same clip without tremor differs by sub-millimetre, fast, zero-mean motion
    still = surrogate.Human(tremor_amp_m=0.0)
    a = surrogate.Demonstrator(rp, P.warp, np.random.default_rng(5))
    b = surrogate.Demonstrator(rp, P.warp, np.random.default_rng(5), human=still)
    (sa, _), (sb, _) = a.timeline(), b.timeline()
    d = a.poses(sa, 200)[0] - b.poses(sb, 200)[0]
    assert 0.0001 < np.abs(d[:, :2]).max() < 0.001 and abs(d[:, 0].mean()) < 0.0001


def test_the_stages_speed_ups_give_numpys_bytes():
    """The stage's hand-written z x d and its OpenCV channel swap are bitwise what the plain numpy
    they replace gives (the rendered pixels, and so every number downstream, stay the same)."""
    import mujoco

    from rugbot.recordings.surrogate.stage import Stage, _quat_z_to, _z_cross

    def numpy_quat(d):
        z = np.array([0.0, 0.0, 1.0])
        d = d / (np.linalg.norm(d) + 1e-12)
        c = float(z @ d)
        if c < -0.999999:
            return np.array([0.0, 1.0, 0.0, 0.0])
        q = np.array([1 + c, *np.cross(z, d)])
        return q / np.linalg.norm(q)

    rng = np.random.default_rng(0)
    for k in range(20000):
        v = rng.normal(size=3) * 10.0 ** rng.integers(-6, 2)
        if k % 7 == 0:
            v[rng.integers(3)] = 0.0
        if k % 11 == 0:
            v[:2] = 0.0          # along +z or -z: the degenerate branch
        assert _quat_z_to(v).tobytes() == numpy_quat(v).tobytes(), v
        assert np.array(_z_cross(v)).tobytes() == np.cross([0.0, 0.0, 1.0], v).tobytes(), v
    st = Stage(P.recordings, P.warp, P.tracking.aruco_dictionary, P.tracking.marker_ids)
    try:
        st.pose([0.1, 0.11, 0.02], -0.8, 0.5, 0.1, 1.0, 0.2, [0.05, 0.1, 0.03], [0.1, 0.11, 0.0], {1})
        bgr = st.render_whole()
        ref = mujoco.Renderer(st.model, P.recordings.height, P.recordings.width)
        ref.update_scene(st.data, camera="overhead")
        rgb = ref.render()
        ref.close()
    finally:
        st.close()
    assert bgr.flags["C_CONTIGUOUS"] and bgr.std() > 0
    assert np.array_equal(bgr, np.ascontiguousarray(rgb[:, :, ::-1]))


def test_the_composited_frame_is_bitwise_the_whole_render():
    """Stage.render draws the still scene once and only the moving geoms per frame, kept where they
    lie in front of the still depth within their projected box: the same bytes as one pass over
    every geom, for poses that put the hook under the warp threads, at and beyond the image's edge,
    lying on the table, with the left hand or the yarn away, and as tufts appear."""
    from rugbot.recordings.surrogate.stage import Stage
    from rugbot.warp import Warp

    st = Stage(P.recordings, P.warp, P.tracking.aruco_dictionary, P.tracking.marker_ids)
    warp, rng = Warp(P.warp), np.random.default_rng(3)
    thread_z = surrogate.Scene().thread_z
    boxes, stills = [], 0
    try:
        for k in range(40):
            u, v = rng.uniform(-0.3, 1.3, 2) if k % 5 == 4 else rng.uniform(0.1, 0.9, 2)   # some beyond the frame
            z = thread_z - 0.002 if k % 3 == 0 else rng.uniform(0.0, 0.05)                 # some under the threads
            tip = np.array([*warp.from_norm(u, v), z])
            lh = None if k % 4 == 1 else tip + rng.normal(size=3) * 0.04
            yarn = None if k % 6 == 2 else tip
            tied = set(range(k // 10))                                                    # a tuft every 10 poses
            held = 0.0 if k % 7 == 3 else 1.0
            st.pose(tip, rng.uniform(-np.pi, np.pi), rng.uniform(0.0, 1.2), rng.normal(), held, float(rng.uniform()), lh, yarn, tied)
            key = st._still_key
            whole, comp = st.render_whole(), st.render()
            stills += st._still_key != key
            box = st._moving_box()
            boxes.append(0 if box is None else box[2] * box[3])
            assert np.array_equal(whole, comp), (k, int((whole != comp).any(axis=2).sum()))
    finally:
        st.close()
    assert stills == 4                                  # the still scene is drawn again only when a tuft appears
    assert 0 < np.median(boxes) < P.recordings.width * P.recordings.height   # the moving pass reads back part of the frame


def test_a_blurred_frame_is_the_mean_of_its_exposures_renders(tmp_path):
    """Motion blur (``recordings.surrogate.blur_samples``; the paper profile's 3, the quick one's 1):
    a frame of the 20 fps clip is the mean of the three renders over its exposure, which a 60 fps
    clip of the same performance without blur shows one a frame. Its true tip is the middle
    render's. Checked where the hook moves fastest, around the tip, against the codec's error."""
    small = {"recordings.width": 160, "recordings.height": 120}       # a small frame: the renders are what is checked
    pa = params.load("quick", overrides={**small, "recordings.surrogate.blur_samples": 3, "recordings.frames_per_clip": 100})
    pb = params.load("quick", overrides={**small, "recordings.surrogate.blur_samples": 1, "recordings.fps": 60,
                                         "recordings.frames_per_clip": 300})    # the same seconds: the same knot
    a, b = (surrogate.render_clip({"params": p.model_dump(mode="json"), "name": name, "dir": str(tmp_path), "seed": 4})
            for p, name in ((pa, "blurred"), (pb, "fast")))
    n = a["frames"]
    assert abs(b["frames"] - 3 * n) <= 2
    ua = pd.read_csv(a["truth"])[["tip_u", "tip_v"]].to_numpy()
    ub = pd.read_csv(b["truth"])[["tip_u", "tip_v"]].to_numpy()
    assert np.array_equal(ua[:n - 1], ub[1:3 * (n - 1):3])           # the true tip: the exposure's middle render
    A, B = (np.array(list(read_frames(c["video"])), np.float32) for c in (a, b))
    assert len(A) == n and len(B) == b["frames"]
    moved = np.linalg.norm(ub[2:3 * (n - 1):3] - ub[0:3 * (n - 1):3], axis=1)  # px the tip moves within a frame's exposure
    fast = np.flatnonzero(moved > 2.0)
    assert len(fast) >= 10, moved.max()
    to_mean, to_middle = [], []
    for k in fast:
        u, v = ub[3 * k + 1].round().astype(int)
        box = (slice(max(v - 12, 0), v + 12), slice(max(u - 12, 0), u + 12))
        to_mean.append(np.abs(A[k][box] - B[3 * k:3 * k + 3].mean(axis=0)[box]).mean())
        to_middle.append(np.abs(A[k][box] - B[3 * k + 1][box]).mean())
    assert np.median(to_mean) < 0.6 * np.median(to_middle), (np.median(to_mean), np.median(to_middle))


def test_annotator_jitter_moves_boundaries_by_a_few_frames_and_keeps_rows_tiling_the_clip():
    lab = np.repeat([0, 1, 2, 3, 4, 6], [20, 30, 25, 15, 12, 18])
    rows = surrogate.annotate(lab, np.random.default_rng(1), jitter=3)
    assert rows[0][0] == 0 and rows[-1][1] == len(lab) - 1
    assert all(b[0] == a[1] + 1 for a, b in zip(rows, rows[1:]))
    true_starts = [0, 20, 50, 75, 90, 102]
    assert [r[2] for r in rows] == [0, 1, 2, 3, 4, 6]
    assert max(abs(r[0] - t) for r, t in zip(rows, true_starts)) <= 3
    assert any(r[0] != t for r, t in zip(rows, true_starts))


# ---------------------------------------------------------------------------------------------
# rendered clips, ingestion and the frame table (one quick render set shared by these tests)
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def quick_clips(quick_cache):
    with pytest.MonkeyPatch.context() as mp:   # the session's quick cache: clips are rendered once per test run
        mp.setenv("RUGBOT_CACHE", str(quick_cache))
        cl = recordings.clips(P, progress=False)
    return quick_cache, cl


@pytest.fixture
def quick(quick_clips, monkeypatch):
    monkeypatch.setenv("RUGBOT_CACHE", str(quick_clips[0]))
    return quick_clips[1]


def test_surrogate_clips_are_real_videos_with_labels_and_coverage(quick):
    cl = quick
    assert len(cl) == P.recordings.n_clips and list(cl["split"]).count("train") == P.recordings.split.train
    for r in cl.itertuples():
        cap = cv2.VideoCapture(r.video)
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        ok, f = cap.read()
        cap.release()
        assert ok and f.shape == (P.recordings.height, P.recordings.width, 3) and n == r.frames
        assert read_boundaries(r.labels, n_frames=r.frames, clip=r.clip)
        parts = r.aruco + r.tape + r.interp + r.untracked
        assert abs(parts - 1) < 1e-9 and r.excluded == (r.coverage < P.tracking.coverage_threshold)
    assert (cl["aruco"] > 0).all() and (cl["tape"] > 0).any()    # both detectors are used on the surrogate


def test_real_frame_table_contract_and_engagement_by_the_simulator_rule(quick):
    df = recordings.dataset(P, progress=False)
    features.validate_frame_table(df, "real")
    assert set(df["domain"]) == {"real"} and set(df["source"]) == {"surrogate"}
    kept = set(quick.loc[~quick["excluded"], "clip"])
    assert set(df["episode"]) == kept
    zero = [n for n in features.FEATURE_NAMES if n not in ("hook_x", "hook_y", "hook_vx", "hook_vy", "hook_engaged")]
    assert (df[zero].to_numpy() == 0).all()
    eng = Warp(P.warp).engaged(df["hook_x"].to_numpy(), df["hook_y"].to_numpy())
    np.testing.assert_array_equal(df["hook_engaged"].to_numpy(), eng)
    assert 0 < df["hook_engaged"].mean() < 1
    e = df[df["episode"] == df["episode"].iloc[0]]
    np.testing.assert_allclose(e["hook_vx"].to_numpy()[1:], np.diff(e["hook_x"].to_numpy()), atol=1e-6)
    # loops engage threads more often than GRASP/RESET away from them
    m = df.groupby("label")["hook_engaged"].mean()
    assert m[SubAction.LOOP_R] > m[SubAction.GRASP]
    # cached: the second call reads the same table back
    pd.testing.assert_frame_equal(recordings.dataset(P, progress=False), df)


def test_tracker_error_against_rendered_truth_is_small(quick):
    err = recordings.truth_error(quick)
    a = err.loc[err["source"] == "aruco", "error_px"]
    assert len(a) > 100 and a.median() < 4.0                   # ~2.5 mm at 1.6 px/mm


def test_recorded_folder_is_ingested_and_bad_files_are_excluded_with_one_line_reasons(quick, tmp_path):
    folder = tmp_path / "my_clips"
    folder.mkdir()
    good = quick.iloc[:3]
    names = []
    for i, r in enumerate(good.itertuples()):
        nm = f"take{i:02d}"
        shutil.copy(r.video, folder / f"{nm}.mp4")
        rows = read_boundaries(r.labels)
        write_boundaries(folder / f"{nm}.labels.csv", nm, rows)
        names.append(nm)
    shutil.copy(good.iloc[0]["calibration"], folder / "calibration.json")
    (folder / "junk.mp4").write_bytes(os.urandom(2048))                       # unreadable video
    v = (folder / "take00.mp4").read_bytes()
    (folder / "cut.mp4").write_bytes(v[: len(v) // 3])                       # truncated video
    shutil.copy(folder / "take01.mp4", folder / "nolabels.mp4")              # boundary file missing
    shutil.copy(folder / "take02.mp4", folder / "badlabels.mp4")
    (folder / "badlabels.labels.csv").write_text("clip,start_frame,end_frame,label\nbadlabels,0,10,GRASP\nbadlabels,5,99999,LOOP_R\n")
    rp = P.recordings.model_copy(update={"clips_dir": str(folder), "train_files": ("take00", "take01", "junk", "cut"),
                                         "val_files": ("nolabels", "badlabels"), "test_files": ("take02",)})
    p = P.model_copy(update={"recordings": rp})
    cl = recordings.clips(p, progress=False).set_index("clip")
    assert set(cl.index) == {"take00", "take01", "take02", "junk", "cut", "nolabels", "badlabels"}
    for nm, msg in (("junk", "junk.mp4: cannot open video"), ("cut", "cut.mp4: "), ("nolabels", "nolabels.labels.csv: boundary file not found"),
                    ("badlabels", "badlabels.labels.csv: row 2: frames 5..99999 overlap")):
        assert cl.loc[nm, "excluded"] and msg in cl.loc[nm, "reason"] and "\n" not in cl.loc[nm, "reason"], (nm, cl.loc[nm, "reason"])
    df = recordings.dataset(p, progress=False)
    assert set(df["source"]) == {"recorded"}
    want = {nm for nm in names if not cl.loc[nm, "excluded"]}
    assert set(df["episode"]) == want and len(want) >= 2
    assert dict(df.groupby("episode")["split"].first()) == {k: v for k, v in {"take00": "train", "take01": "train", "take02": "test"}.items() if k in want}
    # frame counts and labels come from the recorded files, the same as the surrogate's
    t0 = df[df["episode"] == "take00"]
    assert len(t0) == good.iloc[0]["frames"] and (t0["label"].to_numpy() == frame_labels(read_boundaries(folder / "take00.labels.csv"))).all()


def test_missing_calibration_excludes_every_clip_naming_it(quick, tmp_path):
    folder = tmp_path / "c"
    folder.mkdir()
    shutil.copy(quick.iloc[0]["video"], folder / "a.mp4")
    shutil.copy(quick.iloc[0]["labels"], folder / "a.labels.csv")
    rp = P.recordings.model_copy(update={"clips_dir": str(folder), "train_files": ("a",), "val_files": (), "test_files": ()})
    cl = recordings.clips(P.model_copy(update={"recordings": rp}), progress=False)
    assert cl["excluded"].all() and "calibration.json: calibration file not found" in cl["reason"].iloc[0]


def test_notebook_02_executes_in_the_quick_profile(quick_paper):
    import json
    out = quick_paper
    assert json.loads((out / "MANIFEST.json").read_text())["notebooks"]["02_tracking"]["status"] == "ok"
    for f in ("fig4_tracking.png", "coverage.csv", "coverage.md", "tracking_error.csv", "tracking_error.md"):
        assert (out / f).stat().st_size > 100, f
    cov = pd.read_csv(out / "coverage.csv")
    assert len(cov) == P.recordings.n_clips + 3 and "paper: representative clip" in cov["clip"].iloc[-1]
    assert cov["coverage_%"].iloc[-1] == 87.2


def test_labelling_notebook_opens_a_clip_and_builds_the_widget(quick, tmp_path, monkeypatch):
    import papermill
    from rugbot.params import REPO_ROOT
    monkeypatch.setenv("RUGBOT_OUT", str(tmp_path / "out"))
    nb = papermill.execute_notebook(str(REPO_ROOT / "notebooks" / "label_boundaries.ipynb"), str(tmp_path / "label.ipynb"),
                                    parameters={"profile": "quick"}, kernel_name="python3", progress_bar=False)
    text = "".join(o.get("text", "") for c in nb.cells for o in c.get("outputs", []))
    assert "GRASP" in text                                           # the session summary lists the loaded boundaries
    copy = tmp_path / "out" / "labels" / "clip_000.labels.csv"
    assert read_boundaries(copy, clip="clip_000")                    # edits a copy, never the cached boundary file


def test_broken_cache_entries_are_regenerated_and_never_drop_a_good_clip(quick_clips, tmp_path, monkeypatch, caplog):
    """A truncated track, surrogate video or frame table in the cache is moved aside, named in one
    line and made again: the clip list and the frame table come out as from a sound cache."""
    import shutil
    src, cl = quick_clips
    cache = tmp_path / "cache"
    # not the entries being written now (the other worker's quick run writes this cache as it goes)
    shutil.copytree(src, cache, ignore=shutil.ignore_patterns("runs", "embeddings", "sim", "*.tmp", "*.tmp.*"))
    monkeypatch.setenv("RUGBOT_CACHE", str(cache))
    want = recordings.dataset(P, progress=False)
    keep = cl[~cl["excluded"]].iloc[0]
    track = next((cache / "tracks").glob(f"{keep['clip']}-*.parquet"))
    track.write_bytes(track.read_bytes()[:100])                              # a cut-short track
    video = Path(str(cl[~cl["excluded"]].iloc[1]["video"]).replace(str(src), str(cache)))
    video.write_bytes(video.read_bytes()[:300])                              # a cut-short rendered clip
    for f in (cache / "real").glob("frames-*.parquet"):                  # one byte changed: still parses,
        b = bytearray(f.read_bytes())                                        # but is not what was written
        b[len(b) // 2] ^= 0x01
        f.write_bytes(bytes(b))
    with caplog.at_level("WARNING"):
        again = recordings.clips(P, progress=False)
        got = recordings.dataset(P, progress=False)
    assert list(again["excluded"]) == list(cl["excluded"]) and list(again["clip"]) == list(cl["clip"])
    pd.testing.assert_frame_equal(got, want)
    msgs = " ".join(r.getMessage() for r in caplog.records)
    assert str(track) in msgs and "checksum mismatch" in msgs and str(video) in msgs, msgs
    assert list((cache / "tracks").glob("*.bad-*")) and list((cache / "real").glob("*.bad-*"))
    # an entry copied onto another entry's name is not used either
    # (this set's own tracks: the cache may also hold tracks of other render sets' clips of the same names)
    a, b = (Path(t) for t in again.loc[~again["excluded"], "track"].iloc[:2])
    b.write_bytes(a.read_bytes())
    (b.parent / (b.name + ".sha256")).write_bytes((a.parent / (a.name + ".sha256")).read_bytes())
    caplog.clear()
    with caplog.at_level("WARNING"):
        third = recordings.clips(P, progress=False)
    assert "copied onto another entry's name" in " ".join(r.getMessage() for r in caplog.records)
    assert list(third["excluded"]) == list(cl["excluded"])


def test_a_broken_sim_cache_is_regenerated(tmp_path, monkeypatch, caplog):
    from rugbot import sim
    q = P.model_copy(update={"sim": P.sim.model_copy(update={"episodes": 2})})
    monkeypatch.setenv("RUGBOT_CACHE", str(tmp_path / "c"))
    first = sim.dataset(q, progress=False)
    table = next((tmp_path / "c" / "sim").glob("*.parquet"))
    table.write_bytes(table.read_bytes()[:200])
    with caplog.at_level("WARNING"):
        again = sim.dataset(q, progress=False)
    pd.testing.assert_frame_equal(again, first)
    assert "checksum mismatch" in " ".join(r.getMessage() for r in caplog.records)


def test_a_scene_that_cannot_composite_exactly_renders_in_one_pass():
    """A light of the model's own (shadows), a translucent geom or a reflective material would make
    the still and moving passes differ from one pass: the stage then renders whole. A translucent
    left palm over the warp, composited, blends over a cleared background instead of the threads
    (8,422 pixels differ when the guard is switched off)."""
    from rugbot.recordings.surrogate.stage import Stage, composites_exactly

    st = Stage(P.recordings, P.warp, P.tracking.aruco_dictionary, P.tracking.marker_ids)
    try:
        m = st.model
        assert composites_exactly(m)
        m.mat_reflectance[0] = 0.3
        assert not composites_exactly(m)
        m.mat_reflectance[:] = 0.0
        assert composites_exactly(m)
        st.pose([0.1, 0.11, 0.02], -0.8, 0.5, 0.1, 1.0, 0.0, [0.0, 0.0, 0.03])   # the left hand over the warp
        opaque = st.render()
        palm = int(np.flatnonzero(np.asarray(m.geom_bodyid) == m.body("l_palm").id)[0])
        m.geom_rgba[palm, 3] = 0.5                        # a translucent palm, set while the stage is in use
        assert not composites_exactly(m)
        frame = st.render()
        assert np.array_equal(frame, st.render_whole()) and not np.array_equal(frame, opaque)
    finally:
        st.close()

"""The hook tracker: markers at known positions, the tape fallback, gap filling, coverage, bad input."""
import json
import os
import re

import cv2
import numpy as np
import pandas as pd
import pytest

from rugbot import params
from rugbot.recordings import surrogate
from rugbot.tracking import (CalibrationError, HookTracker, TrackError, coverage, fill_gaps, load_calibration,
                             track_frames, track_video)

P = params.load("quick")


@pytest.fixture(scope="module")
def calib_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("calib") / "calibration.json"
    path.write_text(json.dumps(surrogate.calibration(P.recordings, P.warp, P.tracking.aruco_dictionary, P.tracking.marker_ids)))
    return path


def test_marker_drawn_at_known_corners_is_found_within_a_pixel_and_gives_the_tip(calib_path):
    # a real DICT_4X4_50 marker image warped onto a frame at known (tilted, perspective) corners
    calib = load_calibration(calib_path)
    marker = surrogate.marker_image(P.tracking.aruco_dictionary, 1, surrogate.Rig(), px_per_cell=20)
    m = marker.shape[0]
    b = 20 / m  # the 1-cell quiet zone, as a fraction of the printed square
    frame = np.full((480, 640, 3), 90, np.uint8)
    dst = np.array([[300.3, 200.7], [352.1, 209.2], [346.4, 259.9], [293.8, 252.5]], np.float32)
    # corners of the printed square whose inner black square lands on dst
    H_in = cv2.getPerspectiveTransform(np.float32([[0, 0], [1, 0], [1, 1], [0, 1]]), dst)
    outer = cv2.perspectiveTransform(np.float32([[[-b / (1 - 2 * b)] * 2, [1 + b / (1 - 2 * b), -b / (1 - 2 * b)],
                                                  [1 + b / (1 - 2 * b)] * 2, [-b / (1 - 2 * b), 1 + b / (1 - 2 * b)]]]), H_in)[0]
    H = cv2.getPerspectiveTransform(np.float32([[0, 0], [m, 0], [m, m], [0, m]]), outer)
    warped = cv2.warpPerspective(marker, H, (640, 480), flags=cv2.INTER_LINEAR)
    cover = cv2.warpPerspective(np.full_like(marker, 255), H, (640, 480))
    frame = np.where(cover > 0, warped, frame)
    tr = HookTracker(calib, P.tracking)
    found = tr.markers(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
    assert [i for i, _ in found] == [1]
    corner_err = np.abs(found[0][1] - dst).max()
    assert corner_err < 1.0, corner_err                         # stated bound: 1 px per corner (sub-pixel refined)
    d = tr.detect(frame)
    u, v = calib.marker_tip_uv[1]
    want = cv2.perspectiveTransform(np.float32([[[u, v]]]), H_in)[0, 0]
    # the tip lies ~3 marker widths beyond the marker, so corner errors grow ~6x: stated bound 6 px
    assert d.source == "aruco" and np.hypot(*(np.array(d.tip) - want)) < 6.0


@pytest.mark.parametrize("roll", [0, 120, 240])
def test_rendered_hook_tip_is_found_from_the_fin_geometry_within_3_px(calib_path, roll):
    # MuJoCo frame of the surrogate scene; the fin facing the camera carries a marker
    img, truth = surrogate.render_still(P, (0.42, 0.45), roll_deg=roll)
    d = HookTracker(load_calibration(calib_path), P.tracking).detect(img)
    assert d.source == "aruco" and len(d.markers) >= 1
    assert np.hypot(*(np.array(d.tip) - truth)) < 3.0           # stated bound: 3 px (~2 mm) at 640x480


def test_hsv_tape_fallback_takes_over_when_fingers_hide_the_fins(calib_path):
    img, truth = surrogate.render_still(P, (0.6, 0.4), roll_deg=0, finger_over_fins=1.0)
    d = HookTracker(load_calibration(calib_path), P.tracking).detect(img)
    assert d.markers == [] and d.source == "tape"
    assert np.hypot(*(np.array(d.tip) - truth)) < 8.0            # stated bound for the tape: 8 px (~5 mm)
    # and with the tape painted out too, nothing is claimed
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    mask = cv2.inRange(hsv, np.array(P.tracking.tape_hsv_low, np.uint8), np.array(P.tracking.tape_hsv_high, np.uint8))
    img2 = img.copy()
    img2[cv2.dilate(mask, np.ones((5, 5), np.uint8)) > 0] = (120, 120, 120)
    assert HookTracker(load_calibration(calib_path), P.tracking).detect(img2).source == "none"


def test_gap_filling_fills_five_frames_but_not_six():
    src = np.array(["aruco"] + ["none"] * 5 + ["tape"] + ["none"] * 6 + ["aruco"] + ["none"] * 2, dtype=object)
    uv = np.full((len(src), 2), np.nan)
    for i in np.where(src != "none")[0]:
        uv[i] = (10.0 * i, 2.0 * i)
    s, f = fill_gaps(src, uv, max_gap=5)
    assert list(s[1:6]) == ["interp"] * 5 and list(s[7:13]) == ["none"] * 6
    assert list(s[-2:]) == ["none", "none"]                      # a run at the clip's end is never filled
    np.testing.assert_allclose(f[1:6, 0], [10, 20, 30, 40, 50])  # linear between frames 0 and 6
    assert np.isnan(f[7:13]).all()
    s0, _ = fill_gaps(src, uv, max_gap=0)
    assert not (s0 == "interp").any()


def test_coverage_accounting_adds_up_to_100_percent():
    rng = np.random.default_rng(3)
    src = rng.choice(["aruco", "tape", "none"], size=337, p=[0.45, 0.35, 0.2]).astype(object)
    src[100:130] = "none"  # the fins and the tape hidden for 1.5 s
    s, _ = fill_gaps(src, np.where((src != "none")[:, None], 1.0, np.nan) * np.ones((len(src), 2)), 5)
    c = coverage(s)
    assert c["interp"] > 0 and c["untracked"] > 0
    assert abs(c["aruco"] + c["tape"] + c["interp"] + c["untracked"] - 1.0) < 1e-12
    assert abs(c["coverage"] - (1 - c["untracked"])) < 1e-12 and c["frames"] == 337


def _write_video(path, frames, fps=20):
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (frames[0].shape[1], frames[0].shape[0]) if frames else (640, 480))
    for f in frames:
        vw.write(f)
    vw.release()


@pytest.fixture(scope="module")
def short_video(tmp_path_factory):
    d = tmp_path_factory.mktemp("vid")
    img, _ = surrogate.render_still(P, (0.42, 0.45))
    occ, _ = surrogate.render_still(P, (0.42, 0.45), finger_over_fins=1.0)
    frames = [img] * 6 + [occ] * 4 + [img] * 6
    _write_video(d / "clip.mp4", frames)
    return d / "clip.mp4"


def test_track_video_writes_parquet_and_accounts_for_every_frame(short_video, calib_path, tmp_path):
    out = tmp_path / "t.parquet"
    df = track_video(short_video, calib_path, out, P.tracking)
    back = pd.read_parquet(out)
    assert len(df) == len(back) == 16 and list(back["frame"]) == list(range(16))
    assert set(back["source"].astype(str)) == {"aruco", "tape"}
    c = df.attrs["coverage"]
    assert c["aruco"] == 12 / 16 and c["tape"] == 4 / 16 and c["coverage"] == 1.0
    # normalised into the warp-frame box where the tip was put
    assert np.allclose(back["x"].median(), 0.42, atol=0.02) and np.allclose(back["y"].median(), 0.45, atol=0.06)


def test_rugbot_track_command_line(short_video, calib_path, tmp_path):
    from rugbot import cli
    out = tmp_path / "cli.parquet"
    assert cli.main(["track", str(short_video), "--calib", str(calib_path), "--out", str(out), "--params", "quick"]) == 0
    assert len(pd.read_parquet(out)) == 16


def test_rugbot_track_reports_coverage_and_fails_a_video_with_nothing_in_it(short_video, calib_path, tmp_path, capsys):
    from rugbot import cli
    assert cli.main(["track", str(short_video), "--calib", str(calib_path), "--out", str(tmp_path / "ok.parquet"),
                     "--params", "quick"]) == 0
    assert "coverage 100.0% (aruco 75.0%, tape 25.0%, interp 0.0%, untracked 0.0%)" in capsys.readouterr().out
    for name, frames in (("blank.mp4", [np.full((480, 640, 3), 90, np.uint8)] * 8),           # no markers, no tape
                         ("still.mp4", [cv2.imread(str(_still_png(tmp_path)))] * 1)):            # one image as a video
        v = tmp_path / name
        _write_video(v, frames)
        rc = cli.main(["track", str(v), "--calib", str(calib_path), "--out", str(tmp_path / f"{name}.parquet"), "--params", "quick"])
        out, err = capsys.readouterr()
        assert rc == 3 and "coverage 0.0%" in out and "below tracking.coverage_threshold 80%" in err, (name, out, err)


def _still_png(tmp_path):
    p = tmp_path / "still.png"
    cv2.imwrite(str(p), np.full((480, 640, 3), 200, np.uint8))
    return p


def test_rugbot_track_never_overwrites_its_inputs(short_video, calib_path, tmp_path, capsys):
    """--out naming the video or the calibration (directly, through a symlink or a hard link),
    an empty --out or a folder: exit 2 with one line, and every input byte for byte as it was."""
    import shutil
    from rugbot import cli
    video, calib = tmp_path / "clip.mp4", tmp_path / "calib.json"
    shutil.copy(short_video, video)
    shutil.copy(calib_path, calib)
    before = {p: p.read_bytes() for p in (video, calib)}
    (tmp_path / "link.mp4").symlink_to(video)
    os.link(calib, tmp_path / "hard.json")
    for out in (video, calib, tmp_path / "link.mp4", tmp_path / "hard.json", "", tmp_path):
        rc = cli.main(["track", str(video), "--calib", str(calib), "--out", str(out), "--params", "quick"])
        err = capsys.readouterr().err
        assert rc == 2 and err.count("\n") == 1 and "track output" in err, (out, err)
    assert all(p.read_bytes() == b for p, b in before.items())


def test_bad_videos_give_one_line_errors_naming_the_file(short_video, calib_path, tmp_path):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(os.urandom(4096))
    empty = tmp_path / "empty.mp4"
    _write_video(empty, [])
    trunc = tmp_path / "trunc.mp4"
    trunc.write_bytes(short_video.read_bytes()[: short_video.stat().st_size // 2])
    for bad in (junk, empty, trunc, tmp_path / "missing.mp4"):
        with pytest.raises(TrackError) as e:
            track_video(bad, calib_path, None, P.tracking)
        assert str(bad) in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(TrackError, match="missing.mp4: video file not found"):   # the truth, not "cannot open"
        track_video(tmp_path / "missing.mp4", calib_path, None, P.tracking)
    with pytest.raises(TrackError, match="is a folder, not a video file"):
        track_video(tmp_path, calib_path, None, P.tracking)
    with pytest.raises(TrackError, match="zero frames"):
        track_frames(iter([]), load_calibration(calib_path), P.tracking, name="nothing.mp4")


def test_calibration_that_does_not_fit_is_refused_naming_the_file_and_field(short_video, calib_path, tmp_path):
    good = json.loads(calib_path.read_text())
    cases = {
        "size": ({**good, "image_size": [320, 240]}, "does not fit video"),
        "order": ({**good, "warp_box_px": good["warp_box_px"][::-1]}, "warp_box_px"),
        "missing": ({k: v for k, v in good.items() if k != "rig"}, "rig: required"),
        "ids": ({**good, "rig": {**good["rig"], "marker_tip_uv": {"0": [0, 0]}}}, "marker_tip_uv"),
    }
    for name, (obj, msg) in cases.items():
        f = tmp_path / f"{name}.json"
        f.write_text(json.dumps(obj))
        with pytest.raises(CalibrationError) as e:
            track_video(short_video, f, None, P.tracking)
        assert str(f) in str(e.value) and msg in str(e.value), (name, str(e.value))
    # NaN / Infinity anywhere (JSON's constants, YAML's .nan / .inf) are refused, naming the field
    text = calib_path.read_text()
    for i, (token, where) in enumerate((("NaN", "warp_box_px"), ("Infinity", "warp_box_px"), ("-Infinity", "warp_box_px"))):
        obj = json.loads(text)
        f = tmp_path / f"nonfinite{i}.json"
        f.write_text(json.dumps(obj).replace(str(obj["warp_box_px"][0][0]), token, 1))
        with pytest.raises(CalibrationError, match="NaN and Infinity are refused"):
            load_calibration(f)
    import yaml as _yaml
    for val, field in ((".nan", "rig.tape_tip_px"), (".inf", "image_size[0]")):
        obj = json.loads(text)
        f = tmp_path / f"nonfinite-{field}.yaml"
        if field == "rig.tape_tip_px":
            obj["rig"]["tape_tip_px"] = "@@"
        else:
            obj["image_size"][0] = "@@"
        f.write_text(_yaml.safe_dump(obj).replace("'@@'", val))
        with pytest.raises(CalibrationError, match=rf"{re.escape(field)}: not a finite number"):
            load_calibration(f)
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(CalibrationError, match="broken.json: not valid JSON"):
        load_calibration(broken)
    y = tmp_path / "calib.yaml"
    import yaml
    y.write_text(yaml.safe_dump(good))
    assert load_calibration(y).image_size == (640, 480)


def test_tape_fallback_takes_a_solid_band_and_ignores_a_thin_orange_fringe(calib_path):
    calib = load_calibration(calib_path)
    orange = (13, 110, 255)  # BGR of the tape's colour
    hd = np.array(calib.handle_dir)
    img = np.full((480, 640, 3), 90, np.uint8)
    cv2.circle(img, (450, 300), 45, orange, 3)             # the blurred edge of a hand over red yarn: a ring
    tr = HookTracker(calib, P.tracking)
    assert tr.detect(img).source == "none"
    c = np.array([250.0, 200.0])
    box = cv2.boxPoints(((c[0], c[1]), (30, 10), float(np.degrees(np.arctan2(hd[1], hd[0])))))
    cv2.fillPoly(img, [np.round(box).astype(np.int32)], orange)   # the tape band, its long axis along the shaft
    d = tr.detect(img)
    assert d.source == "tape" and np.hypot(*(np.array(d.tape_centre) - c)) < 1.0
    want = c - calib.tape_tip_px * hd                       # the tip lies beyond the band, away from the handle
    assert np.hypot(*(np.array(d.tip) - want)) < 1.5


def test_a_marker_whose_homography_throws_the_tip_impossibly_far_is_dropped(calib_path):
    calib = load_calibration(calib_path)
    tr = HookTracker(calib, P.tracking)
    square = np.array([[300.0, 200.0], [330.0, 200.0], [330.0, 230.0], [300.0, 230.0]])
    assert tr.plausible(0, square)
    # a marker seen in strong (mis-estimated) perspective: the tip lies near the homography's vanishing line
    H = np.array([[30.0, 0, 300], [0, 30.0, 200], [0.3, 0, 1.0]])
    q = np.array([[0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]]) @ H.T
    skewed = q[:, :2] / q[:, 2:]
    tip, _ = tr.tip_from_marker(0, skewed)
    assert np.linalg.norm(tip - skewed.mean(0)) > 500 and not tr.plausible(0, skewed)


def test_ctrl_c_during_rugbot_track_stops_quietly_with_130_and_leaves_no_output(short_video, calib_path, tmp_path):
    import signal
    import subprocess
    import sys
    import time
    cap = cv2.VideoCapture(str(short_video))
    ok, f = cap.read()
    cap.release()
    long = tmp_path / "long.mp4"
    _write_video(long, [f] * 2400)                         # long enough to still be tracking at the signal
    out = tmp_path / "t.parquet"
    proc = subprocess.Popen([sys.executable, "-m", "rugbot.cli", "track", str(long), "--calib", str(calib_path),
                             "--out", str(out), "--params", "quick"], stderr=subprocess.PIPE, text=True,
                            # a suite started in the background (nohup, `make test &`) inherits SIGINT ignored,
                            # and Python keeps an ignored SIGINT ignored: give the child the default, as a terminal does
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    first = proc.stderr.readline()                         # the start line: imports done, tracking begun
    assert "tracking" in first, first
    time.sleep(0.3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err and "interrupted" in err, err
    assert not out.exists() and not list(tmp_path.glob(".t.parquet*"))

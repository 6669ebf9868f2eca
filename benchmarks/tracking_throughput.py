"""Tracked frames per second on one paper-scale surrogate clip, beside the 20 fps real-time rate.

    .venv/bin/python benchmarks/tracking_throughput.py [--profile paper]

Renders one surrogate clip (paper profile: ~335 frames at 640x480) into a temporary folder,
then times (a) decoding alone (the reference: no tracker can beat it) and (b) the whole tracker
(`rugbot.tracking.track_video`: ArUco, tape fallback, gap filling, normalisation). The last line is
``RESULT tracking_throughput <fps> frames/s realtime_fps=20 ...``.
"""
import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rugbot import params  # noqa: E402
from rugbot.recordings import surrogate  # noqa: E402
from rugbot.tracking import read_frames, track_video, write_calibration  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    p = params.load(a.profile)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        r = surrogate.render_clip({"params": p.model_dump(mode="json"), "name": "bench", "dir": d, "seed": 12345})
        render_s = time.perf_counter() - t0
        calib = Path(d) / "calibration.json"
        write_calibration(calib, surrogate.calibration(p.recordings, p.warp, p.tracking.aruco_dictionary, p.tracking.marker_ids))
        n = r["frames"]
        dec, trk = [], []
        for _ in range(a.repeat):
            t0 = time.perf_counter()
            k = sum(1 for _ in read_frames(r["video"]))
            dec.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            df = track_video(r["video"], calib, None, p.tracking)
            trk.append(time.perf_counter() - t0)
        assert k == n == len(df)
    fps, dec_fps = n / min(trk), n / min(dec)
    cov = df.attrs["coverage"]
    print(f"clip: {n} frames {p.recordings.width}x{p.recordings.height}, rendered in {render_s:.1f} s "
          f"({n / render_s:.1f} frames/s with {p.recordings.surrogate.blur_samples} renders per frame)")
    print(f"decode only (reference): {dec_fps:.0f} frames/s; tracker: {fps:.0f} frames/s; real time: {p.recordings.fps} frames/s")
    print(f"coverage {100 * cov['coverage']:.1f}% (ArUco {100 * cov['aruco']:.1f}%, tape {100 * cov['tape']:.1f}%, "
          f"interp {100 * cov['interp']:.1f}%, untracked {100 * cov['untracked']:.1f}%)")
    print(f"RESULT tracking_throughput {fps:.1f} frames/s realtime_fps={p.recordings.fps} x_realtime={fps / p.recordings.fps:.1f} "
          f"decode_fps={dec_fps:.1f} render_fps={n / render_s:.1f} frames={n} size={p.recordings.width}x{p.recordings.height}")


if __name__ == "__main__":
    main()

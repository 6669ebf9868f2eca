"""The ``rugbot`` command line.

    rugbot params check FILE                      exit 0 when valid, 2 with a one-line reason
    rugbot track VIDEO --calib FILE --out OUT.parquet [--params FILE]
                                                  exit 0 tracked, 2 bad input, 3 coverage below the threshold
    rugbot status [OUTPUT_DIR]                    are figures/ (or OUTPUT_DIR) current for this code? exit 0 yes, 1 no
"""
from __future__ import annotations

import argparse
import sys


def _params_check(args) -> int:
    from rugbot import params

    try:
        p = params.load(args.file)
    except params.ParamsError as e:
        print(e, file=sys.stderr)
        return 2
    print(f"{args.file}: ok (profile {p.profile}, params hash {p.hash()})")
    return 0


def _track(args) -> int:
    from rugbot import params, tracking

    try:
        p = params.load(args.params)
        df = tracking.track_video(args.video, args.calib, args.out, tracking_params=p.tracking, on_start=lambda n: print(
            f"rugbot track: {args.video}: tracking {n} frames (Ctrl-C stops it, leaving no output) ...",
            file=sys.stderr, flush=True))
    except (params.ParamsError, ValueError, OSError) as e:
        print(f"rugbot track: {e}", file=sys.stderr)
        return 2
    c = df.attrs.get("coverage", {})
    split = ", ".join(f"{k} {100 * c.get(k, 0):.1f}%" for k in ("aruco", "tape", "interp", "untracked"))
    cov, thr = c.get("coverage", 0.0), p.tracking.coverage_threshold
    print(f"{args.video}: {len(df)} frames -> {args.out}; coverage {100 * cov:.1f}% ({split})")
    if cov < thr:   # the track is written, but it is not usable: say so and fail, so a script notices
        print(f"rugbot track: {args.video}: coverage {100 * cov:.1f}% is below tracking.coverage_threshold "
              f"{100 * thr:.0f}%: the recordings pipeline would exclude this clip (exit 3)", file=sys.stderr)
        return 3
    return 0


def _status(args) -> int:
    from rugbot import runner

    current, message = runner.status(args.out)
    print(message)
    return 0 if current else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="rugbot", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)

    pp = sub.add_parser("params", help="params files")
    psub = pp.add_subparsers(dest="action", required=True)
    pc = psub.add_parser("check", help="validate a params file")
    pc.add_argument("file")
    pc.set_defaults(func=_params_check)

    tr = sub.add_parser("track", help="track the hook in one overhead video")
    tr.add_argument("video")
    tr.add_argument("--calib", required=True, help="warp calibration file of the setup")
    tr.add_argument("--out", required=True, help="output Parquet of per-frame hook positions and features")
    tr.add_argument("--params", default="paper", help="params file or profile for the tracker settings (default: paper)")
    tr.set_defaults(func=_track)

    st = sub.add_parser("status", help="are the outputs current for the checked-out code and params?")
    st.add_argument("out", nargs="?", default="figures", help="output folder with a MANIFEST.json (default: figures)")
    st.set_defaults(func=_status)

    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:    # Ctrl-C: no traceback; outputs are written atomically, so none is left half-done
        print(f"rugbot {args.cmd}: interrupted; nothing was written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

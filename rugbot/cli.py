"""The ``rugbot`` command line.

    rugbot params check FILE                      exit 0 when valid, 2 with a one-line reason
    rugbot track VIDEO --calib FILE --out OUT.parquet [--params FILE]
                                                  exit 0 tracked, 2 bad input, 3 coverage below the threshold
    rugbot status [OUTPUT_DIR]                    are figures/ (or OUTPUT_DIR) current for this code? exit 0 yes, 1 no
    rugbot annotate VIDEO --calib FILE --out OUT.mp4 [--labels FILE] [--model RUN] [--filmstrip PNG] [--params FILE]
                                                  a stored model's predictions drawn on the clip; exit 2 bad input
    rugbot prelabel CLIPS_DIR [--model RUN] [--calib FILE] [--params FILE]
                                                  <clip>.labels.csv (or .prelabels.csv) from the model's FSM decoding
"""
from __future__ import annotations

import argparse
from pathlib import Path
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


def _model_and_decoder(args, p):
    """The stored run named by ``--model`` (default: the best mixed model by validation) and the FSM decoder
    fitted on the profile's real training clips (both read from the caches the paper run wrote)."""
    from rugbot import annotate, beyond, data

    print(f"rugbot {args.cmd}: reading the {p.profile} frame table and run store ...", file=sys.stderr, flush=True)
    ft = data.frame_table(p, progress=False)
    run = annotate.find_run(p, ft, args.model)
    print(f"rugbot {args.cmd}: model {annotate.run_label(run)} (key {run.key}, validation macro-F1 "
          f"{run.val_macro_f1:.3f})", file=sys.stderr, flush=True)
    return run, beyond.fit_decoder(ft, p.beyond.min_duration_quantile)


def _annotate(args) -> int:
    from rugbot import annotate, params
    from rugbot.cache import check_output
    from rugbot.errors import RugbotError
    from rugbot.tracking import load_calibration
    from rugbot.tracking.tracker import video_info

    try:
        p = params.load(args.params)
        out = check_output(args.out, args.video, args.calib, args.labels, what="--out")
        if args.filmstrip:
            check_output(args.filmstrip, args.video, args.calib, args.labels, args.out, what="--filmstrip")
        n, w, h, _ = video_info(args.video)                     # cheap checks first: the video, its calibration,
        load_calibration(args.calib).check_video(args.video, w, h)
        truth = annotate.truth_of(args.labels, n, Path(args.video).stem) if args.labels else None   # the labels
        run, decoder = _model_and_decoder(args, p)
        pred = annotate.predict_clip(args.video, args.calib, run, p, decoder, on_start=lambda k: print(
            f"rugbot annotate: {args.video}: tracking {k} frames ...", file=sys.stderr, flush=True))
        if truth is not None and len(truth) != pred.n:
            raise annotate.AnnotateError(f"{args.labels}: covers {len(truth)} frames, the video has {pred.n}")
        annotate.write_video(args.video, out, pred, truth, progress=True)
        if args.filmstrip:
            annotate.write_png(annotate.filmstrip(args.video, pred, truth), args.filmstrip)
    except (RugbotError, ValueError, OSError) as e:
        print(f"rugbot annotate: {e}", file=sys.stderr)
        return 2
    agree = f"; agrees with the labels on {100 * (pred.raw == truth).mean():.1f}% of frames" if truth is not None else ""
    print(f"{args.video}: {pred.n} frames -> {out}{' and ' + args.filmstrip if args.filmstrip else ''} "
          f"(model {pred.model}{agree})")
    return 0


def _prelabel(args) -> int:
    from rugbot import annotate, params
    from rugbot.errors import RugbotError
    from rugbot.recordings.catalogue import videos_in

    try:
        p = params.load(args.params)
        videos_in(args.clips_dir, "prelabel")           # before the frame table and the model are read
        run, decoder = _model_and_decoder(args, p)
        done = annotate.prelabel(args.clips_dir, run, p, decoder, args.calib)
    except (RugbotError, ValueError, OSError) as e:
        print(f"rugbot prelabel: {e}", file=sys.stderr)
        return 2
    bad = [d for d in done if d["written"] is None]
    for d in bad:
        print(f"rugbot prelabel: skipped {d['clip']}: {d['note']}", file=sys.stderr)
    print(f"{args.clips_dir}: {len(done) - len(bad)} of {len(done)} clips pre-labelled by {annotate.run_label(run)}; "
          "open each in notebooks/label_boundaries.ipynb to correct and confirm")
    return 2 if bad and len(bad) == len(done) else 0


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

    an = sub.add_parser("annotate", help="draw a stored model's predictions on one overhead video (mp4)")
    an.add_argument("video")
    an.add_argument("--calib", required=True, help="warp calibration file of the setup")
    an.add_argument("--out", required=True, help="the annotated mp4 to write")
    an.add_argument("--labels", default=None, help="the clip's boundary file: also draw the true sub-action")
    an.add_argument("--model", default=None, help="a run label such as conv1d/mixed/full/seed0, or a run key "
                                                  "(default: the mixed model with the best validation macro-F1)")
    an.add_argument("--filmstrip", default=None, help="also write a PNG of 8 annotated frames and the timeline")
    an.add_argument("--params", default="paper", help="params file or profile whose runs and caches to read (default: paper)")
    an.set_defaults(func=_annotate)

    pl = sub.add_parser("prelabel", help="boundary files for a folder of clips from a stored model's FSM decoding")
    pl.add_argument("clips_dir")
    pl.add_argument("--model", default=None, help="as for annotate")
    pl.add_argument("--calib", default=None, help="calibration file (default: <clips_dir>/calibration.json)")
    pl.add_argument("--params", default="paper", help="params file or profile whose runs and caches to read (default: paper)")
    pl.set_defaults(func=_prelabel)

    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except KeyboardInterrupt:    # Ctrl-C: no traceback; outputs are written atomically, so none is left half-done
        print(f"rugbot {args.cmd}: interrupted; nothing was written", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

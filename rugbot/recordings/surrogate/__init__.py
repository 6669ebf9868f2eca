"""Surrogate demonstrator: overhead videos of a hand-held, instrumented crochet hook (paper §3.2).

The paper's 50 recorded clips are not public. This package renders stand-ins that go through
exactly the same path as recordings (video file -> :mod:`rugbot.tracking` -> features): an
overhead camera looks down at the warp frame (white thread pairs, red yarn, the woven pile of
previous rows); a person's right hand holds a hook with three ArUco-marked fins at 120 deg on
the shaft and a band of orange tape near the tip; the left hand holds the yarn. Nothing here is
the SO-101 robot; the person ties the same knot as the robot -- the choreography of
:mod:`rugbot.knot` -- with a person's timing, scatter and tremor.

One module per part:

* :mod:`.rig` -- the instrumented hook (fins, markers, tape) and where its tip lies in each marker;
* :mod:`.scene` -- the recording set-up: camera placement, board, frame, pile (MjSpec);
* :mod:`.motion` -- the person: timing, scatter, tremor, hesitations, redone loops, grip angles;
* :mod:`.annotator` -- boundary files as an annotator writes them;
* :mod:`.stage` -- the composed scene, its renderer and the per-frame placement of what moves;
* :mod:`.clip` -- one clip rendered to video + boundary file + truth sidecar; the calibration.

Every physical number carries the reason it has that value. None was tuned to move the
paper's result numbers; tracking coverage *emerges* from fin foreshortening, finger occlusion
and the left hand passing over the tape.
"""
from rugbot.recordings.surrogate.annotator import annotate
from rugbot.recordings.surrogate.clip import (SURROGATE_VERSION, calibration, render_clip, render_still,
                                              surrogate_key)
from rugbot.recordings.surrogate.motion import Demonstrator, Human, Move, Segment, min_jerk
from rugbot.recordings.surrogate.rig import Rig, marker_image, tip_in_marker
from rugbot.recordings.surrogate.scene import Scene, build_model
from rugbot.recordings.surrogate.stage import Stage

__all__ = ["SURROGATE_VERSION", "Demonstrator", "Human", "Move", "Rig", "Scene", "Segment", "Stage", "annotate",
           "build_model", "calibration", "marker_image", "min_jerk", "render_clip", "render_still",
           "surrogate_key", "tip_in_marker"]

"""Hook tracking for overhead clips (paper §3.2): ArUco fins -> orange-tape fallback -> gap filling."""
from rugbot.tracking.calibration import Calibration, CalibrationError, load_calibration, write_calibration
from rugbot.tracking.tracker import (SOURCES, TRACK_COLUMNS, Detection, HookTracker, TrackError, coverage,
                                     fill_gaps, read_frames, track_frames, track_video, video_info)

__all__ = ["Calibration", "CalibrationError", "load_calibration", "write_calibration", "SOURCES", "TRACK_COLUMNS",
           "Detection", "HookTracker", "TrackError", "coverage", "fill_gaps", "read_frames", "track_frames",
           "track_video", "video_info"]

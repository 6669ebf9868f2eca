"""The real domain: overhead clips -> tracked hook -> the 13-feature frame table (paper §3.2, §3.4).

Two sources go through exactly the same code:

* **recorded** -- ``recordings.clips_dir`` names a folder of videos (``.mp4``/``.avi``), one
  boundary file per video (``<stem>.labels.csv``, see :mod:`rugbot.recordings.labels`) and a
  calibration file (``recordings.calibration`` or ``<clips_dir>/calibration.json``);
* **surrogate** -- when no folder is given, :mod:`rugbot.recordings.surrogate` renders the clips
  (video, boundary file, calibration) into the cache first.

One module a job; this package's names are the ones notebooks and other modules use:

* :mod:`.catalogue` -- which clips there are and their split (:func:`split_of`, :class:`RecordingsError`);
* :mod:`.tracked` -- each clip rendered, tracked and checked, cached (:func:`clips`, :func:`truth_error`);
* :mod:`.features` -- the features of one track (:func:`features_from_track`, :func:`features_with_orientation`);
* :mod:`.frame_table` -- the cached real-domain frame table (:func:`dataset`);
* :mod:`.people` -- who performed each clip, and a second demonstrator's clips
  (:func:`demonstrators`, :func:`second_demonstrator`);
* :mod:`.annotators` -- a second annotator's labels (:func:`second_annotations`);
* :mod:`.labels` -- boundary files; :mod:`.figures` -- notebook 02's tables and figures.
"""
from rugbot.recordings.annotators import second_annotations
from rugbot.recordings.catalogue import RecordingsError, split_of
from rugbot.recordings.people import FIRST, demonstrators, second_demonstrator
from rugbot.recordings.features import features_from_track, features_with_orientation
from rugbot.recordings.frame_table import dataset
from rugbot.recordings.tracked import clips, truth_error

__all__ = ["FIRST", "RecordingsError", "clips", "dataset", "demonstrators", "features_from_track",
           "features_with_orientation", "second_annotations", "second_demonstrator", "split_of", "truth_error"]

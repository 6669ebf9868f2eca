"""Vision baselines (paper §2.5, Table 2 Group C): frozen SigLIP probes, SigLIP + kinematics
fusion, SmolVLM zero-shot, and an offline HOG appearance baseline.

Weights are local (params ``vision.siglip_dir``, ``vision.smolvlm_dir``); nothing is downloaded.
Entry points for notebook 04::

    vis = rugbot.vision.run(params, frame_table, clips)   # VisionResults: .table, .notes, .answers
    rugbot.vision.table2_rows(params, frame_table, clips)  # just the rows
    rugbot.vision.smolvlm_answers(params, frame_table, clips)
"""
from rugbot.vision.table import COLUMNS, VisionResults, answer_table, run, smolvlm_answers, table2_rows  # noqa: F401
from rugbot.vision.weights import WeightsError, WeightsMissing  # noqa: F401

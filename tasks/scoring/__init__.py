"""Scoring: BOP19 pose errors and AR, the WALDO paper's UAR per visibility decile, and (in
``tasks.scoring.detection``) COCO AP / AR with mAPD / mARD for detections.

Pose API (see ``tasks.scoring.recall`` for every counting rule):

* ``score_poses(images, estimates, models, renderer, preset)`` on in-memory ``ScoringImage`` /
  ``ScoredPose`` data, ``score_dataset(BopDataset, estimates, preset)`` on a dataset.
* ``pose_correctness(...)``: one estimate's share of AR (the gym reward).
* ``read_results_csv`` / ``write_results_csv`` / ``write_scores_json`` for BOP files.
"""

from tasks.scoring.pose_errors import mspd, mssd, symmetries_digest, symmetry_transformations, vsd
from tasks.scoring.recall import (
    PRESETS,
    DecileScore,
    InstanceScore,
    PoseCorrectness,
    PoseScores,
    ScoredPose,
    ScoringImage,
    ScoringModel,
    pose_correctness,
    score_dataset,
    score_image,
    score_poses,
    summarize,
    visibility_decile,
)
from tasks.scoring.results_io import read_results_csv, write_results_csv, write_scores_json

__all__ = [
    "PRESETS",
    "DecileScore",
    "InstanceScore",
    "PoseCorrectness",
    "PoseScores",
    "ScoredPose",
    "ScoringImage",
    "ScoringModel",
    "mspd",
    "mssd",
    "pose_correctness",
    "read_results_csv",
    "score_dataset",
    "score_image",
    "score_poses",
    "summarize",
    "symmetries_digest",
    "symmetry_transformations",
    "visibility_decile",
    "vsd",
    "write_results_csv",
    "write_scores_json",
]

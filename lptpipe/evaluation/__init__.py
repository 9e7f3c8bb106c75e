"""Panoptic segmentation and tracking metrics, as the official devkit computes them.

evaluate(reader, split, predictions, task=..., min_inst_points=15) scores a split like
nuscenes-devkit 1.2.0's NuScenesPanopticEval and returns the content of its <task>-result.json;
predictions is any callable lidar_token -> labels (SubmissionFolder reads a results folder).
The metric classes (SemanticIoU, PanopticQuality, PanopticTrackingQuality, LSTQ, TrackingQuality)
take FrameSegments, which segment_frame counts once per keyframe.
"""

from lptpipe.evaluation.evaluate import PanopticEvaluator, evaluate, split_scenes
from lptpipe.evaluation.frame import FrameSegments, segment_frame
from lptpipe.evaluation.lstq import LSTQ
from lptpipe.evaluation.panoptic_quality import PanopticQuality
from lptpipe.evaluation.panoptic_tracking import PanopticTrackingQuality
from lptpipe.evaluation.semantic import SemanticIoU
from lptpipe.evaluation.sources import PredictionError, PredictionSource, SubmissionFolder, check_prediction
from lptpipe.evaluation.table import render_table
from lptpipe.evaluation.tracking_quality import TrackingQuality, pat

__all__ = [
    "LSTQ",
    "FrameSegments",
    "PanopticEvaluator",
    "PanopticQuality",
    "PanopticTrackingQuality",
    "PredictionError",
    "PredictionSource",
    "SemanticIoU",
    "SubmissionFolder",
    "TrackingQuality",
    "check_prediction",
    "evaluate",
    "pat",
    "render_table",
    "segment_frame",
    "split_scenes",
]

"""Semantic IoU and mIoU over the challenge classes (the devkit's getSemIoU)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lptpipe.evaluation.frame import FrameSegments
from lptpipe.taxonomy import IGNORE_CLASS, NUM_CHALLENGE_CLASSES

EPS = 1e-15


@dataclass(frozen=True)
class SemanticResult:
    miou: float             # plain mean over classes 1..16, absent classes count as 0
    iou: np.ndarray         # (17,) per class; index 0 (ignore) is always 0


class SemanticIoU:
    """Point-level confusion matrix, accumulated over all frames.

    A point predicted as void (class 0) on a scored class is a false negative of that class.
    Points whose ground truth is ignored never reach the matrix (they are dropped by
    segment_frame), which is what the devkit's zeroing of the ignore column amounts to.
    """

    def __init__(self) -> None:
        self.confusion = np.zeros((NUM_CHALLENGE_CLASSES, NUM_CHALLENGE_CLASSES), dtype=np.int64)

    def add(self, frame: FrameSegments) -> None:
        self.confusion += frame.confusion

    def compute(self) -> SemanticResult:
        conf = self.confusion.astype(np.float64)
        conf[:, IGNORE_CLASS] = 0
        tp = conf.diagonal()
        fp = conf.sum(axis=1) - tp
        fn = conf.sum(axis=0) - tp
        union = np.maximum(tp + fp + fn, EPS)
        iou = tp / union
        scored = np.arange(1, NUM_CHALLENGE_CLASSES)
        return SemanticResult(miou=float((tp[scored] / union[scored]).mean()), iou=iou)

"""PQ, SQ, RQ per class and their 16-class means (the devkit's addBatchPanoptic / getPQ)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lptpipe.evaluation.frame import FrameSegments, Matches
from lptpipe.taxonomy import NUM_CHALLENGE_CLASSES

EPS = 1e-15


@dataclass(frozen=True)
class PanopticQualityResult:
    pq: float
    sq: float
    rq: float
    pq_per_class: np.ndarray  # (17,)
    sq_per_class: np.ndarray
    rq_per_class: np.ndarray


def add_iou_sums(sums: np.ndarray, matches: Matches) -> None:
    """Add each class's matched IoUs to `sums`, summed the way the devkit sums them.

    The devkit adds np.sum(ious of the class's matches in this frame) per frame and class, in the
    IoU's own float type. In float32 that rounding is visible at 1e-8, so the per-class sum is
    taken with the same np.sum over the same values in the same order.
    """
    start = matches.class_start
    count = start[1:] - start[:-1]
    single = np.flatnonzero(count == 1)  # a sum of one value is that value
    sums[single] += matches.iou[start[single]]
    for c in np.flatnonzero(count > 1):
        sums[c] += np.add.reduce(matches.iou[start[c]:start[c + 1]])  # what np.sum runs


class PanopticQuality:
    """TP / FP / FN and summed IoU per class, over all frames.

    Per frame and class, a same-class (prediction, ground truth) segment pair with IoU > 0.5 is a
    true positive. Unmatched segments count as FN / FP only if they have at least `min_points`
    points. iou_dtype is float64 in the devkit's segmentation evaluator and float32 in its tracking
    evaluator (whose PQ feeds PAT); the two differ around the 8th digit.
    """

    def __init__(self, min_points: int, iou_dtype: type[np.floating] = np.float64) -> None:
        self.min_points = min_points
        self.iou_dtype = iou_dtype
        n = NUM_CHALLENGE_CLASSES
        self.tp = np.zeros(n, dtype=np.int64)
        self.fp = np.zeros(n, dtype=np.int64)
        self.fn = np.zeros(n, dtype=np.int64)
        self.iou_sum = np.zeros(n, dtype=np.float64)

    def add(self, frame: FrameSegments) -> None:
        n = NUM_CHALLENGE_CLASSES
        matches = frame.matches(self.iou_dtype)
        self.tp += np.diff(matches.class_start)
        add_iou_sums(self.iou_sum, matches)

        gt_matched = np.zeros(frame.gt_label.shape[0], dtype=bool)
        gt_matched[frame.pair_gt[matches.pair]] = True
        missed = ~gt_matched & (frame.gt_area >= self.min_points)
        self.fn += np.bincount(frame.gt_class[missed], minlength=n)

        pred_matched = np.zeros(frame.pred_label.shape[0], dtype=bool)
        pred_matched[frame.pair_pred[matches.pair]] = True
        # Void predictions (class 0) are no segment of any scored class: never a false positive.
        spurious = ~pred_matched & (frame.pred_area >= self.min_points) & (frame.pred_class > 0)
        self.fp += np.bincount(frame.pred_class[spurious], minlength=n)

    def compute(self) -> PanopticQualityResult:
        tp = self.tp.astype(np.float64)
        sq = self.iou_sum / np.maximum(tp, EPS)
        rq = tp / np.maximum(tp + 0.5 * self.fp.astype(np.float64) + 0.5 * self.fn.astype(np.float64), EPS)
        pq = sq * rq
        scored = slice(1, NUM_CHALLENGE_CLASSES)
        return PanopticQualityResult(
            pq=float(pq[scored].mean()), sq=float(sq[scored].mean()), rq=float(rq[scored].mean()),
            pq_per_class=pq, sq_per_class=sq, rq_per_class=rq,
        )

"""Predicted tracks against ground-truth instances in one frame: the IoU matches, and which instance each
predicted track mostly covers.

Counted as the challenge's evaluator counts: over the points whose ground truth is not void, a predicted and a
ground-truth instance match where they share more than half of their union (IoU > 0.5, so each has at most one
match); instances of fewer than MIN_POINTS points are neither missed nor false positives (the devkit's
min_inst_points).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lptpipe.label_space import LabelSpace
from lptpipe.render.labels import label_classes, track_mask

MATCH_IOU = 0.5
MIN_POINTS = 15
_KEY = 1 << 16  # labels are uint16: (pred, gt) pairs packed into one int64


@dataclass(frozen=True)
class InstanceMatches:
    """The instances of one frame and their matches; labels are class * 1000 + instance."""

    pred: np.ndarray  # (P,) int64 predicted track labels, ascending
    pred_area: np.ndarray  # (P,) int64 points (ground-truth void left out)
    gt: np.ndarray  # (G,) int64 ground-truth instance labels, ascending
    gt_area: np.ndarray  # (G,)
    matched_pred: np.ndarray  # (M,) int64 labels of the matched pairs, by ground truth ascending
    matched_gt: np.ndarray  # (M,)
    iou: np.ndarray  # (M,) float64

    @property
    def counted(self) -> np.ndarray:
        """(M,) bool: the matches whose ground-truth instance has MIN_POINTS or more, those the evaluator scores."""
        return self.gt_area[np.searchsorted(self.gt, self.matched_gt)] >= MIN_POINTS

    @property
    def missed(self) -> np.ndarray:
        """Ground-truth instances of MIN_POINTS or more that no prediction matches."""
        return self.gt[(self.gt_area >= MIN_POINTS) & ~np.isin(self.gt, self.matched_gt)]

    @property
    def false_positives(self) -> np.ndarray:
        """Predicted tracks of MIN_POINTS or more points that match no ground truth."""
        return self.pred[(self.pred_area >= MIN_POINTS) & ~np.isin(self.pred, self.matched_pred)]


def _counts(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    unique, counts = np.unique(values, return_counts=True)
    return unique.astype(np.int64), counts.astype(np.int64)


def match_instances(pred: np.ndarray, gt: np.ndarray, label_space: LabelSpace | None = None) -> InstanceMatches:
    """The IoU > 0.5 matches between the predicted tracks and the ground-truth instances of one frame.

    pred, gt: (N,) labels of the same points, class * 1000 + instance in the label space (None: nuScenes'
    challenge classes)."""
    pred = np.asarray(pred).astype(np.int64)
    gt = np.asarray(gt).astype(np.int64)
    scored = label_classes(gt) != 0
    in_pred = track_mask(pred, label_space) & scored
    in_gt = track_mask(gt, label_space)
    pred_ids, pred_area = _counts(pred[in_pred])
    gt_ids, gt_area = _counts(gt[in_gt])
    both = in_pred & in_gt
    pairs, inter = _counts(pred[both] * _KEY + gt[both])
    pair_pred, pair_gt = pairs // _KEY, pairs % _KEY
    union = pred_area[np.searchsorted(pred_ids, pair_pred)] + gt_area[np.searchsorted(gt_ids, pair_gt)] - inter
    iou = inter / np.maximum(union, 1)
    hit = iou > MATCH_IOU
    order = np.argsort(pair_gt[hit], kind="stable")
    return InstanceMatches(
        pred=pred_ids, pred_area=pred_area, gt=gt_ids, gt_area=gt_area,
        matched_pred=pair_pred[hit][order], matched_gt=pair_gt[hit][order], iou=iou[hit][order],
    )


def covered_instances(pred: np.ndarray, gt: np.ndarray, label_space: LabelSpace | None = None) -> dict[int, int]:
    """For each predicted track, the ground-truth instance most of its points belong to, or 0 where most of them
    belong to none (stuff or a thing without an instance); ground-truth void is left out."""
    pred = np.asarray(pred).astype(np.int64)
    gt = np.asarray(gt).astype(np.int64)
    keep = track_mask(pred, label_space) & (label_classes(gt) != 0)
    target = np.where(track_mask(gt, label_space), gt, 0)[keep]
    pairs, counts = _counts(pred[keep] * _KEY + target)
    pair_pred, pair_gt = pairs // _KEY, pairs % _KEY
    # Largest count last within each prediction (ties to the lower label), then the last row of each prediction.
    order = np.lexsort((-pair_gt, counts, pair_pred))
    pair_pred, pair_gt = pair_pred[order], pair_gt[order]
    last = np.r_[pair_pred[1:] != pair_pred[:-1], True]
    return dict(zip(pair_pred[last].tolist(), pair_gt[last].tolist(), strict=True))

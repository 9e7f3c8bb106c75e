"""One keyframe reduced to segments: the statistics every metric of the evaluator is built from.

The devkit recounts points per class and per metric (np.unique over every class mask, several
times per frame). Every number it needs can instead be read off three small tables that are
counted once per frame:

- the predicted segments: each distinct predicted label (challenge class * 1000 + id) and its area;
- the ground-truth segments: each distinct ground-truth label (general class * 1000 + id), its
  challenge class and its area;
- the pairs: each (predicted segment, ground-truth segment) that share points, and how many.

A segment is a whole label value. Because the class is part of the label, "the instances of class
c" (what the devkit masks per class) are exactly the segments whose label has class c, and the
class-agnostic instances of LSTQ and TQ are the same predicted segments. Stuff is one segment per
class and frame, like in the devkit.

As in the devkit, points whose ground-truth challenge class is 0 (ignore) are removed from the
ground truth and the prediction before anything is counted. Labels stay as stored here; the devkit
adds 1 to every instance label, so its label 1 is our raw label 0 (void).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from lptpipe.taxonomy import LABEL_DIVISOR, NUM_CHALLENGE_CLASSES, STUFF_CLASSES

# Class ids below this are things (the devkit's min_stuff_cls_id).
MIN_STUFF_CLASS = STUFF_CLASSES[0]
# Strict, as in the devkit: a pair is a match when its IoU is greater than this.
MATCH_IOU = 0.5
# Pair counting uses a dense (gt x pred) count array while it stays this small (or a few times
# the number of points); beyond it, a sort (np.unique) is cheaper.
_DENSE_PAIR_LIMIT = 1 << 20


@dataclass(frozen=True)
class Matches:
    """The same-class pairs whose IoU, computed in one float type, is > 0.5, grouped by class.

    Within a class they are in ground-truth label order, the order the devkit sums their IoUs in.
    """

    pair: np.ndarray        # (T,) indices into the frame's pair table
    iou: np.ndarray         # (T,) IoU in the float type asked for
    cls: np.ndarray         # (T,) int64 challenge class, non-decreasing
    class_start: np.ndarray  # (NUM_CHALLENGE_CLASSES + 1,) class c spans [class_start[c], class_start[c + 1])


@dataclass(frozen=True, eq=False)
class FrameSegments:
    """The segment and pair tables of one keyframe, counted over the points the devkit keeps."""

    pred_label: np.ndarray   # (P,) int64, ascending: submission labels (class * 1000 + id)
    pred_area: np.ndarray    # (P,) int64 points
    gt_label: np.ndarray     # (G,) int64, ascending: ground-truth labels (general class * 1000 + id)
    gt_class: np.ndarray     # (G,) int64 challenge class, 1..16
    gt_area: np.ndarray      # (G,) int64 points
    pair_gt: np.ndarray      # (K,) int64 index into the gt arrays, ascending
    pair_pred: np.ndarray    # (K,) int64 index into the pred arrays, ascending within one gt
    pair_inter: np.ndarray   # (K,) int64 points in both

    @cached_property
    def pred_class(self) -> np.ndarray:
        return self.pred_label // LABEL_DIVISOR

    @cached_property
    def pair_union(self) -> np.ndarray:
        return self.gt_area[self.pair_gt] + self.pred_area[self.pair_pred] - self.pair_inter

    @cached_property
    def pair_iou32(self) -> np.ndarray:
        """IoU of every pair in float32, the precision of the devkit's tracking evaluator."""
        return self.pair_inter.astype(np.float32) / self.pair_union.astype(np.float32)

    @cached_property
    def same_class_pairs(self) -> np.ndarray:
        return np.flatnonzero(self.pred_class[self.pair_pred] == self.gt_class[self.pair_gt])

    @cached_property
    def confusion(self) -> np.ndarray:
        """(17, 17) int64 point counts, rows = predicted class, columns = ground-truth class."""
        n = NUM_CHALLENGE_CLASSES
        cell = self.pred_class[self.pair_pred] * n + self.gt_class[self.pair_gt]
        counts = np.bincount(cell, weights=self.pair_inter, minlength=n * n)
        return counts.astype(np.int64).reshape(n, n)

    def matches(self, dtype: type[np.floating]) -> Matches:
        """True positives of PQ: same-class pairs with IoU > 0.5, the IoU computed in `dtype`.

        The segmentation evaluator of the devkit divides in float64, the tracking one in float32.
        """
        cache = self.__dict__.setdefault("_matches", {})
        key = np.dtype(dtype).name
        if key not in cache:
            cache[key] = self._match(dtype)
        return cache[key]

    def _match(self, dtype: type[np.floating]) -> Matches:
        idx = self.same_class_pairs
        if dtype == np.float32:
            iou = self.pair_iou32[idx]
        else:
            iou = self.pair_inter[idx].astype(dtype) / self.pair_union[idx].astype(dtype)
        hit = iou > MATCH_IOU
        pair, iou = idx[hit], iou[hit]
        cls = self.gt_class[self.pair_gt[pair]]
        # Pairs are in gt-label order; a stable sort by class keeps that order inside each class.
        order = np.argsort(cls, kind="stable")
        pair, iou, cls = pair[order], iou[order], cls[order]
        class_start = np.searchsorted(cls, np.arange(NUM_CHALLENGE_CLASSES + 1), side="left")
        return Matches(pair=pair, iou=iou, cls=cls, class_start=class_start)


class _Scratch:
    """Per-point work arrays and label lookup tables, reused from frame to frame.

    A fresh array of a keyframe's size (a few hundred kB) costs page faults at every frame, which
    take longer than the counting itself. One scratch per thread (segment_frame picks it).
    """

    LABELS = 1 << 16  # ground-truth and submission labels are uint16 values

    def __init__(self) -> None:
        self.points = np.empty((3, 0), dtype=np.intp)
        self.index_of = np.zeros((2, self.LABELS), dtype=np.intp)

    def rows(self, n: int) -> np.ndarray:
        if self.points.shape[1] < n:
            self.points = np.empty((3, max(n, 2 * self.points.shape[1])), dtype=np.intp)
        return self.points[:, :n]


_local = threading.local()


def _scratch() -> _Scratch:
    scratch = getattr(_local, "scratch", None)
    if scratch is None:
        scratch = _local.scratch = _Scratch()
    return scratch


def _dense_index(labels: np.ndarray, work: np.ndarray, index_of: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distinct labels (ascending) and their point counts; work receives each point's index into them."""
    np.copyto(work, labels)  # as intp: bincount and take cast other types themselves, several times slower
    counts = np.bincount(work)
    present = np.flatnonzero(counts)
    index_of[present] = np.arange(present.shape[0])
    np.take(index_of, work, out=work)
    return present.astype(np.int64), counts[present].astype(np.int64)


def _keep(mask: np.ndarray) -> np.ndarray:
    """New index of each kept entry (kept entries keep their order)."""
    return np.cumsum(mask) - 1


def segment_frame(pred_label: np.ndarray, gt_label: np.ndarray, general_to_challenge: np.ndarray) -> FrameSegments:
    """Count the segments and pairs of one keyframe.

    pred_label: (N,) integer submission labels (challenge class * 1000 + id), already checked to
    lie in 0..16999. gt_label: (N,) the ground-truth file's labels (general class * 1000 + id, below
    32000). general_to_challenge: (32,) challenge id of each general class.

    All points are paired first; the pairs of ignored ground truth are dropped afterwards, and the
    predicted areas are summed from the remaining pairs, so no per-point mask is ever applied.
    """
    empty = np.zeros(0, dtype=np.int64)
    n = gt_label.shape[0]
    if n == 0:
        return FrameSegments(empty, empty, empty, empty, empty, empty, empty, empty)
    scratch = _scratch()
    gt_index, pred_index, key = scratch.rows(n)
    gt_labels, gt_area = _dense_index(gt_label, gt_index, scratch.index_of[0])
    pred_labels, _ = _dense_index(pred_label, pred_index, scratch.index_of[1])
    n_pred = pred_labels.shape[0]
    np.multiply(gt_index, n_pred, out=key)
    np.add(key, pred_index, out=key)
    cells = gt_labels.shape[0] * n_pred
    if cells <= max(_DENSE_PAIR_LIMIT, 4 * n):
        counts = np.bincount(key, minlength=cells)
        pair_key = np.flatnonzero(counts)
        pair_inter = counts[pair_key].astype(np.int64)
    else:
        pair_key, pair_inter = np.unique(key, return_counts=True)
        pair_inter = pair_inter.astype(np.int64)
    pair_gt, pair_pred = pair_key // n_pred, pair_key % n_pred

    gt_class = general_to_challenge[gt_labels // LABEL_DIVISOR].astype(np.int64)
    scored = gt_class != 0
    if not scored.any():
        return FrameSegments(empty, empty, empty, empty, empty, empty, empty, empty)
    kept = scored[pair_gt]
    pair_gt, pair_pred, pair_inter = _keep(scored)[pair_gt[kept]], pair_pred[kept], pair_inter[kept]
    pred_area = np.bincount(pair_pred, weights=pair_inter, minlength=n_pred).astype(np.int64)
    seen = pred_area > 0  # predictions that lie only on ignored points are no segment
    return FrameSegments(
        pred_label=pred_labels[seen],
        pred_area=pred_area[seen],
        gt_label=gt_labels[scored],
        gt_class=gt_class[scored],
        gt_area=gt_area[scored],
        pair_gt=pair_gt,
        pair_pred=_keep(seen)[pair_pred],
        pair_inter=pair_inter,
    )

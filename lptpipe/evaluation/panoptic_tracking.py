"""PTQ and soft PTQ with ID switches, and MOTSA / sMOTSA / MOTSP (the devkit's add_batch_panoptic,
get_ptq, get_motsa in PanopticTrackingEval)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lptpipe.evaluation.frame import MIN_STUFF_CLASS, FrameSegments
from lptpipe.evaluation.panoptic_quality import EPS, PanopticQuality
from lptpipe.taxonomy import NUM_CHALLENGE_CLASSES


@dataclass(frozen=True)
class PanopticTrackingResult:
    ptq: float                # mean over classes with ground truth (TP + FN > 0.5)
    sptq: float
    ptq_per_class: np.ndarray  # (17,)
    sptq_per_class: np.ndarray
    motsa: float              # means over thing classes with ground truth
    smotsa: float
    motsp: float


class PanopticTrackingQuality:
    """The tracking evaluator's PQ counters (IoU in float32) plus ID switches of thing classes.

    An ID switch is counted between consecutive keyframes of one scene only: a ground-truth
    instance matched (IoU > 0.5) in both frames, by different predicted labels. The soft variant
    adds the current frame's IoU instead of 1. A ground truth missed in the previous frame breaks
    the chain: nothing is counted across the gap.
    """

    def __init__(self, min_points: int) -> None:
        self.quality = PanopticQuality(min_points, iou_dtype=np.float32)
        self.ids = np.zeros(NUM_CHALLENGE_CLASSES, dtype=np.int64)
        self.soft_ids = np.zeros(NUM_CHALLENGE_CLASSES, dtype=np.float64)
        self._scene: str | None = None
        self._previous: tuple[np.ndarray, np.ndarray] | None = None  # matched (gt label, pred label) of things

    def add(self, scene: str, frame: FrameSegments) -> None:
        self.quality.add(frame)
        matches = frame.matches(np.float32)
        things = slice(0, matches.class_start[MIN_STUFF_CLASS])
        gt = frame.gt_label[frame.pair_gt[matches.pair[things]]]
        pred = frame.pred_label[frame.pair_pred[matches.pair[things]]]
        if scene == self._scene and self._previous is not None:
            self._count_switches(*self._previous, gt, pred, matches.iou[things], matches.cls[things])
        self._scene = scene
        self._previous = (gt, pred)

    def _count_switches(self, prev_gt: np.ndarray, prev_pred: np.ndarray, gt: np.ndarray, pred: np.ndarray,
                        iou: np.ndarray, cls: np.ndarray) -> None:
        _, i_prev, i_cur = np.intersect1d(prev_gt, gt, assume_unique=True, return_indices=True)
        switched = i_cur[prev_pred[i_prev] != pred[i_cur]]  # in gt label order
        if switched.shape[0] == 0:
            return
        switched_cls = cls[switched]
        self.ids += np.bincount(switched_cls, minlength=NUM_CHALLENGE_CLASSES)
        # The devkit adds the float32 IoUs one by one in gt label order, in float32.
        order = np.argsort(switched_cls, kind="stable")
        switched, switched_cls = switched[order], switched_cls[order]
        bounds = np.flatnonzero(np.diff(switched_cls)) + 1
        for group in np.split(np.arange(switched.shape[0]), bounds):
            self.soft_ids[switched_cls[group[0]]] += np.add.accumulate(iou[switched[group]])[-1]

    def compute(self) -> PanopticTrackingResult:
        q = self.quality
        iou = q.iou_sum
        tp, fp, fn = q.tp.astype(np.float64), q.fp.astype(np.float64), q.fn.astype(np.float64)
        ids, soft_ids = self.ids.astype(np.float64), self.soft_ids
        tp_eps = np.maximum(tp, EPS)
        rq_denominator = np.maximum(tp + 0.5 * fp + 0.5 * fn, EPS)
        ptq = ((iou - ids) / tp_eps) * (tp / rq_denominator)
        sptq = ((iou - soft_ids) / tp_eps) * (tp / rq_denominator)
        has_gt = tp + fn > 0.5
        has_gt[0] = False
        things = slice(1, MIN_STUFF_CLASS)
        t = has_gt[things]
        with np.errstate(divide="ignore", invalid="ignore"):
            motsa = (tp - fp - ids)[things][t] / (tp_eps + fn)[things][t]
            smotsa = (iou - fp - ids)[things][t] / (tp_eps + fn)[things][t]
            motsp = iou[things][t] / tp_eps[things][t]
        return PanopticTrackingResult(
            ptq=_mean(ptq[has_gt]), sptq=_mean(sptq[has_gt]), ptq_per_class=ptq, sptq_per_class=sptq,
            motsa=_mean(motsa), smotsa=_mean(smotsa), motsp=_mean(motsp),
        )


def _mean(values: np.ndarray) -> float:
    """np.mean, with the devkit's NaN (and without its RuntimeWarning) when there is nothing to average."""
    return float(values.mean()) if values.shape[0] else float("nan")

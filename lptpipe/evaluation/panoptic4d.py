"""SemanticKITTI 4D panoptic segmentation: LSTQ = sqrt(S_assoc * S_cls), as the benchmark's evaluator
(4D-PLS utils/eval_np.py, Panoptic4DEval, called by utils/evaluate_4dpanoptic.py) computes it.

Inputs are learning class ids 0..19 (0: ignored) and per-point instance ids, frame by frame, keyed by sequence.
Points whose ground-truth class is 0 are removed first, from everything. What is computed:

- S_cls: mean IoU over the learning classes 1..19 that have ground truth or prediction (TP + FP + FN > 0), from one
  confusion matrix over all frames. A prediction of class 0 on a valid point is a false negative of its gt class
  only. (The benchmark also makes class 0 a "present" class then, dividing by one class more: its README warns
  about this, 4D-PLS issue #17; we do not.) A class with no gt and no prediction has IoU 0 and is not averaged.
- Ground-truth tubes: per sequence, the (thing class, instance id) pairs, instance id 0 being no instance; the class
  keeps ids unique across classes, as the benchmark's per-class tables do. Stuff classes carry instance 0 in
  SemanticKITTI, so leaving them out changes nothing there.
- The size filter is per frame, as in the benchmark: a tube's points in a frame count (towards |g| and TPA) only
  where it has more than min_points points in that frame (strictly more; 50 by default, the benchmark's
  --min_inst_points). A tube that never passes in any frame of its sequence is dropped (tubes_dropped).
- Predicted tubes: per sequence, the predicted instance ids, whatever class is predicted (the association is
  class-agnostic on the prediction side, so a track whose class flips is still one tube); id 0 is no instance.
  |p| counts every valid point of p in the sequence, also those on gt points the size filter removed: the benchmark
  keeps them too (only an unmerged fix, 4D-PLS pull request #18, removes them). One deviation: the benchmark leaves
  points predicted as class 0 out of |p| but not out of TPA, which can give an IoU above 1; here they count in both.
- S_assoc = (1 / #tubes) * sum_g (1 / |g|) * sum_p TPA(p, g) * TPA / (|g| + |p| - TPA), tubes of all sequences.
  Per thing class the same mean over its own tubes; 0 for a class without tubes, as the benchmark's eps gives.

All tallies are integer sums, and the floating-point sums run over sorted keys, so the result does not depend on the
order of the frames, nor on how sequences interleave.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from lptpipe.data.kitti import NUM_LEARNING_CLASSES, LabelMap, load_label_map

EPS = 1e-15  # the benchmark's: 0 / 0 where a class has no tubes or no points gives 0
MAX_INSTANCE_ID = (1 << 32) - 1
# A gt tube's key: its class above the 32 bits an instance id may take, so that ids are unique across classes.
_CLASS_SHIFT = 32
# Unmerged frame tallies kept per table before they are folded into the totals: bounds memory over long sequences.
_MERGE_EVERY = 64


@dataclass(frozen=True)
class Panoptic4DResult:
    lstq: float
    s_assoc: float            # NaN where no gt tube was kept
    s_cls: float              # NaN where no valid point was seen
    iou: tuple[float, ...]    # learning classes 1..19
    thing_classes: tuple[int, ...]
    assoc: tuple[float, ...]  # per thing class, aligned with thing_classes
    tubes_kept: int
    tubes_dropped: int
    present: tuple[bool, ...] = ()  # learning classes 1..19: with ground truth or prediction (averaged in S_cls)
    tubes: tuple[int, ...] = ()     # per thing class, aligned with thing_classes: its tubes kept


def _sum_by_key(columns: tuple[np.ndarray, ...], weights: np.ndarray) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
    """The distinct rows of `columns` (int64 arrays of one length), ascending, and the sum of `weights` per row."""
    if weights.shape[0] == 0:
        return tuple(np.zeros(0, dtype=np.int64) for _ in columns), np.zeros(0, dtype=np.int64)
    order = np.lexsort(columns[::-1])  # lexsort's last key is the primary one
    sorted_columns = tuple(c[order] for c in columns)
    starts = np.ones(weights.shape[0], dtype=bool)
    starts[1:] = np.logical_or.reduce([c[1:] != c[:-1] for c in sorted_columns])
    first = np.flatnonzero(starts)
    return tuple(c[first] for c in sorted_columns), np.add.reduceat(weights[order], first)


@dataclass
class _Tally:
    """Integer sums keyed by rows of int64 columns; frames are folded in a few dozen at a time."""

    width: int
    keys: list[tuple[np.ndarray, ...]] = field(default_factory=list)
    counts: list[np.ndarray] = field(default_factory=list)

    def add(self, keys: tuple[np.ndarray, ...], counts: np.ndarray) -> None:
        self.keys.append(tuple(k.astype(np.int64, copy=False) for k in keys))
        self.counts.append(counts.astype(np.int64, copy=False))
        if len(self.counts) > _MERGE_EVERY:
            self._merge()

    def _merge(self) -> None:
        columns = tuple(np.concatenate([k[i] for k in self.keys]) for i in range(self.width))
        merged_keys, merged_counts = _sum_by_key(columns, np.concatenate(self.counts))
        self.keys, self.counts = [merged_keys], [merged_counts]

    def totals(self) -> tuple[tuple[np.ndarray, ...], np.ndarray]:
        if not self.counts:
            return tuple(np.zeros(0, dtype=np.int64) for _ in range(self.width)), np.zeros(0, dtype=np.int64)
        self._merge()
        return self.keys[0], self.counts[0]


@dataclass
class _SequenceTubes:
    gt: _Tally = field(default_factory=lambda: _Tally(1))       # gt key -> points in frames where it is big enough
    seen: _Tally = field(default_factory=lambda: _Tally(1))     # gt key -> all its points (to count dropped tubes)
    pred: _Tally = field(default_factory=lambda: _Tally(1))     # pred id -> its valid points
    pairs: _Tally = field(default_factory=lambda: _Tally(2))    # (gt key, pred id) -> TPA


def _id_array(values: np.ndarray, largest: int, what: str) -> np.ndarray:
    a = np.asarray(values)
    if a.ndim != 1:
        raise ValueError(f"{what} must be one value per point (1-D), got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{what} must be integers, got dtype {a.dtype}")
    # Only a dtype that can hold values outside the range needs the O(N) look.
    if a.size and (np.iinfo(a.dtype).min < 0 or np.iinfo(a.dtype).max > largest):
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or hi > largest:
            raise ValueError(f"{what} must be 0..{largest}, got values from {lo} to {hi}")
    return a.astype(np.int64, copy=False)


def _association(tubes: _SequenceTubes) -> tuple[np.ndarray, np.ndarray, int]:
    """One sequence: per learning class, the sum of its tubes' S_assoc(t) and its number of tubes; and how many gt
    tubes the size filter dropped."""
    (gt_key,), gt_size = tubes.gt.totals()
    (seen_key,), _ = tubes.seen.totals()
    (pred_id,), pred_size = tubes.pred.totals()
    (pair_gt, pair_pred), tpa = tubes.pairs.totals()
    gt_class = gt_key >> _CLASS_SHIFT
    per_class = np.zeros(NUM_LEARNING_CLASSES)
    n_tubes = np.bincount(gt_class, minlength=NUM_LEARNING_CLASSES)
    dropped = int(seen_key.shape[0] - gt_key.shape[0])
    if tpa.shape[0] == 0:
        return per_class, n_tubes, dropped
    # A pair is made of a kept gt point and a valid point's nonzero pred id, both of which the size tallies counted:
    # each lookup finds its key.
    g = np.searchsorted(gt_key, pair_gt)
    p = np.searchsorted(pred_id, pair_pred)
    tpa = tpa.astype(np.float64)
    iou = tpa / (gt_size[g] + pred_size[p] - tpa)
    per_gt = np.bincount(g, weights=tpa * iou, minlength=gt_key.shape[0]) / gt_size
    per_class += np.bincount(gt_class, weights=per_gt, minlength=NUM_LEARNING_CLASSES)
    return per_class, n_tubes, dropped


def _semantic(confusion: np.ndarray) -> tuple[np.ndarray, float]:
    """IoU per learning class 0..19 (0 for class 0 and for absent classes) and their mean over the present classes
    1..19, from confusion[gt, pred] over valid points."""
    conf = confusion.astype(np.float64)
    tp = conf.diagonal()
    fn = conf.sum(axis=1) - tp
    fp = conf.sum(axis=0) - tp
    union = tp + fp + fn
    iou = tp / np.maximum(union, EPS)
    scored = union[1:] > 0
    mean = float(iou[1:][scored].sum() / np.count_nonzero(scored)) if scored.any() else math.nan
    return iou, mean


class Panoptic4D:
    """LSTQ of the SemanticKITTI 4D panoptic benchmark: add_frame per scan, compute at the end."""

    def __init__(self, label_map: LabelMap | None = None, min_points: int = 50) -> None:
        if min_points < 0:
            raise ValueError(f"min_points must be >= 0, got {min_points}")
        self.label_map = label_map if label_map is not None else load_label_map()
        self.min_points = min_points
        self.confusion = np.zeros((NUM_LEARNING_CLASSES, NUM_LEARNING_CLASSES), dtype=np.int64)  # [gt, pred]
        self._sequences: dict[str, _SequenceTubes] = {}

    def add_frame(self, sequence: str, gt_semantic: np.ndarray, gt_instance: np.ndarray, pred_semantic: np.ndarray,
                  pred_instance: np.ndarray) -> None:
        """One scan of `sequence`: learning class ids (0..19) and instance ids (0..2**32-1) per point."""
        largest_class = NUM_LEARNING_CLASSES - 1
        gt_sem = _id_array(gt_semantic, largest_class, "gt_semantic")
        gt_inst = _id_array(gt_instance, MAX_INSTANCE_ID, "gt_instance")
        pred_sem = _id_array(pred_semantic, largest_class, "pred_semantic")
        pred_inst = _id_array(pred_instance, MAX_INSTANCE_ID, "pred_instance")
        n = gt_sem.shape[0]
        if not gt_inst.shape[0] == pred_sem.shape[0] == pred_inst.shape[0] == n:
            raise ValueError(f"one value per point: gt_semantic has {n}, gt_instance {gt_inst.shape[0]}, "
                             f"pred_semantic {pred_sem.shape[0]}, pred_instance {pred_inst.shape[0]}")
        valid = gt_sem != 0
        gt_sem, gt_inst, pred_sem, pred_inst = gt_sem[valid], gt_inst[valid], pred_sem[valid], pred_inst[valid]

        self.confusion += np.bincount(gt_sem * NUM_LEARNING_CLASSES + pred_sem,
                                      minlength=NUM_LEARNING_CLASSES ** 2).reshape(NUM_LEARNING_CLASSES, -1)

        tubes = self._sequences.get(sequence)
        if tubes is None:
            tubes = self._sequences[sequence] = _SequenceTubes()

        pred_ids, pred_counts = np.unique(pred_inst[pred_inst != 0], return_counts=True)
        tubes.pred.add((pred_ids,), pred_counts)

        instance = self.label_map.things[gt_sem] & (gt_inst != 0)
        gt_key = (gt_sem[instance] << _CLASS_SHIFT) | gt_inst[instance]
        keys, inverse, counts = np.unique(gt_key, return_inverse=True, return_counts=True)
        tubes.seen.add((keys,), counts)
        big = counts > self.min_points
        tubes.gt.add((keys[big],), counts[big])

        kept = big[inverse]
        pair_gt, pair_pred = gt_key[kept], pred_inst[instance][kept]
        matched = pair_pred != 0
        pair_keys, tpa = _sum_by_key((pair_gt[matched], pair_pred[matched]),
                                     np.ones(int(np.count_nonzero(matched)), dtype=np.int64))
        tubes.pairs.add(pair_keys, tpa)

    def compute(self) -> Panoptic4DResult:
        association = np.zeros(NUM_LEARNING_CLASSES)
        n_tubes = np.zeros(NUM_LEARNING_CLASSES, dtype=np.int64)
        dropped = 0
        for name in sorted(self._sequences):
            per_class, n, d = _association(self._sequences[name])
            association += per_class
            n_tubes += n
            dropped += d
        things = np.asarray(self.label_map.thing_classes, dtype=np.int64)
        kept = int(n_tubes.sum())
        s_assoc = float(association.sum() / kept) if kept else math.nan
        per_thing = association[things] / np.maximum(n_tubes[things], EPS)
        iou, s_cls = _semantic(self.confusion)
        return Panoptic4DResult(
            lstq=math.sqrt(s_assoc * s_cls),
            s_assoc=s_assoc,
            s_cls=s_cls,
            iou=tuple(float(v) for v in iou[1:]),
            thing_classes=tuple(int(c) for c in things),
            assoc=tuple(float(v) for v in per_thing),
            tubes_kept=kept,
            tubes_dropped=dropped,
            present=tuple(bool(v) for v in self.confusion[1:].sum(axis=1) + self.confusion[:, 1:].sum(axis=0)
                          - self.confusion.diagonal()[1:] > 0),
            tubes=tuple(int(n) for n in n_tubes[things]),
        )

"""LSTQ and its association score S_assoc (Aygün et al.), as the devkit's get_lstq computes them.

Only thing classes are associated, per scene, over the whole scene; the size filter is strict here
(more than min_points, where PQ uses at least min_points). What the devkit actually computes, and
this class reproduces:

- |g|: the points of ground-truth instance g summed over the frames where it has > min_points.
- |p|: the points of predicted segment p summed over the frames where it has > min_points, for
  predictions of a thing class only; predictions of all thing classes share one pool per scene,
  so a "car" prediction can associate with a "truck" ground truth.
- TPA(p, g): the points shared by g (in frames where g is large enough) and the full predicted
  label p, in any frame, whatever p's size there.
- S_assoc = (1 / #tubes) * sum_g (1 / |g|) * sum_p TPA * TPA / (|g| + |p| - TPA), p over the pool.
- LSTQ = sqrt(S_assoc * S_cls) with S_cls = mIoU over the 16 classes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lptpipe.evaluation.frame import MIN_STUFF_CLASS, NUM_CHALLENGE_CLASSES, FrameSegments

# Packs (gt label, pred label) into one sortable key; both labels are below 2**15.
_KEY = 1 << 15


@dataclass(frozen=True)
class LSTQResult:
    lstq: float
    s_assoc: float


@dataclass
class _SceneTubes:
    gt_label: list[np.ndarray]
    gt_class: list[np.ndarray]
    gt_area: list[np.ndarray]
    pred_label: list[np.ndarray]
    pred_area: list[np.ndarray]
    pair_key: list[np.ndarray]
    pair_inter: list[np.ndarray]


def _sum_by_key(keys: list[np.ndarray], values: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    if not keys:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    unique, inverse = np.unique(np.concatenate(keys), return_inverse=True)
    totals = np.bincount(inverse, weights=np.concatenate(values), minlength=unique.shape[0])
    return unique, totals.astype(np.int64)


def _first_seen(labels: list[np.ndarray], unique: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per label of `unique` (ascending): its rank in the order the devkit's dicts take them in (by the first
    frame holding it, ascending within a frame), and the position of that first sighting in the frames' labels
    concatenated (to read what else the frame recorded of it there)."""
    seen = np.concatenate(labels)
    frame = np.repeat(np.arange(len(labels)), [a.shape[0] for a in labels])
    order = np.lexsort((seen, frame))
    _, first = np.unique(seen[order], return_index=True)  # ascending label: first[i] is unique[i]'s first position
    rank = np.empty(unique.shape[0], dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(unique.shape[0])
    return rank, order[first]


class LSTQ:
    def __init__(self, min_points: int) -> None:
        self.min_points = min_points
        self._scenes: dict[str, _SceneTubes] = {}

    def add(self, scene: str, frame: FrameSegments) -> None:
        tubes = self._scenes.get(scene)
        if tubes is None:
            tubes = self._scenes[scene] = _SceneTubes([], [], [], [], [], [], [])
        big_gt = (frame.gt_class < MIN_STUFF_CLASS) & (frame.gt_area > self.min_points)
        pred_class = frame.pred_class
        big_pred = (pred_class > 0) & (pred_class < MIN_STUFF_CLASS) & (frame.pred_area > self.min_points)
        pairs = big_gt[frame.pair_gt]
        tubes.gt_label.append(frame.gt_label[big_gt])
        tubes.gt_class.append(frame.gt_class[big_gt])
        tubes.gt_area.append(frame.gt_area[big_gt])
        tubes.pred_label.append(frame.pred_label[big_pred])
        tubes.pred_area.append(frame.pred_area[big_pred])
        tubes.pair_key.append(frame.gt_label[frame.pair_gt[pairs]] * _KEY + frame.pred_label[frame.pair_pred[pairs]])
        tubes.pair_inter.append(frame.pair_inter[pairs])

    def _scene_association(self, tubes: _SceneTubes) -> tuple[np.ndarray, int]:
        """(per challenge class, the sum of its tubes' association in this scene; the scene's number of tubes),
        each sum added in the devkit's order, so that the totals agree to the last bit."""
        per_class = np.zeros(NUM_CHALLENGE_CLASSES)
        gt_label, gt_size = _sum_by_key(tubes.gt_label, tubes.gt_area)
        pred_label, pred_size = _sum_by_key(tubes.pred_label, tubes.pred_area)
        pair_key, tpa = _sum_by_key(tubes.pair_key, tubes.pair_inter)
        if gt_label.shape[0] == 0 or pred_label.shape[0] == 0 or pair_key.shape[0] == 0:
            return per_class, int(gt_label.shape[0])
        pair_pred = pair_key % _KEY
        p = np.minimum(np.searchsorted(pred_label, pair_pred), pred_label.shape[0] - 1)
        in_pool = pred_label[p] == pair_pred
        g = np.searchsorted(gt_label, pair_key[in_pool] // _KEY)
        p, tpa = p[in_pool], tpa[in_pool]
        gs, ps = gt_size[g], pred_size[p]
        term = tpa * (tpa / (gs + ps - tpa))
        # The devkit loops over the gts of a class, and for each over the scene's pool of predictions, each dict
        # in the order it first saw them; bincount adds one by one in the order it is given.
        gt_rank, gt_first = _first_seen(tubes.gt_label, gt_label)
        pred_rank, _ = _first_seen(tubes.pred_label, pred_label)
        order = np.lexsort((pred_rank[p], gt_rank[g]))
        per_gt = np.bincount(g[order], weights=term[order], minlength=gt_label.shape[0])
        gt_class = np.concatenate(tubes.gt_class)[gt_first]
        by_rank = np.argsort(gt_rank)
        per_class += np.bincount(gt_class[by_rank], weights=(per_gt / gt_size)[by_rank],
                                 minlength=NUM_CHALLENGE_CLASSES)
        return per_class, int(gt_label.shape[0])

    def compute(self, s_cls: float) -> LSTQResult:
        """s_cls: the mIoU over the 16 classes (SemanticIoU.compute().miou)."""
        association = np.zeros(NUM_CHALLENGE_CLASSES)  # the devkit's pan_aq: per class, added scene by scene
        tubes = 0
        for scene_tubes in self._scenes.values():
            per_class, n = self._scene_association(scene_tubes)
            association += per_class
            tubes += n
        # The devkit divides numpy values: 0 tubes give NaN, not an exception.
        s_assoc = float(np.sum(association)) / tubes if tubes else float("nan")
        return LSTQResult(lstq=float(np.sqrt(s_assoc * s_cls)), s_assoc=s_assoc)

"""TQ and PAT (Panoptic nuScenes, Fong et al.), as the devkit's get_pat computes them.

A ground-truth track is a thing instance of one scene, over the keyframes where it has more than
min_points points (L of them, in frame order). In each of those frames it is matched to the
class-agnostic predicted label (any predicted class, stuff included) with IoU > 0.5, or to nothing;
a match with the void label 0 counts as nothing. Then, per track:

- AQ = (1 / L) * sum over matched labels p of TPA_p^2 / (L + FPA_p), TPA_p = frames matched to p,
  FPA_p = F_p - TPA_p, F_p = frames of the scene where p has > min_points points (0 if none,
  then FPA_p = 0; FPA_p can be negative when p was matched while small, as in the devkit).
- IS = 1 if L = 1, else 1 - n_sw / (L - 1), where a switch is a frame whose match differs from the
  previous frame's, or whose previous frame had no match (losing and regaining a match is 2).
- TQ = mean over all tracks of sqrt(AQ * IS); PAT = 2 PQ TQ / (PQ + TQ).
"""

from __future__ import annotations

import numpy as np

from lptpipe.evaluation.frame import MATCH_IOU, MIN_STUFF_CLASS, FrameSegments

VOID = 0
_KEY = 1 << 15  # labels are below 2**15


class TrackingQuality:
    def __init__(self, min_points: int) -> None:
        self.min_points = min_points
        self._scene_index: dict[str, int] = {}
        self._track_key: list[np.ndarray] = []     # scene * 2**15 + gt label, one per (track, frame)
        self._match: list[np.ndarray] = []         # matched pred label, or VOID
        self._pred_key: list[np.ndarray] = []      # scene * 2**15 + pred label, one per frame where it is big

    def add(self, scene: str, frame: FrameSegments) -> None:
        s = self._scene_index.setdefault(scene, len(self._scene_index))
        big_gt = (frame.gt_class < MIN_STUFF_CLASS) & (frame.gt_area > self.min_points)
        match = np.full(frame.gt_label.shape[0], VOID, dtype=np.int64)
        hit = big_gt[frame.pair_gt] & (frame.pair_iou32 > MATCH_IOU)
        # IoU > 0.5 leaves at most one matching prediction per ground truth.
        match[frame.pair_gt[hit]] = frame.pred_label[frame.pair_pred[hit]]
        self._track_key.append(s * _KEY + frame.gt_label[big_gt])
        self._match.append(match[big_gt])
        self._pred_key.append(s * _KEY + frame.pred_label[frame.pred_area > self.min_points])

    def compute(self) -> float:
        """TQ; NaN when there is no track at all (the devkit raises ZeroDivisionError there)."""
        if not self._track_key:
            return float("nan")
        keys = np.concatenate(self._track_key)
        if keys.shape[0] == 0:
            return float("nan")
        order = np.argsort(keys, kind="stable")  # by track, frames in order within a track
        keys, match = keys[order], np.concatenate(self._match)[order]
        tracks, track, length = np.unique(keys, return_inverse=True, return_counts=True)

        same_track = track[1:] == track[:-1]
        switch = same_track & ((match[1:] != match[:-1]) | (match[:-1] == VOID))
        switches = np.bincount(track[1:][switch], minlength=tracks.shape[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            identity = np.where(length > 1, 1.0 - switches / (length - 1.0), 1.0)

        # TPA per (track, matched label), labels ascending within a track.
        matched = match != VOID
        pair = track[matched].astype(np.int64) * _KEY + match[matched]
        pair, tpa = np.unique(pair, return_counts=True)
        pair_track, pair_label = pair // _KEY, pair % _KEY
        scene = tracks[pair_track] // _KEY
        pred_keys, frames_big = np.unique(np.concatenate(self._pred_key), return_counts=True)
        wanted = scene * _KEY + pair_label
        if pred_keys.shape[0]:
            i = np.minimum(np.searchsorted(pred_keys, wanted), pred_keys.shape[0] - 1)
            fpa = np.where(pred_keys[i] == wanted, frames_big[i] - tpa, 0)
        else:
            fpa = np.zeros_like(tpa)
        l_pair = length[pair_track]
        aq_terms = tpa.astype(np.float64) ** 2 / (l_pair + fpa).astype(np.float64)
        association = np.bincount(pair_track, weights=aq_terms, minlength=tracks.shape[0]) / length
        return float(np.mean(np.sqrt(association * identity)))


def pat(pq: float, tq: float) -> float:
    """The harmonic mean of PQ and TQ; NaN when both are 0, like the devkit."""
    total = pq + tq
    return 2 * pq * tq / total if total != 0 else float("nan")

"""Matching the instances of one triplet to the tracks of the previous one, over the points they share.

Both triplets label the scans they have in common (the same points, in the same order). On those
points, a local instance a of the new triplet and a global track g of the previous one overlap in
|a ∩ g| points; their IoU is |a ∩ g| / |a ∪ g|, counted over the shared points only. A pair is a
candidate when the classes agree, the IoU exceeds the threshold and the overlap has at least
`min_overlap_points` points. Candidates are taken greedily, one-to-one, in this order: larger
overlap first, then larger IoU, then the smaller global label, then the local instance that comes
first in the triplet (the tie-breaks make the result independent of how the network numbered its
local instances).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lptpipe.taxonomy import LABEL_DIVISOR

# Above every class * 1000 + id label of any label space (uint16), so one int64 holds a (local, global) pair.
_PAIR_BASE = 1 << 16


@dataclass(frozen=True)
class Overlaps:
    """Every (local instance, global track) pair that shares at least one point, with its counts."""

    local: np.ndarray          # (P,) int64 local instance index
    global_label: np.ndarray   # (P,) int64 global label (class * 1000 + id)
    intersection: np.ndarray   # (P,) int64 |a ∩ g|
    iou: np.ndarray            # (P,) float64 |a ∩ g| / |a ∪ g|


def count_overlaps(local: np.ndarray, global_label: np.ndarray, num_local: int) -> Overlaps:
    """Intersections and IoUs of local instances and global tracks over the same points.

    local: (N,) int64 local instance index per shared point, -1 where the point is no thing instance.
    global_label: (N,) int64 the previous triplet's global label per point, 0 where no thing track.
    """
    has_local = local >= 0
    has_global = global_label > 0
    local_size = np.bincount(local[has_local], minlength=num_local)
    tracks, track_size = np.unique(global_label[has_global], return_counts=True)

    both = has_local & has_global
    pairs, intersection = np.unique(local[both] * _PAIR_BASE + global_label[both], return_counts=True)
    pair_local = pairs // _PAIR_BASE
    pair_global = pairs % _PAIR_BASE
    pair_track_size = track_size[np.searchsorted(tracks, pair_global)]
    union = local_size[pair_local] + pair_track_size - intersection
    return Overlaps(
        local=pair_local.astype(np.int64),
        global_label=pair_global.astype(np.int64),
        intersection=intersection.astype(np.int64),
        iou=intersection / np.maximum(union, 1),
    )


def match_one_to_one(
    overlaps: Overlaps,
    local_class: np.ndarray,
    num_local: int,
    *,
    iou_threshold: float,
    min_overlap_points: int,
) -> np.ndarray:
    """(num_local,) int64: the global label each local instance takes over, 0 where it takes none."""
    same_class = local_class[overlaps.local] == overlaps.global_label // LABEL_DIVISOR
    keep = same_class & (overlaps.iou > iou_threshold) & (overlaps.intersection >= min_overlap_points)
    cand_local = overlaps.local[keep]
    cand_global = overlaps.global_label[keep]
    # np.lexsort sorts by the last key first.
    order = np.lexsort((cand_local, cand_global, -overlaps.iou[keep], -overlaps.intersection[keep]))

    matched = np.zeros(num_local, dtype=np.int64)
    taken: set[int] = set()
    for a, g in zip(cand_local[order].tolist(), cand_global[order].tolist(), strict=True):
        if matched[a] == 0 and g not in taken:
            matched[a] = g
            taken.add(g)
    return matched

"""Panoptic nuScenes labels as the real files encode them.

- lidarseg: the general class index of every point (uint8), 0 for noise.
- panoptic: general class index * 1000 + instance id (uint16). The instance comes from the annotation
  boxes, by the rule of the devkit's panoptic/generate_panoptic_labels.py: a thing point gets the id of
  the box of its own category that contains it; a thing point in no such box, or in more than one,
  becomes 0 (noise); stuff keeps instance 0.
- instance ids: per scene, from 1, in order of first appearance, one counter shared by all classes,
  the same id for an object in every keyframe. "First appearance" is the devkit's order: samples in
  time order, and within a sample the annotations in table order, which the writer keeps sorted by id.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np

from lptpipe.data.synth.classes import STUFF_START

LABEL_DIVISOR = 1000


def annotated_keyframes(hits_per_keyframe: list[np.ndarray], num_actors: int, max_gap: int = 2) -> np.ndarray:
    """(A, K) bool: in which keyframes each actor is annotated.

    An actor is annotated where it has at least one LiDAR point, and through occlusions of up to
    `max_gap` keyframes between two such keyframes (annotators keep a briefly hidden track); after a
    longer absence its track resumes under the same instance.
    """
    seen = np.zeros((num_actors, len(hits_per_keyframe)), dtype=bool)
    for k, actor in enumerate(hits_per_keyframe):
        seen[np.unique(actor[actor >= 0]), k] = True
    out = seen.copy()
    for a in np.flatnonzero(seen.any(axis=1)):
        ks = np.flatnonzero(seen[a])
        for k0, k1 in pairwise(ks):
            if 1 < k1 - k0 <= max_gap + 1:
                out[a, k0 + 1 : k1] = True
    return out


def first_keyframe(annotated: np.ndarray) -> np.ndarray:
    """First annotated keyframe per actor, -1 where never."""
    return np.where(annotated.any(axis=1), annotated.argmax(axis=1), -1)


def instance_ids(first: np.ndarray) -> np.ndarray:
    """Scene instance id per actor (0: never annotated): 1, 2, ... by first keyframe, then actor index."""
    ids = np.zeros(first.shape[0], np.int64)
    seen = np.flatnonzero(first >= 0)
    order = seen[np.lexsort((seen, first[seen]))]
    if order.size >= LABEL_DIVISOR:
        raise ValueError(f"{order.size} annotated objects in one scene; instance ids must stay below {LABEL_DIVISOR}")
    ids[order] = np.arange(1, order.size + 1)
    return ids


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(N, B) bool: which of the points (N, 3) lie in which boxes (B, 7: x, y, z, w, l, h, yaw), bounds included."""
    if boxes.shape[0] == 0:
        return np.zeros((points.shape[0], 0), dtype=bool)
    d = points[:, None, :] - boxes[None, :, :3]
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx = c * d[..., 0] + s * d[..., 1]
    ly = -s * d[..., 0] + c * d[..., 1]
    return (np.abs(lx) <= boxes[:, 4] / 2) & (np.abs(ly) <= boxes[:, 3] / 2) & (np.abs(d[..., 2]) <= boxes[:, 5] / 2)


def panoptic_from_boxes(
    lidarseg: np.ndarray,
    points_global: np.ndarray,
    boxes: np.ndarray,
    box_category: np.ndarray,
    box_instance: np.ndarray,
) -> np.ndarray:
    """Panoptic labels of one keyframe from its lidarseg labels and annotation boxes (global frame)."""
    sem = lidarseg.astype(np.int64)
    labels = sem * LABEL_DIVISOR
    thing = (sem > 0) & (sem < STUFF_START)
    count = np.zeros(sem.shape[0], np.int64)
    inst = np.zeros(sem.shape[0], np.int64)
    for cat in np.unique(box_category):
        idx = np.flatnonzero(thing & (sem == cat))
        if idx.size == 0:
            continue
        which = np.flatnonzero(box_category == cat)
        inside = points_in_boxes(points_global[idx], boxes[which])
        count[idx] += inside.sum(axis=1)
        inst[idx] += (inside * box_instance[which][None, :]).sum(axis=1)
    labels = labels + np.where(count == 1, inst, 0)
    labels[thing & (count != 1)] = 0
    return labels.astype(np.uint16)

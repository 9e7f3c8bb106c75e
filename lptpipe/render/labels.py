"""Which points of a label array belong to a track: the challenge label format (class * 1000 + instance)."""

from __future__ import annotations

import numpy as np

from lptpipe.taxonomy import LABEL_DIVISOR, THING_CLASSES


def track_mask(labels: np.ndarray) -> np.ndarray:
    """(N,) bool: points of a thing class with an instance id, the points a track (or a ground-truth instance)
    is made of."""
    labels = np.asarray(labels).astype(np.int64)
    cls = labels // LABEL_DIVISOR
    return (cls >= THING_CLASSES[0]) & (cls <= THING_CLASSES[-1]) & (labels % LABEL_DIVISOR > 0)


def label_classes(labels: np.ndarray) -> np.ndarray:
    """(N,) int64 challenge class of each label."""
    return np.asarray(labels).astype(np.int64) // LABEL_DIVISOR

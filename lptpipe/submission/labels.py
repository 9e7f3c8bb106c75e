"""What a submitted label array may hold, checked over its distinct values (not per point).

A label is challenge_class * 1000 + instance: class 0..16 (0 void, 1..10 things, 11..16 stuff),
instance 0 for void and stuff. What the nuscenes-devkit 1.2.0 evaluator does with each violation
(measured with PanopticEval / PanopticTrackingEval on numpy 2) is said in the message.
"""

from __future__ import annotations

import numpy as np

from lptpipe.taxonomy import LABEL_DIVISOR, NUM_CHALLENGE_CLASSES, STUFF_CLASSES

_UINT16_VALUES = 1 << 16


def distinct_values(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(values, counts) of a 1-D integer array, as int64, ascending."""
    if labels.dtype.kind == "u" and labels.dtype.itemsize <= 2:
        counts = np.bincount(labels.astype(np.intp, copy=False), minlength=_UINT16_VALUES)
        values = np.flatnonzero(counts)
        return values.astype(np.int64), counts[values].astype(np.int64)
    values, counts = np.unique(labels, return_counts=True)
    return values.astype(np.int64), counts.astype(np.int64)


def _classes(values: np.ndarray) -> str:
    return ", ".join(str(c) for c in np.unique(values // LABEL_DIVISOR).tolist())


def label_value_problems(labels: np.ndarray) -> list[tuple[str, str]]:
    """(kind, message) for every rule the values break; labels is 1-D with an integer dtype."""
    values, counts = distinct_values(labels)
    problems: list[tuple[str, str]] = []

    negative = values < 0
    if negative.any():
        problems.append((
            "negative value",
            f"{int(counts[negative].sum())} negative labels (lowest {int(values[negative].min())}); the devkit "
            f"reads them as wrapped class indices or crashes (IndexError)",
        ))
    values, counts = values[~negative], counts[~negative]
    cls = values // LABEL_DIVISOR
    inst = values % LABEL_DIVISOR

    too_high = cls >= NUM_CHALLENGE_CLASSES
    if too_high.any():
        problems.append((
            "class out of range",
            f"{int(counts[too_high].sum())} labels of class >= {NUM_CHALLENGE_CLASSES} (value // 1000 in "
            f"{_classes(values[too_high])}; highest value {int(values[too_high].max())}); the devkit crashes "
            f"(IndexError)",
        ))
    stuff = (cls >= STUFF_CLASSES[0]) & (cls <= STUFF_CLASSES[-1]) & (inst != 0)
    if stuff.any():
        problems.append((
            "instance on stuff",
            f"{int(counts[stuff].sum())} stuff labels carry an instance id (classes {_classes(values[stuff])}; "
            f"e.g. {int(values[stuff][0])}); stuff must use instance 0, else the devkit splits the class into "
            f"several segments",
        ))
    void = (cls == 0) & (inst != 0)
    if void.any():
        problems.append((
            "instance on void",
            f"{int(counts[void].sum())} void labels (class 0) carry an instance id (e.g. {int(values[void][0])}); "
            f"void must be 0",
        ))
    return problems

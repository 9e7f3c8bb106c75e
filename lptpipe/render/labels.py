"""Which points of a label array belong to a track, in the panoptic label format (class * 1000 + instance) of a
label space (lptpipe.label_space; nuScenes' challenge classes where none is given), and the datasets' ground truth
(class << 16 | instance) in that format.

SemanticKITTI's instance ids are 16 bits, so a sequence's ground truth may hold ids the 1000s of the panoptic format
cannot: render only tells instances of one scene apart, so those scenes get their instance ids renumbered
(InstanceFold), in the same order, which keeps every colour and every error of the frames as they would be.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from lptpipe.label_space import GROUND_TRUTH_SHIFT, LabelSpace, nuscenes_label_space, split_ground_truth
from lptpipe.taxonomy import LABEL_DIVISOR, MAX_INSTANCE_ID


def track_mask(labels: np.ndarray, label_space: LabelSpace | None = None) -> np.ndarray:
    """(N,) bool: points of a thing class with an instance id, the points a track (or a ground-truth instance)
    is made of."""
    last_thing = (label_space or nuscenes_label_space()).last_thing
    labels = np.asarray(labels).astype(np.int64)
    cls = labels // LABEL_DIVISOR
    return (cls >= 1) & (cls <= last_thing) & (labels % LABEL_DIVISOR > 0)


def label_classes(labels: np.ndarray) -> np.ndarray:
    """(N,) int64 class of each label."""
    return np.asarray(labels).astype(np.int64) // LABEL_DIVISOR


def panoptic_ground_truth(ground_truth: np.ndarray) -> np.ndarray:
    """(N,) uint16 class * 1000 + instance of ground truth as the datasets give it (class << 16 | instance,
    lptpipe.label_space.ground_truth_labels); ValueError where an instance id is over 999 (InstanceFold renumbers
    a scene's)."""
    classes, instances = split_ground_truth(ground_truth)
    if instances.size and int(instances.max()) > MAX_INSTANCE_ID:
        raise ValueError(f"ground-truth instance id {int(instances.max())} is over {MAX_INSTANCE_ID}: the panoptic "
                         f"format (class * {LABEL_DIVISOR} + instance) cannot hold it; renumber the scene's "
                         f"(InstanceFold)")
    return (classes.astype(np.uint16) * LABEL_DIVISOR + instances).astype(np.uint16)


@dataclass(frozen=True, eq=False)  # eq=False: == on the ndarray fields would be ambiguous
class InstanceFold:
    """The ground-truth instance ids of one scene in the panoptic format: kept where all are 999 or less (nuScenes'
    always are), otherwise each class's instances of the scene numbered 1, 2, ... in ascending order of their ids.

    keys: the scene's (class << 16 | instance) of instance > 0, ascending, and ids their new instance ids; both
    None where the ids are kept."""

    keys: np.ndarray | None = None
    ids: np.ndarray | None = None

    @classmethod
    def of_scene(cls, ground_truths: Iterable[np.ndarray], class_names: tuple[str, ...] = ()) -> InstanceFold:
        """The fold of a scene's ground truths (each (N,) class << 16 | instance); ValueError where a class has more
        than 999 instances in the scene (class_names: to name it)."""
        found = [np.unique(np.asarray(g).astype(np.uint32)) for g in ground_truths]
        keys = np.unique(np.concatenate(found)) if found else np.zeros(0, dtype=np.uint32)
        keys = keys[(keys & 0xFFFF) > 0]
        if not keys.size or int((keys & 0xFFFF).max()) <= MAX_INSTANCE_ID:
            return cls()
        classes = keys >> GROUND_TRUTH_SHIFT
        ids = np.arange(len(keys)) - np.searchsorted(classes, classes, side="left") + 1
        if int(ids.max()) > MAX_INSTANCE_ID:
            worst = int(classes[int(np.argmax(ids))])
            name = class_names[worst] if worst < len(class_names) else f"class {worst}"
            raise ValueError(f"{int(np.count_nonzero(classes == worst))} ground-truth instances of {name} in one "
                             f"scene: render tells at most {MAX_INSTANCE_ID} of a class apart (class * "
                             f"{LABEL_DIVISOR} + instance)")
        return cls(keys, ids.astype(np.uint16))

    @property
    def renumbers(self) -> bool:
        return self.keys is not None

    def panoptic(self, ground_truth: np.ndarray) -> np.ndarray:
        """(N,) uint16 class * 1000 + instance of one frame of the scene (class << 16 | instance)."""
        if self.keys is None or self.ids is None:
            return panoptic_ground_truth(ground_truth)
        ground_truth = np.asarray(ground_truth).astype(np.uint32)
        classes, instances = split_ground_truth(ground_truth)
        new = np.zeros(len(ground_truth), dtype=np.uint16)
        has = instances > 0
        at = np.minimum(np.searchsorted(self.keys, ground_truth[has]), len(self.keys) - 1)
        if not np.array_equal(self.keys[at], ground_truth[has]):
            raise ValueError("a ground-truth instance that is not of the scene this fold was made of")
        new[has] = self.ids[at]
        return (classes.astype(np.uint16) * LABEL_DIVISOR + new).astype(np.uint16)

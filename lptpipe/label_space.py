"""The classes a pipeline run labels with: the dataset's scored classes, things first.

The stages carry labels as class * 1000 + instance (lptpipe.taxonomy.LABEL_DIVISOR) in the label space of the dataset
they read: the 16 challenge classes of Panoptic nuScenes, or the 19 learning classes of SemanticKITTI. Both number
their classes 0 (ignored), then the things, then the stuff, so a label space is its names and its count of things.
nuScenes' is here (nuscenes_label_space); SemanticKITTI's comes with its label map (lptpipe.data.kitti.LabelMap.
label_space, semantic_kitti_label_space), and lptpipe.data.dataset.label_space_named finds either by name.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

# The stages' uint8 semantic columns and the class * 1000 + instance encoding in uint16 hold at most 65 classes.
MAX_CLASSES = 65


@dataclass(frozen=True)
class LabelSpace:
    """name: what a work dir records (nuscenes, semantic-kitti); class_names: by class id, 0 the ignored class."""

    name: str
    class_names: tuple[str, ...]
    num_things: int

    def __post_init__(self) -> None:
        if not 2 <= len(self.class_names) <= MAX_CLASSES:
            raise ValueError(f"label space {self.name}: {len(self.class_names)} classes, not 2..{MAX_CLASSES}")
        if not 0 <= self.num_things < len(self.class_names):
            raise ValueError(f"label space {self.name}: {self.num_things} things of {len(self.class_names) - 1}")

    @property
    def num_classes(self) -> int:
        """Class ids 0..num_classes - 1, the ignored class 0 included."""
        return len(self.class_names)

    @property
    def thing_classes(self) -> tuple[int, ...]:
        return tuple(range(1, self.num_things + 1))

    @property
    def stuff_classes(self) -> tuple[int, ...]:
        return tuple(range(self.num_things + 1, self.num_classes))

    @property
    def last_thing(self) -> int:
        return self.num_things

    def is_thing(self, classes: np.ndarray) -> np.ndarray:
        """True where a class id is a thing (one with instances)."""
        classes = np.asarray(classes)
        return (classes >= 1) & (classes <= self.num_things)


@lru_cache(maxsize=1)
def nuscenes_label_space() -> LabelSpace:
    """Panoptic nuScenes' challenge classes: 10 things (1..10), 6 stuff (11..16)."""
    from lptpipe.taxonomy import THING_CLASSES, load_taxonomy

    return LabelSpace("nuscenes", load_taxonomy().challenge_names, len(THING_CLASSES))


# Ground truth as the stages read it from either dataset: class << 16 | instance (uint32), SemanticKITTI's own
# encoding, because its instance ids are 16 bits and need not fit the 1000s of the panoptic encoding.
GROUND_TRUTH_SHIFT = 16


def ground_truth_labels(semantic: np.ndarray, instance: np.ndarray) -> np.ndarray:
    """(N,) uint32 class << 16 | instance from a label space's classes and the instance ids (0 on stuff)."""
    return (np.asarray(semantic).astype(np.uint32) << GROUND_TRUTH_SHIFT) | np.asarray(instance).astype(np.uint32)


def split_ground_truth(labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(class uint8, instance uint16) of ground_truth_labels' encoding."""
    labels = np.asarray(labels).astype(np.uint32)
    return (labels >> GROUND_TRUTH_SHIFT).astype(np.uint8), (labels & 0xFFFF).astype(np.uint16)


def nuscenes_ground_truth(general_label: np.ndarray) -> np.ndarray:
    """Panoptic nuScenes ground truth (general class * 1000 + instance) as the stages take it from any dataset:
    (N,) uint32 challenge class << 16 | instance, instance 0 on stuff and ignored points."""
    from lptpipe.taxonomy import LABEL_DIVISOR, load_taxonomy

    challenge = load_taxonomy().general_label_to_challenge_label(general_label)
    return ground_truth_labels(challenge // LABEL_DIVISOR, challenge % LABEL_DIVISOR)

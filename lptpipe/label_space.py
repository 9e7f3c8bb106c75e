"""The classes a pipeline run labels with: the dataset's scored classes, things first.

The stages carry labels as class * 1000 + instance (lptpipe.taxonomy.LABEL_DIVISOR) in the label space of the dataset
they read: the 16 challenge classes of Panoptic nuScenes, or the 19 learning classes of SemanticKITTI. Both number
their classes 0 (ignored), then the things, then the stuff, so a label space is its names and its count of things.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from lptpipe.errors import ConfigError

if TYPE_CHECKING:
    from lptpipe.data.kitti import LabelMap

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


@lru_cache(maxsize=1)
def semantic_kitti_label_space() -> LabelSpace:
    """SemanticKITTI's 19 learning classes of the benchmark's label map: 8 things (1..8), 11 stuff (9..19)."""
    from lptpipe.data.kitti import load_label_map

    return label_space_of_label_map(load_label_map())


def label_space_named(name: str) -> LabelSpace:
    """A label space by the name a model config or a work dir records; ConfigError for another."""
    spaces = {"nuscenes": nuscenes_label_space, "semantic-kitti": semantic_kitti_label_space}
    if name not in spaces:
        raise ConfigError(f"unknown label space {name!r}; known: {', '.join(spaces)}")
    return spaces[name]()


def label_space_of_label_map(label_map: LabelMap) -> LabelSpace:
    """The label space of a SemanticKITTI label map; ConfigError unless its things are the first learning classes."""
    things = tuple(label_map.thing_classes)
    if things != tuple(range(1, len(things) + 1)):
        raise ConfigError(f"{label_map.source}: the thing classes must be the first learning ids 1..{len(things)}, "
                          f"got {list(things)}: the pipeline numbers things before stuff")
    return LabelSpace("semantic-kitti", tuple(label_map.class_names), len(things))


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

"""The panoptic range image that every inference backend returns, and its panoptic-id encoding for KNN."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lptpipe.label_space import LabelSpace, nuscenes_label_space


@dataclass(frozen=True)
class PanopticImage:
    """A panoptic range image: class (of the dataset's label space) and compact local instance id per pixel.

    Instance ids are 1..K for thing pixels (0 for stuff, void and empty pixels); instance k has class
    `instance_class[k-1]` and confidence `instance_score[k-1]`. Local ids mean nothing outside their triplet.
    """

    semantic: np.ndarray  # (H, W) uint8, class 0..C-1 (0 = void; nuScenes: the challenge classes 0..16)
    instance: np.ndarray  # (H, W) uint16
    instance_class: np.ndarray  # (K,) uint8, thing classes (nuScenes: 1..10)
    instance_score: np.ndarray  # (K,) float32

    @property
    def num_instances(self) -> int:
        return int(self.instance_class.shape[0])

    def validate(self, label_space: LabelSpace | None = None) -> None:
        """Raise ValueError unless the image obeys the invariants the later stages rely on (label_space: default
        nuScenes')."""
        last_thing = (label_space if label_space is not None else nuscenes_label_space()).last_thing
        k = self.num_instances
        if self.semantic.shape != self.instance.shape:
            raise ValueError(f"semantic {self.semantic.shape} and instance {self.instance.shape} shapes differ")
        if int(self.instance.max(initial=0)) > k:
            raise ValueError(f"instance id {int(self.instance.max())} beyond the table of {k} instances")
        thing = self.instance > 0
        if np.any(self.semantic[thing] != self.instance_class[self.instance[thing].astype(np.int64) - 1]):
            raise ValueError("a thing pixel's class differs from its instance's class")
        rest = self.semantic[~thing]
        if np.any((rest >= 1) & (rest <= last_thing)):
            raise ValueError("a thing-class pixel has no instance")


def compact_instances(
    semantic: np.ndarray, instance: np.ndarray, instance_class: np.ndarray, instance_score: np.ndarray
) -> PanopticImage:
    """A PanopticImage keeping only the instances that still own a pixel, renumbered 1..K in id order.

    semantic (H, W) challenge classes, instance (H, W) ids 1..N (0 = none), instance_class / instance_score (N,).
    """
    present = np.zeros(instance_class.shape[0] + 1, dtype=bool)
    present[instance.reshape(-1)] = True
    present[0] = False
    new_id = np.cumsum(present) * present  # 0 for vanished ids and for 0
    kept = np.flatnonzero(present[1:])
    return PanopticImage(
        semantic=semantic.astype(np.uint8),
        instance=new_id[instance].astype(np.uint16),
        instance_class=instance_class[kept].astype(np.uint8),
        instance_score=instance_score[kept].astype(np.float32),
    )


@dataclass(frozen=True)
class PanopticIds:
    """Panoptic ids over one triplet: 0 = void, 1..K = the instances, K+1.. = the stuff classes.

    KNN votes over these ids, so a point's class and local instance travel together.
    """

    image: np.ndarray  # (H, W) int32
    id_class: np.ndarray  # (N,) uint8: class of each id
    id_instance: np.ndarray  # (N,) uint16: local instance of each id (0 for void and stuff)

    @property
    def num_ids(self) -> int:
        return int(self.id_class.shape[0])


def panoptic_ids(panoptic: PanopticImage, label_space: LabelSpace | None = None) -> PanopticIds:
    """The ids of an image: 0 void, 1..K its instances, then one per stuff class of the label space (default
    nuScenes'); a thing-class pixel without an instance is void."""
    k = panoptic.num_instances
    space = label_space if label_space is not None else nuscenes_label_space()
    stuff = np.asarray(space.stuff_classes, dtype=np.uint8)
    id_class = np.concatenate([[0], panoptic.instance_class.astype(np.uint8), stuff]).astype(np.uint8)
    id_instance = np.concatenate([[0], np.arange(1, k + 1), np.zeros(len(stuff))]).astype(np.uint16)
    stuff_id = np.zeros(256, dtype=np.int32)
    stuff_id[stuff] = k + 1 + np.arange(len(stuff))
    sem = panoptic.semantic.astype(np.int64)
    image = np.where(panoptic.instance > 0, panoptic.instance.astype(np.int32), stuff_id[sem])
    return PanopticIds(image=image.astype(np.int32), id_class=id_class, id_instance=id_instance)

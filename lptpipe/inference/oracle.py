"""The oracle backend: the ground truth of a triplet's points rasterised into its range image.

It measures what the non-learned parts of the method (projection, KNN back-projection, segregation,
stitching) lose: everything the network would have to get right is given. Instance ids are renumbered
at random per triplet (seeded), so nothing downstream can lean on ground-truth ids.

With an input size, the ground truth also makes the round trip a network of that input size makes: shrunk
as its training labels are (resize_panoptic) and carried back as the model backend carries its prediction
(panoptic_to_native). That is the ceiling of a perfect network of that size, resolution loss included.
"""

from __future__ import annotations

import zlib
from collections.abc import Sequence

import numpy as np

from lptpipe.inference.backend import TripletInput
from lptpipe.label_space import (
    GROUND_TRUTH_SHIFT,
    LabelSpace,
    nuscenes_ground_truth,
    nuscenes_label_space,
    split_ground_truth,
)
from lptpipe.panoptic_image import PanopticImage


def oracle_rng(seed: int, scene: str, triplet: int) -> np.random.Generator:
    """The renumbering generator of one triplet: independent of run order and of other triplets."""
    return np.random.default_rng([seed, zlib.crc32(scene.encode()), triplet])


def oracle_panoptic(pixel_point: np.ndarray, gt_general: np.ndarray, rng: np.random.Generator) -> PanopticImage:
    """oracle_image of nuScenes panoptic ground truth (gt_general: (P,) uint16 general class * 1000 + instance)."""
    return oracle_image(pixel_point, nuscenes_ground_truth(gt_general), rng, nuscenes_label_space())


def oracle_image(pixel_point: np.ndarray, ground_truth: np.ndarray, rng: np.random.Generator,
                 label_space: LabelSpace) -> PanopticImage:
    """Panoptic image from the ground truth of the point each pixel keeps.

    pixel_point: (H, W) int32, the accumulated point index per pixel, -1 where empty.
    ground_truth: (P,) uint32 labels of the accumulated points, class << 16 | instance in the label space
    (lptpipe.label_space.ground_truth_labels). Things are identified by (class, scene-level instance), so one object
    seen in several member scans of the triplet is one local instance, as a network that sees the merged cloud would
    label it.
    """
    occupied = pixel_point >= 0
    key = ground_truth[pixel_point[occupied]]
    sem_points = split_ground_truth(key)[0]
    thing = label_space.is_thing(sem_points)
    key = key.astype(np.int64)
    unique_keys, inverse = np.unique(np.where(thing, key, -1), return_inverse=True)
    thing_keys = unique_keys[unique_keys >= 0]
    k = len(thing_keys)
    # New ids for the thing keys: a random permutation of 1..k; index 0 of `unique_keys` is -1 when present.
    new_ids = np.zeros(len(unique_keys), dtype=np.int64)
    offset = len(unique_keys) - k
    permutation = rng.permutation(k) + 1
    new_ids[offset:] = permutation
    instance_class = np.zeros(k, dtype=np.uint8)
    instance_class[permutation - 1] = (thing_keys >> GROUND_TRUTH_SHIFT).astype(np.uint8)

    semantic = np.zeros(pixel_point.shape, dtype=np.uint8)
    instance = np.zeros(pixel_point.shape, dtype=np.uint16)
    semantic[occupied] = sem_points
    instance[occupied] = new_ids[inverse].astype(np.uint16)
    return PanopticImage(
        semantic=semantic,
        instance=instance,
        instance_class=instance_class,
        instance_score=np.ones(k, dtype=np.float32),
    )


def oracle_at_input_size(panoptic: PanopticImage, pixel_point: np.ndarray, input_size: Sequence[int]) -> PanopticImage:
    """The oracle image of `pixel_point` (H, W) as a perfect network of input_size (h, w) would return it."""
    # Imported here: the preprocessing module brings torch, which a native-size oracle run does not need.
    from lptpipe.model.preprocess import panoptic_to_native, resize_panoptic

    semantic, instance = resize_panoptic(panoptic, input_size)
    return panoptic_to_native(
        semantic, instance, panoptic.instance_class, panoptic.instance_score, occupied=pixel_point >= 0
    )


class OracleBackend:
    """InferenceBackend that rasterises the ground truth, with seeded per-triplet renumbering.

    input_size: None for the native image; (h, w) for the ceiling of a network of that input size
    (InferParams.oracle_input_size). label_space: the classes of the triplets' ground truth (default nuScenes'),
    which comes as class << 16 | instance (TripletInput.ground_truth).
    """

    name = "oracle"

    def __init__(self, seed: int = 0, input_size: Sequence[int] | None = None,
                 label_space: LabelSpace | None = None) -> None:
        self.seed = int(seed)
        self.label_space = label_space if label_space is not None else nuscenes_label_space()
        if input_size is not None and (len(input_size) != 2 or min(input_size) < 1):
            raise ValueError(f"input_size must be (height, width) of positive ints, got {input_size!r}")
        self.input_size = None if input_size is None else (int(input_size[0]), int(input_size[1]))

    def needs_ground_truth(self) -> bool:
        return True

    def raw_inputs(self) -> list:
        return []

    def infer(self, batch: Sequence[TripletInput]) -> list[PanopticImage]:
        out = []
        for item in batch:
            if item.ground_truth is None:
                raise ValueError(f"scene {item.scene} triplet {item.triplet}: the oracle backend needs ground truth")
            panoptic = oracle_image(item.pixel_point, item.ground_truth,
                                    oracle_rng(self.seed, item.scene, item.triplet), self.label_space)
            if self.input_size is not None:
                panoptic = oracle_at_input_size(panoptic, item.pixel_point, self.input_size)
            out.append(panoptic)
        return out

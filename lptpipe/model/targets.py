"""Training targets of one image at the network input size: semantic channels and thing instances.

Class conventions (docs: the model API): semantic channel c is challenge class c + 1; challenge 0 (void: noise,
ignored classes and empty pixels) becomes IGNORE_LABEL. Thing instances carry thing indices 0..9 (challenge
1..10); each has the tight box of its mask in input pixels, x2 = max column + 1 and y2 = max row + 1 (a box
covers [x1, x2) x [y1, y2), lptpipe.model.box_ops).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from numba import njit

from lptpipe.label_space import LabelSpace, nuscenes_label_space
from lptpipe.model.semantic_loss import IGNORE_LABEL


@dataclass
class TrainingTarget:
    """semantic (h, w) int64 channel ids 0..15 or 255; boxes (K, 4) float32; labels (K,) int64; masks (K, h, w);
    draw_seed: the seed of the sample's own random draws (anchor and RoI sampling) in image-wise training
    (EfficientLPT.per_triplet), None where the draws come from the model's generator."""

    semantic: torch.Tensor
    boxes: torch.Tensor
    labels: torch.Tensor
    masks: torch.Tensor
    draw_seed: int | None = None

    @property
    def num_instances(self) -> int:
        return int(self.labels.shape[0])

    def to(self, device: torch.device | str) -> TrainingTarget:
        return TrainingTarget(
            semantic=self.semantic.to(device),
            boxes=self.boxes.to(device),
            labels=self.labels.to(device),
            masks=self.masks.to(device),
            draw_seed=self.draw_seed,
        )

    def instance_targets(self) -> dict[str, torch.Tensor]:
        """The dict the RPN and the cascade take: 'boxes', 'labels', 'masks'."""
        return {"boxes": self.boxes, "labels": self.labels, "masks": self.masks}


def semantic_channels(semantic: np.ndarray, label_space: LabelSpace | None = None) -> np.ndarray:
    """(h, w) class ids 0..C-1 -> int64 channel ids 0..C-2, IGNORE_LABEL where the class is 0 (void). label_space:
    default nuScenes' (challenge ids 0..16)."""
    largest = (label_space if label_space is not None else nuscenes_label_space()).num_classes - 1
    semantic = np.asarray(semantic)
    if semantic.size and (int(semantic.min()) < 0 or int(semantic.max()) > largest):
        raise ValueError(f"semantic labels must be class ids 0..{largest}, "
                         f"got {int(semantic.min())}..{int(semantic.max())}")
    channels = semantic.astype(np.int64) - 1
    channels[channels < 0] = IGNORE_LABEL
    return channels


def fill_mask_gaps(semantic: np.ndarray, instance: np.ndarray, max_gap: int = 1) -> np.ndarray:
    """instance ids with every void pixel (semantic 0: empty or unlabelled) that lies in a run of at most max_gap
    void pixels between two pixels of one instance, in a column (first) or in a row, given to that instance.

    A range image leaves rows and columns without a point inside an object (between the beams, between the
    azimuth steps of the scans); the object's silhouette covers them. A mask head predicting 14 x 14 or 28 x 28
    cells cannot reproduce such a comb, and trained on it learns probabilities near 0.5 that lose the fusion.
    The gaps widen with the input size (2 rows per beam at 64 x 1024, 4 at the native 128 x 2048, 8 once labels
    are grown to 256 x 4096), and so must max_gap (manifests/training.toml, mask_gap). max_gap 0 fills nothing.
    """
    if isinstance(max_gap, bool) or not isinstance(max_gap, int) or max_gap < 0:
        raise ValueError(f"max_gap must be a non-negative integer, got {max_gap!r}")
    filled = np.array(instance, dtype=np.int64)  # a C-ordered copy, written in place
    void = np.ascontiguousarray(semantic == 0)
    _fill_runs(filled, void, max_gap)  # down the columns
    _fill_runs(filled.T, void.T, max_gap)  # along the rows, of what the columns left
    return filled


@njit(cache=True)
def _fill_runs(instance: np.ndarray, void: np.ndarray, max_gap: int) -> None:
    """In place, along axis 0 of instance (L, M): each run of at most max_gap free pixels (void and of no instance)
    between two pixels of one instance joins it. A run is written behind the scan, so it reads only what it started
    with."""
    length, lines = instance.shape
    for j in range(lines):
        last = -1  # position of the last held pixel of this line
        for i in range(length):
            if void[i, j] and instance[i, j] == 0:
                continue
            if last >= 0 and 1 < i - last <= max_gap + 1 and instance[i, j] > 0 and instance[last, j] == instance[i, j]:
                for k in range(last + 1, i):
                    instance[k, j] = instance[i, j]
            last = i


def build_target(semantic: np.ndarray, instance: np.ndarray, *, mask_gap: int = 1,
                 label_space: LabelSpace | None = None) -> TrainingTarget:
    """Targets from a panoptic image at the network input size.

    semantic: (h, w) class ids of label_space (default nuScenes': challenge ids 0..16); instance: (h, w) local
    instance ids (0 = none), as lptpipe.inference.oracle.oracle_image gives them after
    lptpipe.model.preprocess.resize_labels. Ids need not be compact (an instance may vanish in the resize);
    instances come out in ascending id order. Every pixel of an instance must carry the same thing class;
    ValueError otherwise.
    mask_gap: the instance masks also cover the void pixels that fill_mask_gaps(..., max_gap=mask_gap) gives them
    (0: none; the boxes stay the tight boxes of the labelled pixels, which contain those gaps; the semantic target
    keeps them ignored).
    """
    semantic = np.asarray(semantic)
    instance = np.asarray(instance)
    if semantic.ndim != 2 or semantic.shape != instance.shape:
        raise ValueError(f"semantic {semantic.shape} and instance {instance.shape} must be (h, w) of one size")
    if not np.issubdtype(instance.dtype, np.integer) or (instance.size and int(instance.min()) < 0):
        raise ValueError("instance ids must be non-negative integers")
    height, width = semantic.shape
    space = label_space if label_space is not None else nuscenes_label_space()
    channels = semantic_channels(semantic, space)

    flat_instance = instance.reshape(-1).astype(np.int64)
    thing_pixels = np.flatnonzero(flat_instance > 0)
    ids, slot = np.unique(flat_instance[thing_pixels], return_inverse=True)
    count = ids.shape[0]
    classes = semantic.reshape(-1)[thing_pixels].astype(np.int64)
    low = np.full(count, np.iinfo(np.int64).max)
    high = np.full(count, -1, dtype=np.int64)
    np.minimum.at(low, slot, classes)
    np.maximum.at(high, slot, classes)
    mixed = np.flatnonzero(low != high)
    if mixed.size:
        raise ValueError(f"instance {int(ids[mixed[0]])} covers pixels of several classes")
    not_thing = np.flatnonzero(~space.is_thing(low))
    if not_thing.size:
        raise ValueError(f"instance {int(ids[not_thing[0]])} has class {int(low[not_thing[0]])}, not a thing class "
                         f"(1..{space.last_thing})")

    rows, cols = np.divmod(thing_pixels, width)
    box = np.empty((count, 4), dtype=np.int64)
    box[:, 0] = width
    box[:, 1] = height
    box[:, 2:] = -1
    np.minimum.at(box[:, 0], slot, cols)
    np.minimum.at(box[:, 1], slot, rows)
    np.maximum.at(box[:, 2], slot, cols)
    np.maximum.at(box[:, 3], slot, rows)
    box[:, 2:] += 1

    if mask_gap:
        flat_instance = fill_mask_gaps(semantic, instance, mask_gap).reshape(-1)
        thing_pixels = np.flatnonzero(flat_instance > 0)
        slot = np.searchsorted(ids, flat_instance[thing_pixels])
    masks = np.zeros((count, height * width), dtype=bool)
    masks[slot, thing_pixels] = True
    return TrainingTarget(
        semantic=torch.from_numpy(channels),
        boxes=torch.from_numpy(box.astype(np.float32)),
        labels=torch.from_numpy(low - 1),
        masks=torch.from_numpy(masks.reshape(count, height, width)),
    )

"""Training targets from a panoptic image: classes, tight boxes, masks, mask gaps."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lptpipe.model.semantic_loss import IGNORE_LABEL
from lptpipe.model.targets import build_target, fill_mask_gaps

CAR, PEDESTRIAN = 4, 7  # challenge ids


def test_build_target_maps_classes_and_makes_tight_boxes() -> None:
    semantic = np.zeros((4, 6), dtype=np.uint8)
    instance = np.zeros((4, 6), dtype=np.uint16)
    semantic[0, :] = 11  # driveable surface
    semantic[1:3, 1:3] = CAR
    instance[1:3, 1:3] = 5
    semantic[3, 4] = PEDESTRIAN
    instance[3, 4] = 2
    semantic[2, 5] = 16  # vegetation; (3, 0) stays void
    target = build_target(semantic, instance)
    assert target.semantic.dtype == torch.int64
    assert target.semantic[0, 0] == 10 and target.semantic[2, 5] == 15 and target.semantic[1, 1] == CAR - 1
    assert target.semantic[3, 0] == IGNORE_LABEL and target.semantic[3, 4] == PEDESTRIAN - 1
    assert target.labels.tolist() == [PEDESTRIAN - 1, CAR - 1]  # ascending id: 2, then 5
    assert target.boxes.tolist() == [[4, 3, 5, 4], [1, 1, 3, 3]]
    assert target.boxes.dtype == torch.float32 and target.masks.dtype == torch.bool
    assert target.masks.shape == (2, 4, 6)
    assert target.masks[1].sum() == 4 and bool(target.masks[0, 3, 4])
    empty = build_target(semantic * 0 + 11, instance * 0)
    assert empty.boxes.shape == (0, 4) and empty.masks.shape == (0, 4, 6) and empty.num_instances == 0
    mixed = semantic.copy()
    mixed[1, 1] = PEDESTRIAN
    with pytest.raises(ValueError, match="instance 5 covers pixels of several classes"):
        build_target(mixed, instance)
    stuff = semantic.copy()
    stuff[instance == 2] = 13
    with pytest.raises(ValueError, match="instance 2 has class 13, not a thing class"):
        build_target(stuff, instance)


def test_mask_gaps_between_pixels_of_one_instance_are_filled() -> None:
    semantic = np.zeros((5, 5), dtype=np.uint8)
    instance = np.zeros((5, 5), dtype=np.uint16)
    semantic[[0, 2, 4], 1:4] = CAR  # a comb: rows 1 and 3 hold no point
    instance[[0, 2, 4], 1:4] = 6
    semantic[3, 2] = 11  # a road pixel between two car rows stays road
    semantic[2, 0] = 11
    target = build_target(semantic, instance)
    mask = target.masks[0].numpy()
    expected = np.zeros((5, 5), dtype=bool)
    expected[:, 1:4] = True
    expected[3, 2] = False
    np.testing.assert_array_equal(mask, expected)
    assert target.boxes.tolist() == [[1, 0, 4, 5]]
    assert (target.semantic[[1, 3]][:, 1:4] == IGNORE_LABEL).sum() == 5  # the semantic target still ignores them
    raw = build_target(semantic, instance, mask_gap=0)
    assert int(raw.masks[0].sum()) == 9
    np.testing.assert_array_equal(fill_mask_gaps(semantic, instance.astype(np.int64)) == 6, expected)

"""training.mask_gap: how wide a run of void pixels inside an instance its mask target covers.

- runs of up to max_gap void pixels between two pixels of one instance are filled, wider ones, runs broken by a
  labelled pixel and runs between two instances are not;
- on a real synthetic triplet at the native 128 x 2048, where the comb of rows between the beams is wider than
  one pixel, a wider gap covers more of each instance and nothing outside the void pixels;
- the setting is checked, part of a run's identity only where it differs from the 1 of the runs before it,
  and reaches the run's dataset.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_training_run import FAST, TINY, options, write_toml

from lptpipe.errors import ConfigError
from lptpipe.geometry.projection import ProjectionParams
from lptpipe.model.normalisation import Normalisation
from lptpipe.model.preprocess import resize_panoptic
from lptpipe.model.targets import fill_mask_gaps
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.training.config import TrainingConfig, load_training_config
from lptpipe.training.data import TripletDataset, split_samples
from lptpipe.training.resolve import resolve

CAR, PEDESTRIAN, ROAD = 4, 7, 11
NORMALISATION = Normalisation(mean=(10.0, 20.0, 0.0, 0.0, -1.0), std=(8.0, 15.0, 10.0, 10.0, 1.0))


def comb() -> tuple[np.ndarray, np.ndarray]:
    """Column 0: car 3 void 3 car; column 1: car, 4 void, car; column 2: car, void, road, void, car; column 3: car,
    3 void, pedestrian."""
    semantic = np.zeros((6, 4), dtype=np.uint8)
    instance = np.zeros((6, 4), dtype=np.uint16)
    semantic[[0, 4], 0] = CAR
    instance[[0, 4], 0] = 1
    semantic[[0, 5], 1] = CAR
    instance[[0, 5], 1] = 2
    semantic[[0, 4], 2] = CAR
    instance[[0, 4], 2] = 3
    semantic[2, 2] = ROAD
    semantic[0, 3], instance[0, 3] = CAR, 4
    semantic[4, 3], instance[4, 3] = PEDESTRIAN, 5
    return semantic, instance


def test_runs_of_at_most_max_gap_void_pixels_are_filled():
    semantic, instance = comb()
    assert (fill_mask_gaps(semantic, instance, 0) == instance).all()
    assert (fill_mask_gaps(semantic, instance, 2) == instance).all()  # every gap here is 3 or wider
    three = fill_mask_gaps(semantic, instance, 3)
    assert three[:, 0].tolist() == [1, 1, 1, 1, 1, 0]
    assert (three[:, 1:] == instance[:, 1:]).all()  # 4 wide; broken by the road; two instances
    four = fill_mask_gaps(semantic, instance, 4)
    assert four[:, 1].tolist() == [2] * 6
    assert (four[:, 2:] == instance[:, 2:]).all()
    with pytest.raises(ValueError, match="max_gap must be a non-negative integer, got -1"):
        fill_mask_gaps(semantic, instance, -1)


def test_rows_are_filled_after_columns():
    # An L of one instance: the column pass fills (1, 0); the row pass then sees it and fills (1, 1).
    semantic = np.zeros((3, 3), dtype=np.uint8)
    instance = np.zeros((3, 3), dtype=np.uint16)
    for r, c in ((0, 0), (2, 0), (1, 2)):
        semantic[r, c], instance[r, c] = CAR, 9
    filled = fill_mask_gaps(semantic, instance, 1)
    assert filled.tolist() == [[9, 0, 0], [9, 9, 9], [9, 0, 0]]


def test_a_wider_gap_covers_more_of_each_instance_at_the_native_size(mini_reader):
    # The training dataset itself at the native 128 x 2048, a showcase triplet of mini_train.
    projection = ProjectionParams.from_mapping(load_stage_defaults()["project"])
    keys = split_samples(mini_reader, "mini_train")[2:3]
    narrow_set, wide_set = (
        TripletDataset(mini_reader, keys, projection, 3, (128, 2048), normalisation=NORMALISATION, mask_gap=gap)
        for gap in (1, 3)
    )
    (_, narrow), (_, wide) = narrow_set[0], wide_set[0]
    semantic, _ = resize_panoptic(narrow_set.triplet(0)[1], (128, 2048))
    assert narrow.num_instances == wide.num_instances >= 5
    assert (narrow.boxes == wide.boxes).all() and (narrow.labels == wide.labels).all()
    narrow_masks, wide_masks = narrow.masks.numpy(), wide.masks.numpy()
    labelled = semantic > 0
    assert (narrow_masks[:, labelled] == wide_masks[:, labelled]).all()  # only void pixels join
    # Every pixel the narrow gap fills is filled too (the column pass may give a few to another instance).
    narrow_any, wide_any = narrow_masks.any(axis=0), wide_masks.any(axis=0)
    assert (wide_any >= narrow_any).all()
    assert wide_any.sum() > 1.5 * narrow_any.sum()  # twice as many here
    assert (wide_masks.sum(axis=(1, 2)) >= narrow_masks.sum(axis=(1, 2))).mean() > 0.9
    assert (wide.semantic == narrow.semantic).all()  # the semantic target still ignores them


def test_mask_gap_is_a_checked_run_setting(tmp_path, mini_root):
    config = write_toml(TINY.to_dict(), tmp_path / "tiny.toml")
    lite = load_training_config("efficientlpt-lite").to_dict()
    assert lite["mask_gap"] == 1 and load_training_config("efficientlpt-b5").mask_gap == 7
    with pytest.raises(ConfigError, match=r"training\.mask_gap must be a non-negative integer, got 1.5"):
        TrainingConfig.from_dict({**lite, "mask_gap": 1.5})
    older = {k: v for k, v in lite.items() if k != "mask_gap"}
    assert TrainingConfig.from_dict(older) == TrainingConfig.from_dict(lite)  # a run from before the field

    plain, _ = resolve(options(tmp_path / "plain", mini_root, config, iters=2))
    wide, _ = resolve(options(tmp_path / "wide", mini_root, config, iters=2,
                              overrides=(*FAST, "training.mask_gap=3")))
    assert plain.dataset.mask_gap == 1 and wide.dataset.mask_gap == 3
    assert "mask_gap" not in plain.identity["training"]  # the identity of the runs before the field
    assert wide.identity["training"]["mask_gap"] == 3

"""The optional training augmentation: a random heading and a left-right mirror of each triplet's points.

- the transform, on hand-computed points;
- on a real synthetic triplet, a heading of s columns' worth is the range image and labels rolled by s
  columns, and the mirror is them flipped (with x negated);
- the draws are a pure function of (seed, stream position), so a resumed run continues them exactly;
- a run with it on trains on other images than one without, and its resumed run equals an uninterrupted one;
- a run folder from before the option resumes as before.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from test_training_run import FAST, TINY, options, write_toml

from lptpipe.errors import ConfigError
from lptpipe.geometry.projection import point_ranges
from lptpipe.geometry.transforms import transform_points, yaw_mirror_transform
from lptpipe.training.config import TrainingConfig, load_training_config
from lptpipe.training.data import BatchPlan, SampleOrder, ViewAugmentation
from lptpipe.training.loop import TIMING_KEYS, run_training
from lptpipe.training.resolve import TrainOptions, resolve
from lptpipe.training.run_dir import read_log, read_run

AUGMENT = ("training.augment_yaw=true", "training.augment_mirror=true")


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory):
    return write_toml(TINY.to_dict(), tmp_path_factory.mktemp("config") / "tiny.toml")


@pytest.fixture(scope="module")
def dataset(mini_root, tiny_config, tmp_path_factory):
    setup, _ = resolve(options(tmp_path_factory.mktemp("run") / "run", mini_root, tiny_config, iters=2))
    return setup.dataset


def test_transform_on_hand_computed_points():
    points = np.array([[1.0, 0.0, 0.0], [1.0, 2.0, 3.0]])
    quarter = yaw_mirror_transform(math.pi / 2, False)
    np.testing.assert_allclose(transform_points(quarter, points), [[0.0, 1.0, 0.0], [-2.0, 1.0, 3.0]], atol=1e-12)
    np.testing.assert_allclose(transform_points(yaw_mirror_transform(0.0, True), points), [[-1, 0, 0], [-1, 2, 3]])
    # Mirror first, then turn: (1, 2, 3) -> (-1, 2, 3) -> (-2, -1, 3).
    both = transform_points(yaw_mirror_transform(math.pi / 2, True), points)
    np.testing.assert_allclose(both, [[0.0, -1.0, 0.0], [-2.0, -1.0, 3.0]], atol=1e-12)
    np.testing.assert_allclose(point_ranges(both.astype(np.float32)), point_ranges(points.astype(np.float32)))
    np.testing.assert_array_equal(yaw_mirror_transform(0.0, False), np.eye(4))


def test_heading_shifts_columns_and_mirror_flips_them(dataset):
    image, panoptic = dataset.triplet(3)
    width = image.shape[-1]
    assert (image[0] > 0).sum() > 1000
    shift = 37
    # A hair past the exact angle keeps floating-point ties off the column edges.
    turned, turned_panoptic = dataset.triplet(3, yaw_mirror_transform(2 * math.pi * shift / width + 1e-7, False))
    for channel in (0, 1, 4):  # range, intensity, z do not change under a turn about z
        same = np.isclose(np.roll(image[channel], -shift, axis=-1), turned[channel], atol=1e-4)
        assert same.mean() > 0.999, channel
    assert (np.roll(panoptic.semantic, -shift, axis=-1) == turned_panoptic.semantic).mean() > 0.999
    assert (np.roll(panoptic.instance > 0, -shift, axis=-1) == (turned_panoptic.instance > 0)).mean() > 0.999

    mirrored, mirrored_panoptic = dataset.triplet(3, yaw_mirror_transform(0.0, True))
    np.testing.assert_allclose(mirrored[0], image[0][:, ::-1], atol=1e-5)
    np.testing.assert_allclose(mirrored[2], -image[2][:, ::-1], atol=1e-5)  # x, the left-right axis
    np.testing.assert_allclose(mirrored[3], image[3][:, ::-1], atol=1e-5)
    np.testing.assert_array_equal(mirrored_panoptic.semantic, panoptic.semantic[:, ::-1])


def test_draws_are_a_function_of_seed_and_position():
    both = ViewAugmentation(yaw=True, mirror=True, seed=4)
    np.testing.assert_array_equal(both.view(17), ViewAugmentation(True, True, 4).view(17))
    assert not np.array_equal(both.view(17), both.view(18))
    assert not np.array_equal(both.view(17), ViewAugmentation(True, True, 5).view(17))
    assert ViewAugmentation(yaw=False, mirror=False, seed=4).view(17) is None

    views = [both.view(p) for p in range(400)]
    headings = np.array([math.atan2(v[1, 0], v[0, 0] * np.linalg.det(v[:3, :3])) for v in views])
    mirrored = np.array([np.linalg.det(v[:3, :3]) < 0 for v in views])
    assert 0.4 < mirrored.mean() < 0.6
    assert np.histogram(headings, bins=4, range=(-math.pi, math.pi))[0].min() > 70  # uniform over the circle
    # Turning one off keeps the other's draws.
    mirror_only = [ViewAugmentation(yaw=False, mirror=True, seed=4).view(p) for p in range(400)]
    assert [np.linalg.det(v[:3, :3]) < 0 for v in mirror_only] == mirrored.tolist()
    assert all(np.allclose(np.abs(v[:3, :3]), np.eye(3)) for v in mirror_only)


def test_batches_carry_their_stream_positions():
    order = SampleOrder(5, seed=2)
    plan = list(BatchPlan(order, batch_size=3, start=2, stop=4))
    assert [[p for _, p in batch] for batch in plan] == [[6, 7, 8], [9, 10, 11]]
    assert [[i for i, _ in batch] for batch in plan] == [order.batch(2, 3), order.batch(3, 3)]


def test_dataset_item_at_a_position_is_augmented_only_when_on(dataset):
    dataset.normalisation = _some_normalisation()
    try:
        dataset.augmentation = None
        base, _ = dataset[2]
        assert torch.equal(dataset[(2, 9)][0], base)
        dataset.augmentation = ViewAugmentation(yaw=True, mirror=True, seed=0)
        assert torch.equal(dataset[2][0], base)
        assert not torch.equal(dataset[(2, 9)][0], base)
        assert torch.equal(dataset[(2, 9)][0], dataset[(2, 9)][0])
    finally:
        dataset.augmentation = None
        dataset.normalisation = None


def _some_normalisation():
    from lptpipe.model.normalisation import Normalisation

    return Normalisation(mean=(10.0, 20.0, 0.0, 0.0, -1.0), std=(8.0, 15.0, 10.0, 10.0, 1.0))


def test_augmented_run_trains_other_images_and_resumes_exactly(tmp_path, mini_root, tiny_config):
    def entries(run):
        return [{k: v for k, v in e.items() if k not in TIMING_KEYS} for e in read_log(run)]

    plain = tmp_path / "plain"
    run_training(resolve(options(plain, mini_root, tiny_config, iters=4))[0], resume=False)
    reference = tmp_path / "reference"
    run_training(resolve(options(reference, mini_root, tiny_config, iters=4, overrides=FAST + AUGMENT))[0],
                 resume=False)
    assert read_run(reference)["identity"]["training"]["augment_yaw"] is True
    assert "augment_yaw" not in read_run(plain)["identity"]["training"]  # off: the identity of older runs
    assert [e["loss_semantic"] for e in entries(plain)] != [e["loss_semantic"] for e in entries(reference)]

    # Two iterations, then a --resume lengthened to four: the augmentation of iterations 2 and 3 is drawn again.
    run = tmp_path / "run"
    run_training(resolve(options(run, mini_root, tiny_config, iters=2, overrides=FAST + AUGMENT))[0], resume=False)
    setup, resume = resolve(TrainOptions(out=run, resume=True, iters=4, threads=1, progress=False))
    assert resume and setup.dataset.augmentation == ViewAugmentation(True, True, 0)
    run_training(setup, resume=True)
    assert entries(run) == entries(reference)
    final_a, final_b = load_file(str(run / "model.safetensors")), load_file(str(reference / "model.safetensors"))
    assert all(torch.equal(final_a[k], final_b[k]) for k in final_a)


def test_a_run_from_before_the_option_resumes_without_augmentation(tmp_path, mini_root, tiny_config):
    run = tmp_path / "old"
    run_training(resolve(options(run, mini_root, tiny_config, iters=2))[0], resume=False)
    record = json.loads((run / "run.json").read_text())
    for table in (record["training"], record["identity"]["training"]):
        for name in ("augment_yaw", "augment_mirror"):
            table.pop(name, None)
    (run / "run.json").write_text(json.dumps(record))
    setup, resume = resolve(TrainOptions(out=run, resume=True, iters=3, threads=1, progress=False))
    assert resume and not setup.training.augment_yaw and not setup.training.augment_mirror
    assert run_training(setup, resume=True).entries[0]["iteration"] == 2


def test_augmentation_fields_are_checked():
    table = load_training_config("efficientlpt-lite").to_dict()
    assert table["augment_yaw"] is False and table["augment_mirror"] is False  # the paper's protocol has none
    with pytest.raises(ConfigError, match=r"training\.augment_yaw must be true or false, got 'yes'"):
        TrainingConfig.from_dict({**table, "augment_yaw": "yes"})
    older = {k: v for k, v in table.items() if not k.startswith("augment_")}
    assert TrainingConfig.from_dict(older) == TrainingConfig.from_dict(table)

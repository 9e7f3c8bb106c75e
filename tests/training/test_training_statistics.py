"""Normalisation statistics as training computes them: mean and std per channel over valid pixels."""

from __future__ import annotations

import numpy as np
import pytest

from lptpipe.errors import ConfigError
from lptpipe.training.statistics import normalisation_of, statistics_sample


def known_image() -> np.ndarray:
    """A 5 x 2 x 3 range image with three valid pixels; the empty ones hold range -1 and 0 elsewhere."""
    image = np.zeros((5, 2, 3), dtype=np.float32)
    image[0] = -1.0
    for (r, c), values in {(0, 0): (2, 10, 1, 1, 0), (0, 2): (4, 20, 3, -1, 1), (1, 1): (6, 60, -1, 3, 2)}.items():
        image[:, r, c] = values
    return image


def test_hand_checked_image():
    normalisation, info = normalisation_of([known_image()])
    assert info == {"triplets": 1, "pixels": 3}
    # range 2, 4, 6: mean 4, population variance (4 + 0 + 4) / 3; intensity 10, 20, 60: mean 30
    assert normalisation.mean == pytest.approx((4.0, 30.0, 1.0, 1.0, 1.0))
    assert normalisation.std == pytest.approx(
        (np.sqrt(8 / 3), np.sqrt((400 + 100 + 900) / 3), np.sqrt(8 / 3), np.sqrt(8 / 3), np.sqrt(2 / 3))
    )


def test_images_are_pooled_by_pixel_not_averaged_by_image():
    two = np.zeros((5, 1, 2), dtype=np.float32)
    two[:, 0, 0] = (10, 0, 0, 0, 0)
    two[0, 0, 1] = -1.0  # empty
    normalisation, info = normalisation_of([known_image(), two])
    ranges = np.array([2.0, 4.0, 6.0, 10.0])
    assert info == {"triplets": 2, "pixels": 4}
    assert normalisation.mean[0] == pytest.approx(ranges.mean())
    assert normalisation.std[0] == pytest.approx(ranges.std())
    assert normalisation.mean[1] == pytest.approx(np.mean([10, 20, 60, 0]))


def test_random_images_match_numpy():
    rng = np.random.default_rng(3)
    images = []
    for _ in range(6):
        image = rng.normal(30.0, 12.0, size=(5, 8, 16)).astype(np.float32)
        image[0] = np.abs(image[0])
        image[0][rng.random((8, 16)) < 0.4] = -1.0
        images.append(image)
    normalisation, _ = normalisation_of(images)
    pooled = np.concatenate([im[:, im[0] != -1.0] for im in images], axis=1).astype(np.float64)
    np.testing.assert_allclose(normalisation.mean, pooled.mean(axis=1), rtol=1e-10)
    np.testing.assert_allclose(normalisation.std, pooled.std(axis=1), rtol=1e-10)


def test_no_valid_pixel_is_a_clear_error():
    empty = np.zeros((5, 2, 2), dtype=np.float32)
    empty[0] = -1.0
    with pytest.raises(ConfigError, match="over 1 range images"):
        normalisation_of([empty])


def test_sample_is_seeded_sorted_and_without_replacement():
    a = statistics_sample(1000, 50, seed=7)
    assert a == statistics_sample(1000, 50, seed=7)
    assert a != statistics_sample(1000, 50, seed=8)
    assert a == sorted(set(a)) and len(a) == 50 and 0 <= a[0] and a[-1] < 1000
    assert statistics_sample(10, 50, seed=0) == list(range(10))
    with pytest.raises(ConfigError):
        statistics_sample(10, 0, seed=0)

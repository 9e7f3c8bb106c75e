"""Normalisation statistics and the preprocessing between the native range image and the network size."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from lptpipe.errors import ConfigError
from lptpipe.model.normalisation import Normalisation, NormalisationStatistics, normalisation_from_images
from lptpipe.model.preprocess import labels_to_native, nearest_indices, prepare_image, resize_labels, resize_panoptic
from lptpipe.model.targets import build_target

CAR, PEDESTRIAN = 4, 7  # challenge ids


def test_normalisation_statistics_over_valid_pixels_only(mini_samples) -> None:
    images = [image for image, _ in mini_samples[:3]]
    norm = normalisation_from_images(images)
    valid = np.concatenate([im[:, im[0] >= 0] for im in images], axis=1).astype(np.float64)
    np.testing.assert_allclose(norm.mean, valid.mean(axis=1), rtol=1e-9)
    np.testing.assert_allclose(norm.std, valid.std(axis=1), rtol=1e-6)
    assert norm.range_mean > 1.0  # the -1 of empty pixels is not averaged in
    # Grouping does not matter, and the dict form round-trips.
    stats = NormalisationStatistics()
    for image in reversed(images):
        stats.add(image)
    np.testing.assert_allclose(stats.compute().mean, norm.mean, rtol=1e-12)
    assert Normalisation.from_dict(json.loads(json.dumps(norm.to_dict()))) == norm
    with pytest.raises(ConfigError, match="stds positive"):
        Normalisation((0, 0, 0, 0, 0), (1, 1, 0, 1, 1))
    with pytest.raises(ConfigError, match="5 means"):
        Normalisation((0, 0), (1, 1))
    with pytest.raises(ConfigError, match="exactly the fields"):
        Normalisation.from_dict({"mean": [0] * 5})


def test_prepare_image_normalises_valid_pixels_and_zeroes_empty_ones() -> None:
    norm = Normalisation((10.0, 20.0, 0.0, 1.0, -1.0), (5.0, 10.0, 2.0, 4.0, 0.5))
    image = np.zeros((5, 4, 8), dtype=np.float32)
    image[0] = -1.0  # empty
    image[:, 1, 2] = [15.0, 40.0, 2.0, 5.0, -2.0]
    out = prepare_image(image, norm, (4, 8))
    assert out.dtype == torch.float32 and out.shape == (5, 4, 8)
    torch.testing.assert_close(out[:, 1, 2], torch.tensor([1.0, 2.0, 1.0, 1.0, -2.0]))
    assert int((out != 0).any(0).sum()) == 1
    # A uniform valid image stays uniform through the bilinear resize, up or down.
    flat = np.stack([np.full((6, 10), v, np.float32) for v in (20.0, 30.0, 2.0, 3.0, 0.0)])
    for size in ((3, 5), (12, 40), (7, 13)):
        resized = prepare_image(flat, norm, size)
        assert resized.shape == (5, *size)
        torch.testing.assert_close(resized, resized[:, :1, :1].expand(5, *size).contiguous())
    # Bilinear, align_corners=False: halving averages 2 x 2 blocks.
    ramp = np.stack([np.arange(8, dtype=np.float32).reshape(2, 4) + 10] * 5)
    halved = prepare_image(ramp, Normalisation((0,) * 5, (1,) * 5), (1, 2))
    torch.testing.assert_close(halved[0], torch.tensor([[12.5, 14.5]]))
    with pytest.raises(ValueError, match="not finite"):
        bad = flat.copy()
        bad[1, 0, 0] = np.nan
        prepare_image(bad, norm, (6, 10))
    with pytest.raises(ValueError, match=r"\(5, H, W\)"):
        prepare_image(flat[:4], norm, (6, 10))


def test_label_resizing_is_nearest_at_pixel_centres_and_inverts_integer_upsampling() -> None:
    np.testing.assert_array_equal(nearest_indices(4, 2), [1, 3])  # centres 1 and 3 of 0..3
    np.testing.assert_array_equal(nearest_indices(2, 4), [0, 0, 1, 1])
    np.testing.assert_array_equal(nearest_indices(3, 2), [0, 2])
    labels = np.arange(32, dtype=np.uint16).reshape(4, 8)
    small = resize_labels(labels, (2, 4))
    assert small.dtype == np.uint16
    np.testing.assert_array_equal(small, labels[1::2, 1::2])
    rng = np.random.default_rng(0)
    coarse = rng.integers(0, 17, (16, 64)).astype(np.uint8)
    native = labels_to_native(coarse, (64, 256))
    np.testing.assert_array_equal(native, np.repeat(np.repeat(coarse, 4, 0), 4, 1))
    np.testing.assert_array_equal(resize_labels(native, (16, 64)), coarse)
    stacked = resize_labels(np.stack([labels, labels + 1]), (2, 4))
    np.testing.assert_array_equal(stacked[1], small + 1)
    with pytest.raises(ValueError, match="integer dtype"):
        resize_labels(labels.astype(np.float32), (2, 4))


def test_shrinking_with_a_valid_mask_prefers_labelled_pixels_of_each_footprint() -> None:
    semantic = np.zeros((4, 6), dtype=np.uint8)
    instance = np.zeros((4, 6), dtype=np.uint16)
    semantic[0, 0], instance[0, 0] = CAR, 3  # block (0, 0): only its far corner is labelled
    semantic[1, 3] = 11  # block (0, 1): its nearest pixel (1, 3) is labelled and wins over (0, 2)
    semantic[0, 2], instance[0, 2] = PEDESTRIAN, 1
    semantic[2:4, 4:6] = 13  # block (1, 2): all labelled; the nearest pixel (3, 5) wins
    semantic[3, 5] = 14
    labelled = semantic > 0
    small_semantic = resize_labels(semantic, (2, 3), valid=labelled)
    small_instance = resize_labels(instance, (2, 3), valid=labelled)
    np.testing.assert_array_equal(small_semantic, [[CAR, 11, 0], [0, 0, 14]])
    np.testing.assert_array_equal(small_instance, [[3, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(resize_labels(semantic, (2, 3)), semantic[1::2, 1::2])  # plain nearest
    # Growing reads one pixel per footprint: valid changes nothing.
    np.testing.assert_array_equal(resize_labels(semantic, (8, 12), valid=labelled), resize_labels(semantic, (8, 12)))
    with pytest.raises(ValueError, match=r"valid must be \(4, 6\)"):
        resize_labels(semantic, (2, 3), valid=labelled[:2])


def test_shrinking_a_real_triplet_keeps_a_label_wherever_its_block_has_one(mini_samples) -> None:
    _, panoptic = mini_samples[2]
    labelled = panoptic.semantic > 0
    h, w = labelled.shape[0] // 2, labelled.shape[1] // 2
    small = resize_labels(panoptic.semantic, (h, w), valid=labelled)
    any_in_block = labelled.reshape(h, 2, w, 2).any(axis=(1, 3))
    np.testing.assert_array_equal(small > 0, any_in_block)
    assert (small > 0).mean() > 1.5 * (resize_labels(panoptic.semantic, (h, w)) > 0).mean()
    # Each output label is one of its block's labels.
    blocks = panoptic.semantic.reshape(h, 2, w, 2).transpose(0, 2, 1, 3).reshape(h, w, 4)
    assert (blocks == small[..., None]).any(axis=-1).all()
    # resize_panoptic reads the same pixel for both maps: every thing pixel keeps its instance.
    semantic, instance = resize_panoptic(panoptic, (h, w))
    np.testing.assert_array_equal(semantic, small)
    thing = (semantic >= 1) & (semantic <= 10)
    np.testing.assert_array_equal(thing, instance > 0)
    build_target(semantic, instance)  # one class per instance, or it raises

"""KNN back-projection: hand-computed votes on tiny images, each tie rule, the cutoff, hidden points,
void winning, image borders, and identity with the unfold-based torch reference."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
import reference_geometry as ref

from lptpipe.config_files import load_config_file
from lptpipe.errors import ConfigError
from lptpipe.geometry.knn import inverse_gaussian_weights, knn_vote
from lptpipe.geometry.projection import ProjectionParams, project_points

# A 3 x 3 scene around the centre pixel. With window 3 and sigma 1 the weights 1 - G are 0.796 (centre),
# 0.876 (edges) and 0.925 (corners), so for a point at 10 m in the centre pixel:
#   d = [[0.000 (1), 0.175 (2), 18.50 (3)],
#        [0.088 (2), 0.000 (1), 0.263 (2)],
#        [inf   (0), 16.65 (3), 0.046 (2)]]      (label in brackets; the bottom-left pixel is empty)
RANGES_3X3 = np.array([[10.0, 10.2, 30.0], [10.1, 10.0, 10.3], [-1.0, 29.0, 10.05]], np.float32)
LABELS_3X3 = np.array([[1, 2, 3], [2, 1, 2], [0, 3, 2]], np.int32)


def _vote_centre(range_img, label_img, point_range, **kwargs):
    """knn_vote and the reference for one point in the centre pixel of a 3 x 3 image; both must agree."""
    rows, cols = np.array([1], np.int32), np.array([1], np.int32)
    ranges = np.array([point_range], np.float32)
    kwargs.setdefault("window", 3)
    ours = knn_vote(range_img, label_img, rows, cols, ranges, **kwargs)
    theirs = ref.reference_knn_vote(range_img, label_img, rows, cols, ranges, **kwargs)
    assert ours.dtype == np.int32
    np.testing.assert_array_equal(ours, theirs)
    return int(ours[0])


def test_gaussian_weights():
    weights = inverse_gaussian_weights(3, 1.0)
    assert weights.dtype == np.float32 and weights.shape == (9,)
    np.testing.assert_allclose(weights[[0, 1, 4]], [0.92488639, 0.8761586, 0.79582004], rtol=1e-6)
    assert (1.0 - weights.astype(np.float64)).sum() == pytest.approx(1.0, abs=1e-6)
    for window, sigma in ((1, 1.0), (3, 0.5), (5, 1.0), (5, 3.0), (7, 2.0)):
        np.testing.assert_array_equal(
            inverse_gaussian_weights(window, sigma), ref.reference_inverse_gaussian(window, sigma).numpy()
        )


def test_known_vote_on_a_3x3_image():
    # k = 5 takes d 0 (1), 0 (1), 0.046 (2), 0.088 (2), 0.175 (2): label 2 wins 3 to 2
    assert _vote_centre(RANGES_3X3, LABELS_3X3, 10.0, k=5) == 2
    # k = 3 takes 0 (1), 0 (1), 0.046 (2): label 1
    assert _vote_centre(RANGES_3X3, LABELS_3X3, 10.0, k=3) == 1
    # k = 9: the two far pixels (3) and the empty one are beyond the cutoff; 2 wins 4 to 2
    assert _vote_centre(RANGES_3X3, LABELS_3X3, 10.0, k=9) == 2


def test_neighbours_beyond_the_cutoff_do_not_vote():
    # cutoff 0.05 m keeps d 0 (1), 0 (1), 0.046 (2): label 1 even with k = 5
    assert _vote_centre(RANGES_3X3, LABELS_3X3, 10.0, k=5, cutoff=0.05) == 1
    # cutoff 0: only the exact-range neighbours vote
    assert _vote_centre(RANGES_3X3, LABELS_3X3, 10.0, k=9, cutoff=0.0) == 1
    # a point far from everything keeps the label of its own pixel (the centre always votes with d = 0)
    assert _vote_centre(RANGES_3X3, LABELS_3X3, 50.0, k=9) == 1
    # two far neighbours at 30 and 29 m become valid for a point at 29.5 m (d 0.46 and 0.44) and win 2 to 1
    assert _vote_centre(RANGES_3X3, LABELS_3X3, 29.5, k=9) == 3


def test_a_hidden_point_recovers_its_label():
    # The centre pixel shows a closer object (5 m, label 1); a point behind it at 20 m is surrounded by
    # a wall at 20 m (label 4). Replacing the centre range by the point's own range lets the wall vote.
    range_img = np.full((3, 3), 20.0, np.float32)
    range_img[1, 1] = 5.0
    label_img = np.full((3, 3), 4, np.int32)
    label_img[1, 1] = 1
    assert _vote_centre(range_img, label_img, 20.0, k=5) == 4
    assert _vote_centre(range_img, label_img, 5.0, k=5) == 1  # the point the pixel shows keeps its label


def test_void_can_win():
    # Four void neighbours at the point's range outvote its own pixel's label 5 (RangeNet++ would skip 0).
    range_img = np.full((3, 3), 8.0, np.float32)
    label_img = np.zeros((3, 3), np.int32)
    label_img[1, 1] = 5
    assert _vote_centre(range_img, label_img, 8.0, k=5) == 0


def test_distance_ties_keep_window_order_and_vote_ties_go_to_the_lowest_label():
    range_img = np.full((3, 3), 10.0, np.float32)  # every d is 0: a nine-way distance tie
    label_img = np.array([[7, 7, 7], [4, 4, 4], [4, 4, 4]], np.int32)
    # the first k in row-major window order are the top row: 7 wins although 4 fills the window
    assert _vote_centre(range_img, label_img, 10.0, k=3) == 7
    # top row + the first of the middle row: 7 by 3 to 1
    assert _vote_centre(range_img, label_img, 10.0, k=4) == 7
    label_img = np.array([[9, 3, 9], [3, 6, 6], [6, 6, 6]], np.int32)
    # k = 4 takes 9, 3, 9, 3: a 2-2 tie between 9 and 3 goes to 3
    assert _vote_centre(range_img, label_img, 10.0, k=4) == 3
    # k = 6 takes 9, 3, 9, 3, 6, 6: a three-way tie goes to 3
    assert _vote_centre(range_img, label_img, 10.0, k=6) == 3


def test_an_insertion_keeps_equal_distances_in_window_order():
    # For a point at 10 m: d = [[0.462 (1), 0.876 (1), 1.387 (3)],
    #                           [0.876 (3), 0      (2), 0.876 (3)],
    #                           [0.462 (4), 0      (4), 0.925 (4)]]
    # The 3 smallest are the centre (2), the bottom edge (4, inserted last of the three) and the first of
    # the two equal corners in window order, top-left (1): a 1-1-1 tie that goes to 1. Letting the
    # bottom-left corner (4) overtake it would give 4 by 2 votes.
    range_img = np.array([[10.5, 11.0, 11.5], [11.0, 11.0, 11.0], [10.5, 10.0, 11.0]], np.float32)
    label_img = np.array([[1, 1, 3], [3, 2, 3], [4, 4, 4]], np.int32)
    assert _vote_centre(range_img, label_img, 10.0, k=3) == 1


def test_pixels_outside_the_image_and_empty_pixels_never_vote():
    # A point in the corner pixel of a 2 x 2 image of close returns (0.5 m). With RangeNet's zero padding
    # the 5 outside pixels would have range 0 (d < 0.5 m) and vote for label 0; here they count as +inf.
    range_img = np.full((2, 2), 0.5, np.float32)
    label_img = np.full((2, 2), 3, np.int32)
    rows, cols, ranges = np.array([0], np.int32), np.array([0], np.int32), np.array([0.5], np.float32)
    for function in (knn_vote, ref.reference_knn_vote):
        assert function(range_img, label_img, rows, cols, ranges, window=3, k=9).tolist() == [3]
    # Empty pixels (range -1) with a void label around a point of label 2: they do not vote either.
    range_img = np.full((3, 3), -1.0, np.float32)
    range_img[1, 1] = 12.0
    label_img = np.zeros((3, 3), np.int32)
    label_img[1, 1] = 2
    assert _vote_centre(range_img, label_img, 12.0, k=9) == 2


def test_points_without_a_pixel_get_void():
    rows = np.array([1, -1, 0], np.int32)
    cols = np.array([1, -1, 2], np.int32)
    ranges = np.array([10.0, np.nan, 30.0], np.float32)
    out = knn_vote(RANGES_3X3, LABELS_3X3, rows, cols, ranges, window=3, k=5)
    assert out.tolist() == [2, 0, 3]
    theirs = ref.reference_knn_vote(RANGES_3X3, LABELS_3X3, rows, cols, ranges, window=3, k=5)
    np.testing.assert_array_equal(out, theirs)


def test_the_stage_section_passes_as_keywords():
    # The backproject stage calls knn_vote(..., **section); the function's own defaults are RangeNet++'s.
    section = load_config_file("stages.toml")["backproject"]
    parameters = inspect.signature(knn_vote).parameters
    assert set(section) <= {name for name, p in parameters.items() if p.kind is p.KEYWORD_ONLY}
    assert {name: parameters[name].default for name in ("window", "k", "cutoff", "sigma")} == {
        "window": 5, "k": 5, "cutoff": 1.0, "sigma": 1.0
    }
    rows, cols, ranges = np.array([1], np.int32), np.array([1], np.int32), np.array([10.0], np.float32)
    assert knn_vote(RANGES_3X3, LABELS_3X3, rows, cols, ranges, **section).shape == (1,)


def test_bad_parameters_and_inputs():
    rows, cols, ranges = np.array([1], np.int32), np.array([1], np.int32), np.array([10.0], np.float32)
    for bad, match in (
        ({"window": 4}, "window"),
        ({"window": 0}, "window"),
        ({"window": 3, "k": 10}, r"backproject\.k"),
        ({"k": 0}, r"backproject\.k"),
        ({"cutoff": -0.1}, "cutoff"),
        ({"sigma": 0.0}, "sigma"),
    ):
        with pytest.raises(ConfigError, match=match):
            knn_vote(RANGES_3X3, LABELS_3X3, rows, cols, ranges, **bad)
    with pytest.raises(ValueError, match="one shape"):
        knn_vote(RANGES_3X3, LABELS_3X3[:2], rows, cols, ranges)
    with pytest.raises(ValueError, match="num_labels"):
        knn_vote(RANGES_3X3, LABELS_3X3, rows, cols, ranges, num_labels=3)
    with pytest.raises(ValueError, match=">= 0"):
        knn_vote(RANGES_3X3, -LABELS_3X3, rows, cols, ranges)
    with pytest.raises(ValueError, match="outside"):
        knn_vote(RANGES_3X3, LABELS_3X3, np.array([3], np.int32), cols, ranges)
    with pytest.raises(ValueError, match="range is nan"):
        knn_vote(RANGES_3X3, LABELS_3X3, rows, cols, np.array([np.nan], np.float32))
    with pytest.raises(ValueError, match="shape"):
        knn_vote(RANGES_3X3, LABELS_3X3, rows, cols, np.array([1.0, 2.0], np.float32))


# ------------------------------------------------------------------------------------------------
# Identity with the reference


def _random_scene(seed: int, height: int = 16, width: int = 64, points: int = 3000):
    """Ranges quantised to 5 cm (many exact distance ties), 20 % empty pixels, blobs of labels, and
    points near, on and far from their pixel's range, some without a pixel."""
    rng = np.random.default_rng(seed)
    range_img = np.round(rng.uniform(1.0, 6.0, size=(height, width)) * 20) / 20
    range_img[rng.random((height, width)) < 0.2] = -1.0
    label_img = rng.integers(0, 6, size=(height // 2, width // 4)).repeat(2, axis=0).repeat(4, axis=1)
    noise = rng.integers(0, 12, size=(height, width)) == 0
    label_img[noise] = rng.integers(0, 6, size=int(noise.sum()))
    rows = rng.integers(0, height, size=points).astype(np.int32)
    cols = rng.integers(0, width, size=points).astype(np.int32)
    ranges = (np.round(rng.uniform(1.0, 6.0, size=points) * 20) / 20).astype(np.float32)
    on_pixel = rng.random(points) < 0.4
    ranges[on_pixel] = np.abs(range_img[rows[on_pixel], cols[on_pixel]])
    no_pixel = rng.random(points) < 0.03
    rows[no_pixel] = -1
    cols[no_pixel] = -1
    return range_img.astype(np.float32), label_img.astype(np.int32), rows, cols, ranges


@pytest.mark.parametrize(
    ("window", "k", "cutoff", "sigma"),
    [(5, 5, 1.0, 1.0), (3, 1, 0.5, 1.0), (3, 9, 2.0, 0.5), (5, 7, 0.3, 3.0), (7, 5, 1.0, 2.0), (1, 1, 1.0, 1.0)],
)
@pytest.mark.parametrize("seed", [0, 1])
def test_identical_to_the_reference_on_random_images(seed, window, k, cutoff, sigma):
    range_img, label_img, rows, cols, ranges = _random_scene(seed)
    kwargs = {"window": window, "k": k, "cutoff": cutoff, "sigma": sigma}
    ours = knn_vote(range_img, label_img, rows, cols, ranges, **kwargs)
    theirs = ref.reference_knn_vote(range_img, label_img, rows, cols, ranges, **kwargs)
    np.testing.assert_array_equal(ours, theirs)
    if window > 1:
        # the case is not trivial: many points take a label other than their own pixel's
        has_pixel = rows >= 0
        changed = (ours[has_pixel] != label_img[rows[has_pixel], cols[has_pixel]]).mean()
        assert changed > (0.01 if k == 1 else 0.05)


@pytest.mark.parametrize("seed", [0, 1])
def test_identical_to_the_reference_on_procedural_triplets(seed):
    # Three procedural HDL-32E scans of a street merged in the current frame (about 100k points), projected
    # with the stage defaults, the ground truth ids rasterised as the label image.
    points, labels = ref.procedural_triplet(seed)
    params = ProjectionParams.from_mapping(load_config_file("stages.toml")["project"])
    projection = project_points(points, None, params)
    label_img = np.where(projection.mask, labels[np.maximum(projection.pixel_point, 0)], 0).astype(np.int32)
    section = load_config_file("stages.toml")["backproject"]
    ours = knn_vote(projection.image[0], label_img, projection.rows, projection.cols, projection.ranges, **section)
    theirs = ref.reference_knn_vote(
        projection.image[0], label_img, projection.rows, projection.cols, projection.ranges, **section
    )
    np.testing.assert_array_equal(ours, theirs)
    # and it does its job: the hidden points of the older scans get their true label back
    hidden = ~projection.kept
    assert hidden.mean() > 0.2
    assert (ours == labels).mean() > 0.95
    assert (ours[hidden] == labels[hidden]).mean() > 0.93
    pixel_label = label_img[projection.rows, projection.cols]  # what a plain per-pixel lookup would give
    knn_errors = (ours[hidden] != labels[hidden]).mean()
    assert knn_errors < 0.8 * (pixel_label[hidden] != labels[hidden]).mean()


def test_identical_to_the_reference_on_a_synthetic_triplet(mini_reader):
    # A keyframe triplet of the synthetic mini dataset (real Panoptic nuScenes ids, made compact), projected
    # with the stage defaults; the label image is the ground truth of each pixel's point.
    points, valid, labels, member = ref.synthetic_triplet(mini_reader, mini_reader.scene_names[0], keyframe=2)
    params = ProjectionParams.from_mapping(load_config_file("stages.toml")["project"])
    projection = project_points(points, valid, params)
    label_img = np.where(projection.mask, labels[np.maximum(projection.pixel_point, 0)], 0).astype(np.int32)
    section = load_config_file("stages.toml")["backproject"]
    inputs = (projection.image[0], label_img, projection.rows, projection.cols, projection.ranges)
    ours = knn_vote(*inputs, **section)
    np.testing.assert_array_equal(ours, ref.reference_knn_vote(*inputs, **section))
    assert len(np.unique(labels)) > 20  # stuff classes and many instances
    hidden = valid & ~projection.kept
    assert (member[hidden] < 2).mean() > 0.7  # mostly points of the older scans
    pixel_label = label_img[projection.rows, projection.cols]
    assert (ours[valid] == labels[valid]).mean() > 0.9
    assert (ours[hidden] != labels[hidden]).mean() < 0.8 * (pixel_label[hidden] != labels[hidden]).mean()

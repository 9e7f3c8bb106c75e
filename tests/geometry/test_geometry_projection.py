"""Spherical projection: hand-computed pixels, the closest-point rule, invalid points, the image layout,
properties on random clouds, and identity with the sort-based RangeNet++-style reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import reference_geometry as ref

from lptpipe.config_files import load_config_file
from lptpipe.errors import ConfigError
from lptpipe.geometry.projection import (
    CHANNELS,
    ProjectionParams,
    closest_point_image,
    pixel_coordinates,
    pixel_mask,
    point_angles,
    point_ranges,
    project_points,
    range_image,
)

# 10 degrees per row from +10 down to -30, 60 degrees per column with forward at the left edge of col 3.
# Test directions stay off the pixel borders, where float32 rounding decides.
SMALL = ProjectionParams(height=4, width=6, fov_up_deg=10.0, fov_down_deg=-30.0)
# The stage defaults, and the same field of view with one row per HDL-32E beam.
STAGE = ProjectionParams.from_mapping(load_config_file("stages.toml")["project"])
ONE_ROW_PER_BEAM = ProjectionParams(32, STAGE.width, STAGE.fov_up_deg, STAGE.fov_down_deg)


def _direction(azimuth_deg: float, elevation_deg: float, distance: float = 10.0) -> list[float]:
    """A point in the LIDAR_TOP frame: azimuth clockwise from forward (+y), towards the right (+x)."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return [distance * math.cos(e) * math.sin(a), distance * math.cos(e) * math.cos(a), distance * math.sin(e)]


def _cloud(xyz, intensity=None) -> np.ndarray:
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
    intensity = np.arange(xyz.shape[0], dtype=np.float32) if intensity is None else np.asarray(intensity, np.float32)
    return np.column_stack([xyz, intensity, np.zeros(xyz.shape[0], np.float32)])


def _pixels(xyz, params: ProjectionParams = SMALL, valid=None):
    return pixel_coordinates(np.asarray(xyz, np.float32), params.height, params.width,
                             params.fov_up_deg, params.fov_down_deg, valid)


# ------------------------------------------------------------------------------------------------
# Hand-computed cases


def test_pixel_coordinates_of_known_directions():
    # (azimuth, elevation) -> (row, col): row = floor((10 - e) / 40 * 4), col = floor((a / 180 + 1) / 2 * 6)
    cases = [
        ((0.0, -2.0), (1, 3)),  # forward: row floor(1.2), col exactly 3
        ((90.0, 5.0), (0, 4)),  # right, 5 degrees up: row floor(0.5), col floor(4.5)
        ((-90.0, -5.0), (1, 1)),  # left: row floor(1.5), col floor(1.5)
        ((30.0, -15.0), (2, 3)),  # col floor(3.5), row floor(2.5)
        ((100.0, -25.0), (3, 4)),  # col floor(4.67), row floor(3.5)
        ((-100.0, -12.0), (2, 1)),  # col floor(1.33), row floor(2.2)
        ((-179.9, 3.0), (0, 0)),  # just left of straight behind: the left edge
        ((179.9, -3.0), (1, 5)),  # just right of straight behind: the right edge
        ((0.0, 45.0), (0, 3)),  # above the field of view: clamped into the top row
        ((0.0, -60.0), (3, 3)),  # below it: the bottom row
    ]
    xyz = [_direction(a, e) for (a, e), _ in cases]
    rows, cols = _pixels(xyz)
    assert rows.dtype == np.int32 and cols.dtype == np.int32
    assert list(zip(rows.tolist(), cols.tolist(), strict=True)) == [rc for _, rc in cases]


def test_forward_is_plus_y_and_the_right_is_plus_x():
    rows, cols = _pixels([[0.0, 10.0, -1.0], [10.0, 0.0, -1.0], [-10.0, 0.0, -1.0], [0.0, -10.0, -1.0]])
    assert rows.tolist() == [1, 1, 1, 1]
    assert cols.tolist() == [3, 4, 1, 5]  # exactly behind (x = +0) has azimuth +pi, clamped to the last column


def test_hdl32e_beams_fall_in_rows_of_their_own_with_the_stage_field_of_view():
    elevations = np.linspace(-30.67, 10.67, 32)
    xyz = [_direction(17.0, e, 20.0) for e in elevations]
    rows, _ = _pixels(xyz, ONE_ROW_PER_BEAM)
    assert rows.tolist() == list(range(31, -1, -1))  # bottom beam in the last row, top beam in row 0
    rows, _ = _pixels(xyz, STAGE)
    assert (np.diff(rows) < 0).all() and rows[0] < STAGE.height and rows[-1] >= 0


def test_point_ranges_and_angles():
    xyz = np.array([[3.0, 4.0, 12.0], [0.0, 0.0, 0.0], [0.0, -2.0, 0.0]], np.float32)
    assert point_ranges(xyz).tolist() == [13.0, 0.0, 2.0]
    assert point_ranges(xyz).dtype == np.float32
    pitch, azimuth = point_angles(xyz)
    np.testing.assert_allclose(pitch, [math.atan2(12, 5), 0.0, 0.0], rtol=1e-6)
    np.testing.assert_allclose(azimuth, [math.atan2(3, 4), 0.0, math.pi], rtol=1e-6)


def test_two_points_in_one_pixel_keep_the_closest_in_either_order():
    near, far = _direction(10.0, -5.0, 5.0), _direction(10.0, -5.0, 12.0)
    for xyz, expected in (([far, near], 1), ([near, far], 0)):
        projection = project_points(_cloud(xyz), None, SMALL)
        assert projection.rows.tolist() == [1, 1] and projection.cols.tolist() == [3, 3]
        assert projection.pixel_point[1, 3] == expected
        assert projection.kept.tolist() == [expected == 0, expected == 1]
        assert np.count_nonzero(projection.pixel_point >= 0) == 1


def test_an_exact_range_tie_goes_to_the_lower_index():
    # In the middle of a pixel: SMALL's rows and columns end at multiples of 10 and 60 degrees, where the
    # float32 rounding of the direction at two distances may fall on either side (as it did with libm's
    # atan2f on an AVX2-only machine, at -60 / -20 degrees).
    same = _direction(-75.0, -15.0, 7.0)
    xyz = [_direction(-75.0, -15.0, 9.0), same, same, same]
    projection = project_points(_cloud(xyz), None, SMALL)
    assert len(set(zip(projection.rows.tolist(), projection.cols.tolist(), strict=True))) == 1
    assert projection.kept.tolist() == [False, True, False, False]
    # closest_point_image alone, with ties only
    pixel_point, kept = closest_point_image(
        np.array([2, 2, 2]), np.array([3, 3, 3]), np.array([4.0, 4.0, 4.0], np.float32), np.ones(3, bool), 4, 6
    )
    assert pixel_point[2, 3] == 0 and kept.tolist() == [True, False, False]


def test_invalid_points_get_minus_one_and_are_never_written():
    xyz = [
        _direction(0.0, -2.0, 8.0),  # 0: valid, pixel (1, 3)
        _direction(0.0, -2.0, 2.0),  # 1: closer, same pixel, but marked invalid
        [np.nan, 1.0, 1.0],  # 2: NaN coordinate, marked valid: treated as invalid
        [1e20, 1.0, 1.0],  # 3: finite, but its squared range overflows float32
        _direction(100.0, -2.0, 3.0),  # 4: valid, pixel (1, 4)
    ]
    valid = np.array([True, False, True, True, True])
    projection = project_points(_cloud(xyz), valid, SMALL)
    assert projection.rows.tolist() == [1, -1, -1, -1, 1]
    assert projection.cols.tolist() == [3, -1, -1, -1, 4]
    assert projection.kept.tolist() == [True, False, False, False, True]
    assert sorted(projection.pixel_point[projection.pixel_point >= 0].tolist()) == [0, 4]
    assert projection.image[0, 1, 3] == pytest.approx(8.0)
    rows, cols = _pixels(xyz, valid=valid)
    assert rows.tolist() == projection.rows.tolist() and cols.tolist() == projection.cols.tolist()


def test_closest_point_image_rejects_valid_points_outside_the_image():
    with pytest.raises(ValueError, match="point 1 is marked valid"):
        closest_point_image(np.array([0, 4]), np.array([0, 0]), np.ones(2, np.float32), np.ones(2, bool), 4, 6)
    # the same point is fine when invalid
    pixel_point, kept = closest_point_image(
        np.array([0, -1]), np.array([0, -1]), np.ones(2, np.float32), np.array([True, False]), 4, 6
    )
    assert pixel_point[0, 0] == 0 and kept.tolist() == [True, False]


def test_range_image_channels_and_empty_pixels():
    xyz = [_direction(0.0, -2.0, 8.0), _direction(100.0, -25.0, 3.0)]
    points = _cloud(xyz, intensity=[17.0, 250.0])
    projection = project_points(points, None, SMALL)
    image = projection.image
    assert CHANNELS == ("range", "intensity", "x", "y", "z")
    assert image.shape == (5, 4, 6) and image.dtype == np.float32
    np.testing.assert_array_equal(image[:, 1, 3], [point_ranges(points)[0], 17.0, *points[0, :3]])
    np.testing.assert_array_equal(image[:, 3, 4], [point_ranges(points)[1], 250.0, *points[1, :3]])
    empty = ~projection.mask
    assert empty.sum() == 22
    assert (image[0][empty] == -1.0).all()
    assert (image[1:, empty] == 0.0).all()
    np.testing.assert_array_equal(range_image(points, projection.pixel_point), image)
    np.testing.assert_array_equal(pixel_mask(projection.pixel_point), projection.pixel_point >= 0)


def test_point_index_zero_counts_in_the_mask():
    projection = project_points(_cloud([_direction(0.0, -2.0)]), None, SMALL)
    assert projection.pixel_point[1, 3] == 0 and projection.mask[1, 3]


def test_projection_params_from_the_stage_manifest_and_bad_values():
    section = load_config_file("stages.toml")["project"]
    assert (STAGE.height, STAGE.width, STAGE.fov_up_deg) == (section["height"], section["width"], section["fov_up_deg"])
    with pytest.raises(ConfigError, match="unknown \\[project\\] parameter"):
        ProjectionParams.from_mapping({**section, "heigth": 32})
    with pytest.raises(ConfigError, match="missing"):
        ProjectionParams.from_mapping({"height": 32})
    with pytest.raises(ConfigError, match="fov_up_deg"):
        ProjectionParams(32, 1024, -31.0, 11.0)
    with pytest.raises(ConfigError, match=r"project\.width"):
        ProjectionParams(32, 0, 10.0, -30.0)
    with pytest.raises(ConfigError, match=r"project\.height"):
        ProjectionParams(32.5, 1024, 10.0, -30.0)


# ------------------------------------------------------------------------------------------------
# Properties on seeded random clouds


def _random_cloud(seed: int, n: int = 6000) -> tuple[np.ndarray, np.ndarray]:
    """Directions over the whole sphere (many outside the field of view), many exact duplicates
    (range ties), a few NaN and infinite points and points marked invalid."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(n, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    xyz = direction * rng.uniform(0.5, 60.0, size=(n, 1))
    dup = rng.integers(0, n, size=n // 5)
    xyz[rng.integers(0, n, size=n // 5)] = xyz[dup]
    xyz[rng.integers(0, n, size=10)] = np.nan
    xyz[rng.integers(0, n, size=5), 2] = -np.inf
    points = _cloud(xyz, rng.integers(0, 256, size=n))
    valid = rng.random(n) > 0.05
    return points, valid


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_properties_on_random_clouds(seed):
    points, valid = _random_cloud(seed)
    params = ProjectionParams(height=8, width=32, fov_up_deg=10.0, fov_down_deg=-30.0)
    projection = project_points(points, valid, params)
    usable = valid & np.isfinite(points[:, :3]).all(axis=1)
    # every valid point maps inside the image, every invalid one to -1
    assert ((projection.rows >= 0) & (projection.rows < params.height) == usable).all()
    assert ((projection.cols >= 0) & (projection.cols < params.width) == usable).all()
    assert (projection.rows[~usable] == -1).all() and (projection.cols[~usable] == -1).all()
    # kept points are exactly the per-pixel minima (lowest index among equal minima), by brute force
    index = np.flatnonzero(usable)
    pixel = projection.rows[index] * params.width + projection.cols[index]
    order = np.lexsort((index, projection.ranges[index], pixel))
    first = np.ones(order.shape[0], bool)
    first[1:] = pixel[order][1:] != pixel[order][:-1]
    expected = np.full(params.height * params.width, -1, np.int32)
    expected[pixel[order][first]] = index[order][first]
    np.testing.assert_array_equal(projection.pixel_point.reshape(-1), expected)
    assert set(np.flatnonzero(projection.kept).tolist()) == set(index[order][first].tolist())
    # the random cloud really exercises ties and collisions
    assert first.sum() < order.shape[0] / 10
    ties = np.diff(projection.ranges[index][order]) == 0
    assert (ties & (np.diff(pixel[order]) == 0)).any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_identical_to_the_reference_on_random_clouds(seed):
    points, valid = _random_cloud(seed, n=20000)
    params = ProjectionParams(height=16, width=128, fov_up_deg=12.0, fov_down_deg=-33.0)
    _assert_identical_to_reference(points, valid, params)


def _assert_identical_to_reference(points, valid, params):
    ours = project_points(points, valid, params)
    expected = ref.reference_project(points, valid, params.height, params.width, params.fov_up_deg, params.fov_down_deg)
    for name, value in expected.items():
        got = getattr(ours, name)
        assert got.dtype == value.dtype, name
        np.testing.assert_array_equal(got, value, err_msg=name)
    return ours


# ------------------------------------------------------------------------------------------------
# A realistic cloud: three procedural HDL-32E scans of a street, merged in the current scan's frame


@pytest.mark.parametrize("seed", [0, 1])
def test_identical_to_the_reference_on_procedural_triplets(seed):
    points, _ = ref.procedural_triplet(seed)
    rng = np.random.default_rng(seed)
    valid = np.ones(points.shape[0], bool)
    valid[rng.integers(0, points.shape[0], size=50)] = False
    points[rng.integers(0, points.shape[0], size=20), 1] = np.nan
    for params in (STAGE, ONE_ROW_PER_BEAM):
        ours = _assert_identical_to_reference(points, valid, params)
        assert ours.kept.sum() == ours.mask.sum() < 0.8 * points.shape[0]  # many hidden points
    assert 95_000 < points.shape[0] < 105_000


def test_a_procedural_scan_puts_each_beam_in_its_own_row():
    rng = np.random.default_rng(3)
    points, _ = ref.hdl32e_scan(np.zeros(3), ref.street_boxes(rng), rng)
    projection = project_points(points, None, ONE_ROW_PER_BEAM)
    ring = points[:, 4].astype(np.int32)
    np.testing.assert_array_equal(projection.rows, 31 - ring)
    # one firing covers about 2048 / 1084 columns: no two points of one beam share a pixel
    assert projection.kept.all()


# ------------------------------------------------------------------------------------------------
# A real synthetic keyframe triplet (tests/conftest.py's mini dataset), merged by the accumulate code


def test_identical_to_the_reference_on_a_synthetic_triplet(mini_reader):
    scene_name = mini_reader.scene_names[0]
    points, valid, _, member = ref.synthetic_triplet(mini_reader, scene_name, keyframe=2)
    projection = _assert_identical_to_reference(points, valid, STAGE)
    assert ((projection.rows >= 0) == valid).all()
    # The current scan alone (its own frame), one row per beam: no two points share a pixel.
    current = mini_reader.scene(scene_name).keyframes[2].load_points()
    alone = project_points(current.points, current.valid, ONE_ROW_PER_BEAM)
    np.testing.assert_array_equal(alone.rows[current.valid], 31 - current.points[current.valid, 4].astype(np.int32))
    assert alone.kept[current.valid].all()
    # The older scans fill gaps and hide behind the current one: the triplet fills more pixels.
    triplet = project_points(points, valid, ONE_ROW_PER_BEAM)
    assert triplet.mask.sum() > 1.3 * alone.mask.sum()
    assert triplet.kept[member == 2].mean() > triplet.kept[member == 0].mean()


def test_the_car_s_forward_direction_is_the_centre_column(mini_reader):
    scan = mini_reader.scene(mini_reader.scene_names[1]).keyframes[0]
    cloud = scan.load_points()
    params = STAGE
    projection = project_points(cloud.points, cloud.valid, params)
    ego = cloud.points[:, :3].astype(np.float64) @ scan.sensor_to_ego[:3, :3].T  # ego frame: +x forward, +y left
    ego_azimuth = np.degrees(np.arctan2(ego[:, 1], ego[:, 0]))
    ahead = cloud.valid & (np.abs(ego_azimuth) < 0.5)
    left = cloud.valid & (np.abs(ego_azimuth - 90.0) < 0.5)
    right = cloud.valid & (np.abs(ego_azimuth + 90.0) < 0.5)
    assert ahead.sum() > 20 and left.sum() > 20 and right.sum() > 20
    # 2048 columns of 0.176 degrees; the sensor's mounting yaw is within a degree of -90
    assert np.abs(projection.cols[ahead] - params.width // 2).max() <= 10
    assert np.abs(projection.cols[left] - params.width // 4).max() <= 10
    assert np.abs(projection.cols[right] - 3 * params.width // 4).max() <= 10


def test_project_pixels_is_project_points_without_the_image():
    from lptpipe.geometry.projection import ProjectionParams, project_pixels, project_points

    rng = np.random.default_rng(5)
    points = np.concatenate([rng.normal(scale=15.0, size=(5000, 3)), rng.uniform(0, 255, (5000, 1))], axis=1)
    points = points.astype(np.float32)
    points[7, 1] = np.nan
    valid = rng.random(5000) > 0.05
    params = ProjectionParams(128, 2048, 11.1683, -31.5017)
    full = project_points(points, valid, params)
    pixels = project_pixels(points, valid, params)
    for name in ("rows", "cols", "ranges", "kept"):
        np.testing.assert_array_equal(getattr(pixels, name), getattr(full, name), err_msg=name)
    assert pixels.kept.sum() == (full.pixel_point >= 0).sum()
    # The stage stores these columns and infer rebuilds the pixel table from them.
    from lptpipe_stages.project import pixel_point_image

    rebuilt = pixel_point_image(pixels.rows, pixels.cols, pixels.kept, params.height, params.width)
    np.testing.assert_array_equal(rebuilt, full.pixel_point)
    # A second call reuses the scratch tables: it must not see the first call's holders.
    reversed_points, reversed_valid = points[::-1].copy(), valid[::-1].copy()
    again = project_pixels(reversed_points, reversed_valid, params)
    np.testing.assert_array_equal(again.kept, project_points(reversed_points, reversed_valid, params).kept)


def test_page_offset_arrays_start_at_distinct_offsets_within_a_page():
    from lptpipe.geometry.projection import _page_offset_array

    offsets = set()
    for slot in range(13):
        array = _page_offset_array(1000, np.int32, slot)
        assert array.shape == (1000,) and array.dtype == np.int32 and array.flags.c_contiguous
        array[:] = np.arange(1000)  # the whole view is writable memory of its own
        assert array.sum() == 999 * 1000 // 2
        offsets.add(array.ctypes.data % 4096)
    assert len(offsets) == 13
    assert min(abs(offset - 16) for offset in offsets) > 100  # away from where large numpy arrays start


# ------------------------------------------------------------------------------------------------
# The fused path bins most points without arctan2 (lptpipe.geometry.projection._bin_away_from_edges)


def _edge_cloud(params: ProjectionParams, seed: int) -> np.ndarray:
    """(N, 5) points whose angles lie on every row and column edge of params and a few float32 steps to
    either side of it (up to twice ANGLE_MARGIN), the other angle random; plus the awkward directions:
    straight behind with either sign of zero, straight up and down, the origin, subnormal coordinates."""
    from lptpipe.geometry.projection import ANGLE_MARGIN

    rng = np.random.default_rng(seed)
    fov_up, fov_down = math.radians(params.fov_up_deg), math.radians(params.fov_down_deg)
    row_edges = fov_up - np.arange(params.height + 1) * (fov_up - fov_down) / params.height
    col_edges = (2.0 * np.arange(params.width + 1) / params.width - 1.0) * math.pi
    offsets = np.array([0.0, 1e-7, -1e-7, 3e-7, -3e-7, 1e-6, -1e-6, 0.5, -0.5, 0.9, -0.9, 1.1, -1.1, 2.0, -2.0])
    offsets[7:] *= ANGLE_MARGIN
    pitch_on_edge = (row_edges[:, None] + offsets[None, :]).reshape(-1)
    azimuth_on_edge = (col_edges[:, None] + offsets[None, :]).reshape(-1)
    pitch = np.concatenate([pitch_on_edge, rng.uniform(fov_down, fov_up, azimuth_on_edge.size)])
    azimuth = np.concatenate([rng.uniform(-math.pi, math.pi, pitch_on_edge.size), azimuth_on_edge])
    distance = rng.uniform(0.5, 80.0, pitch.size)
    xyz = np.column_stack([distance * np.cos(pitch) * np.sin(azimuth), distance * np.cos(pitch) * np.cos(azimuth),
                           distance * np.sin(pitch)])
    awkward = [[0.0, -10.0, -1.0], [-0.0, -10.0, -1.0], [0.0, -10.0, 0.0], [-0.0, -0.0, -0.0], [0.0, 0.0, 5.0],
               [0.0, 0.0, -5.0], [-0.0, 0.0, 3.0], [0.0, 0.0, 0.0], [1e-40, -1e-40, 1e-41], [-1e-44, -3e-44, 0.0],
               [1e-30, -20.0, -2.0], [-1e-30, -20.0, -2.0], [3.0, 0.0, 0.0], [-3.0, -0.0, 0.0]]
    return _cloud(np.concatenate([xyz, awkward]).astype(np.float32))


def test_the_approximate_atan2_is_within_its_bound():
    from numba import njit

    from lptpipe.geometry.projection import _ATAN_COEFFICIENTS, _approximate_atan2

    @njit(error_model="numpy")
    def approximate(num, den, out):
        for i in range(num.shape[0]):
            out[i] = _approximate_atan2(num[i], den[i], _ATAN_COEFFICIENTS)

    rng = np.random.default_rng(0)
    angle = rng.uniform(-math.pi, math.pi, 1_000_000)
    magnitude = 10.0 ** rng.uniform(-4.0, 4.0, angle.size)
    # the octants' and the reduction's boundaries: ratios 0, tan(pi/8), 1, and their neighbours in float32
    t = np.float32(math.tan(math.pi / 8))
    special_ratios = np.array([0.0, np.nextafter(t, 0), t, np.nextafter(t, 2), np.nextafter(1, 0), 1.0], np.float32)
    num = np.concatenate([magnitude * np.sin(angle), special_ratios, -special_ratios, np.ones(6), -np.ones(6)])
    den = np.concatenate([magnitude * np.cos(angle), np.ones(6), -np.ones(6), special_ratios, -special_ratios])
    num, den = num.astype(np.float32), den.astype(np.float32)
    out = np.empty(num.size, np.float32)
    approximate(num, den, out)
    exact = np.arctan2(num.astype(np.float64), den.astype(np.float64))
    assert np.abs(out.astype(np.float64) - exact).max() < 4e-7
    nan = np.empty(1, np.float32)
    approximate(np.zeros(1, np.float32), np.zeros(1, np.float32), nan)
    assert np.isnan(nan[0])  # the origin's direction is left to numpy


@pytest.mark.parametrize("params", [STAGE, ONE_ROW_PER_BEAM, SMALL, ProjectionParams(7, 300, 89.0, -89.5)],
                         ids=["stage", "one-row-per-beam", "small", "whole-sphere"])
def test_points_on_and_near_pixel_edges_get_numpy_s_pixels(params):
    from lptpipe.geometry.projection import (
        _ATAN_COEFFICIENTS,
        _approximate_binning_constants,
        _bin_away_from_edges,
        _coordinates,
        _planar_squared,
        _ranges_of,
    )

    points = _edge_cloud(params, seed=params.height)
    valid = np.ones(points.shape[0], bool)
    expected_rows, expected_cols = _pixels(points[:, :3], params)  # the step functions: numpy's arctan2 for all
    ours = _assert_identical_to_reference(points, valid, params)
    np.testing.assert_array_equal(ours.rows, expected_rows)
    np.testing.assert_array_equal(ours.cols, expected_cols)
    # The approximate binning alone: right wherever it did not ask numpy, and wrong at some of the points it
    # asked about (so the test would catch a margin that is too small to need the fallback at all).
    x, y, z = _coordinates(points)
    planar = _planar_squared(x, y)
    n = points.shape[0]
    rows, cols, pixels = (np.empty(n, np.int32) for _ in range(3))
    near_edge = np.empty(n, np.bool_)
    _bin_away_from_edges(valid, _ranges_of(planar, z), x, y, z, np.sqrt(planar), params.height, params.width,
                         *_approximate_binning_constants(params), _ATAN_COEFFICIENTS, rows, cols, pixels, near_edge)
    clear = ~near_edge
    np.testing.assert_array_equal(rows[clear], expected_rows[clear])
    np.testing.assert_array_equal(cols[clear], expected_cols[clear])
    np.testing.assert_array_equal(pixels[clear], expected_cols[clear] * params.height + expected_rows[clear])
    wrong = (rows != expected_rows) | (cols != expected_cols)
    assert wrong.any() and not wrong[clear].any()
    assert 0.05 < near_edge.mean() < 0.95  # the cloud crowds the edges; a triplet sends about 1 % (below)


def test_a_triplet_sends_few_points_to_numpy_s_arctan2():
    from lptpipe.geometry.projection import _scratch

    points, _ = ref.procedural_triplet(0)
    _assert_identical_to_reference(points, np.ones(points.shape[0], bool), STAGE)
    near_edge = _scratch.take("near_edge", points.shape[0], np.bool_)
    assert 0.001 < near_edge.mean() < 0.03

"""The triplet accumulator and the ground-truth oracle backend, on hand-made scans."""

import numpy as np
import pytest

from lptpipe.geometry.accumulate import MemberScan, merge_scans, triplet_members
from lptpipe.geometry.transforms import make_transform, yaw_to_quaternion
from lptpipe.inference.oracle import oracle_panoptic, oracle_rng
from lptpipe.panoptic_image import panoptic_ids

SENSOR = make_transform([0.94, 0.0, 1.84], yaw_to_quaternion(-np.pi / 2))


def scan(points, ego_xy, yaw=0.0, valid=None):
    pts = np.asarray(points, dtype=np.float32)
    return MemberScan(
        points=pts,
        valid=np.isfinite(pts[:, :4]).all(1) if valid is None else valid,
        sensor_to_ego=SENSOR,
        ego_to_global=make_transform([ego_xy[0], ego_xy[1], 0.0], yaw_to_quaternion(yaw)),
    )


def test_triplet_members_are_past_only_and_clipped_at_scene_start():
    assert triplet_members(0, 3) == [0]
    assert triplet_members(1, 3) == [0, 1]
    assert triplet_members(7, 3) == [5, 6, 7]
    with pytest.raises(ValueError):
        triplet_members(3, 0)


def test_static_point_lands_where_the_current_scan_sees_it():
    # A global point at (20, 3, 0.5); the ego moves 5 m along +x between scans.
    world = np.array([20.0, 3.0, 0.5, 1.0])
    members = []
    for ego_x in (0.0, 5.0, 10.0):
        ego_to_global = make_transform([ego_x, 0.0, 0.0], [1, 0, 0, 0])
        to_sensor = np.linalg.inv(ego_to_global @ SENSOR)
        p = to_sensor @ world
        members.append(scan([[p[0], p[1], p[2], 50.0, 7.0]], (ego_x, 0.0)))
    t = merge_scans(members)
    assert t.num_points == 3
    np.testing.assert_allclose(t.xyz, np.repeat(t.xyz[2:3], 3, axis=0), atol=1e-4)
    np.testing.assert_array_equal(t.member, [0, 1, 2])
    np.testing.assert_array_equal(t.point_index, [0, 0, 0])
    np.testing.assert_array_equal(t.ring, [7, 7, 7])


def test_invalid_points_keep_their_place_and_are_zeroed():
    pts = [[1.0, 2.0, 3.0, 10.0, 1.0], [np.nan, 0.0, 0.0, 5.0, 2.0], [4.0, 5.0, 6.0, np.inf, 3.0]]
    t = merge_scans([scan(pts, (0.0, 0.0)), scan(pts, (1.0, 0.0))])
    np.testing.assert_array_equal(t.valid, [True, False, False, True, False, False])
    np.testing.assert_array_equal(t.point_index, [0, 1, 2, 0, 1, 2])
    assert np.isfinite(t.xyz).all() and np.isfinite(t.intensity).all()
    np.testing.assert_array_equal(t.xyz[[1, 2, 4, 5]], 0.0)


def test_oracle_renumbers_instances_but_keeps_classes_and_segments():
    # Three points of a car (general 17 -> challenge 4), instance 5 in two members, a pedestrian
    # (general 2 -> 7) instance 9, road (24 -> 11), noise (0 -> void) and an empty pixel.
    gt = np.array([17005, 17005, 17005, 2009, 24000, 0], dtype=np.uint16)
    pixel_point = np.array([[0, 1, 2], [3, 4, -1], [5, -1, -1]], dtype=np.int32)
    a = oracle_panoptic(pixel_point, gt, oracle_rng(0, "scene-0103", 4))
    a.validate()
    assert a.num_instances == 2
    car = a.instance[0, 0]
    assert car > 0 and (a.instance[0] == car).all()
    assert a.instance_class[car - 1] == 4 and a.instance_class[a.instance[1, 0] - 1] == 7
    np.testing.assert_array_equal(a.semantic, [[4, 4, 4], [7, 11, 0], [0, 0, 0]])
    np.testing.assert_array_equal(a.instance[1:, 1:], 0)
    # Another triplet draws its own numbering; the same triplet always the same one.
    ids = {tuple(oracle_panoptic(pixel_point, gt, oracle_rng(0, "scene-0103", t)).instance[:2, 0]) for t in range(20)}
    assert len(ids) == 2
    b = oracle_panoptic(pixel_point, gt, oracle_rng(0, "scene-0103", 4))
    np.testing.assert_array_equal(a.instance, b.instance)


def test_panoptic_ids_carry_class_and_instance_together():
    gt = np.array([17005, 2009, 24000, 28000], dtype=np.uint16)
    pixel_point = np.array([[0, 1, 2, 3, -1]], dtype=np.int32)
    pan = oracle_panoptic(pixel_point, gt, oracle_rng(1, "s", 0))
    ids = panoptic_ids(pan)
    assert ids.num_ids == 1 + 2 + 6
    recovered_class = ids.id_class[ids.image]
    recovered_instance = ids.id_instance[ids.image]
    np.testing.assert_array_equal(recovered_class, pan.semantic)
    np.testing.assert_array_equal(recovered_instance, pan.instance)
    assert ids.image[0, 4] == 0

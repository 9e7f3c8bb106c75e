"""The oracle at a network's input size: the ground truth makes the round trip a network of that size makes
(shrunk as training labels are, grown back as predictions are), so a run scores the ceiling of a perfect network
of that size."""

from __future__ import annotations

import numpy as np
import pytest

from lptpipe.errors import ConfigError
from lptpipe.geometry.accumulate import MemberScan, merge_scans, triplet_members
from lptpipe.geometry.projection import ProjectionParams, project_points
from lptpipe.inference.backend import TripletInput
from lptpipe.inference.oracle import OracleBackend, oracle_panoptic, oracle_rng
from lptpipe.inference.params import InferParams
from lptpipe.label_space import nuscenes_ground_truth
from lptpipe.panoptic_image import compact_instances
from lptpipe.pipeline.params import load_stage_defaults

PARAMS = ProjectionParams.from_mapping(load_stage_defaults()["project"])
NATIVE = (PARAMS.height, PARAMS.width)
# Within a 2 x 2 block, the pixel a halving reads first, then the next ones (block row, block column): nearest
# sampling at pixel centres reads index 1 of 0..1, and a shrink prefers the labelled pixel nearest that one.
BLOCK_ORDER = ((1, 1), (1, 0), (0, 1), (0, 0))


def test_a_block_keeps_the_labelled_pixel_nearest_its_centre_and_what_vanishes_is_dropped():
    # Native 2 x 4, input 1 x 2: each input pixel covers a 2 x 2 block.
    # Block 0: a pedestrian at (0, 0), a car at (1, 1) -> the car wins; the pedestrian's point turns car.
    # Block 1: a noise point (void) at (0, 2) and road at (0, 3) -> road, on the occupied pixels only.
    gt = np.array([2009, 17005, 0, 24000], dtype=np.uint16)
    pixel_point = np.array([[0, -1, 2, 3], [-1, 1, -1, -1]], dtype=np.int32)
    assert oracle_panoptic(pixel_point, gt, oracle_rng(0, "s", 0)).num_instances == 2
    backend = OracleBackend(seed=0, input_size=(1, 2))
    ground_truth = nuscenes_ground_truth(gt)
    (out,) = backend.infer([TripletInput("s", 0, np.zeros((5, 2, 4), np.float32), pixel_point, ground_truth)])
    out.validate()
    np.testing.assert_array_equal(out.semantic, [[4, 0, 11, 11], [0, 4, 0, 0]])
    np.testing.assert_array_equal(out.instance, [[1, 0, 0, 0], [0, 1, 0, 0]])
    np.testing.assert_array_equal(out.instance_class, [4])


@pytest.fixture(scope="module")
def triplet(mini_reader) -> TripletInput:
    """Keyframe 3 of scene-0103 as the infer stage hands it to a backend: the projected triplet and its labels."""
    scene = mini_reader.scene("scene-0103")
    scans = [scene.keyframes[i] for i in triplet_members(3, 3)]
    members = []
    for scan in scans:
        cloud = scan.load_points()
        members.append(MemberScan(cloud.points, cloud.valid, scan.sensor_to_ego, scan.ego_to_global))
    merged = merge_scans(members)
    projection = project_points(np.concatenate((merged.xyz, merged.intensity[:, None]), axis=1), merged.valid, PARAMS)
    gt = np.concatenate([scan.load_ground_truth() for scan in scans])
    return TripletInput("scene-0103", 3, projection.image, projection.pixel_point, gt)


def test_at_the_native_size_it_is_the_plain_oracle(triplet):
    plain = OracleBackend(seed=4).infer([triplet])[0]
    same = OracleBackend(seed=4, input_size=NATIVE).infer([triplet])[0]
    for field in ("semantic", "instance", "instance_class", "instance_score"):
        np.testing.assert_array_equal(getattr(same, field), getattr(plain, field))


def test_at_half_size_every_point_takes_the_label_its_block_keeps(triplet):
    full = OracleBackend(seed=4).infer([triplet])[0]
    out = OracleBackend(seed=4, input_size=(NATIVE[0] // 2, NATIVE[1] // 2)).infer([triplet])[0]
    out.validate()
    # The reference: per 2 x 2 block, the first labelled pixel in BLOCK_ORDER (the first one if none is).
    h, w = NATIVE
    rows = np.zeros((h // 2, w // 2), dtype=np.int64)
    cols = np.zeros_like(rows)
    found = np.zeros_like(rows, dtype=bool)
    for dr, dc in reversed(BLOCK_ORDER):
        labelled = full.semantic[dr::2, dc::2] > 0
        take = labelled | ~found if (dr, dc) == BLOCK_ORDER[0] else labelled
        rows = np.where(take, np.arange(h // 2)[:, None] * 2 + dr, rows)
        cols = np.where(take, np.arange(w // 2)[None, :] * 2 + dc, cols)
        found |= labelled
    grown_rows = np.repeat(np.repeat(rows, 2, axis=0), 2, axis=1)
    grown_cols = np.repeat(np.repeat(cols, 2, axis=0), 2, axis=1)
    occupied = triplet.pixel_point >= 0
    semantic = np.where(occupied, full.semantic[grown_rows, grown_cols], 0)
    instance = np.where(occupied, full.instance[grown_rows, grown_cols], 0)
    expected = compact_instances(semantic, instance, full.instance_class, full.instance_score)
    for field in ("semantic", "instance", "instance_class", "instance_score"):
        np.testing.assert_array_equal(getattr(out, field), getattr(expected, field))
    # The round trip loses small objects and relabels points at object borders, and keeps most of it.
    assert 0.8 * full.num_instances <= out.num_instances < full.num_instances
    agree = (out.semantic == full.semantic)[occupied & (full.semantic > 0)].mean()
    assert 0.9 < agree < 0.99


@pytest.mark.parametrize("value", [[64], [0, 1024], [64.0, 1024.0], [64, 1024, 3], "64x1024", [True, 1024]])
def test_a_bad_input_size_is_a_config_error_naming_the_parameter(value):
    with pytest.raises(ConfigError, match=r"infer\.oracle_input_size must be \[\] \(the native size\) or \[height"):
        InferParams.from_mapping({"oracle_input_size": value})
    assert InferParams.from_mapping({"oracle_input_size": [64, 1024]}).oracle_input_size == (64, 1024)

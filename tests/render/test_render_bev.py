"""Bird's-eye rasterisation and track colours, on the synthetic scene-0103 with its ground truth as prediction."""

from __future__ import annotations

import numpy as np

from lptpipe.render.bev import BevGrid, bev_image, ego_points, label_centroids, rasterise
from lptpipe.render.frames import FrameData, label_panel, prepare_scene, track_colours
from lptpipe.render.labels import track_mask
from lptpipe.render.palette import (
    CLASS_COLOURS,
    TRACK_PALETTE,
    VOID,
    assign_track_colours,
    colour_distance,
    colour_table,
    neighbour_pairs,
)

GRID = BevGrid(50.0, 400)


def test_the_ego_is_at_the_centre_heading_up(mini_scene) -> None:
    rows, cols = GRID.pixels(np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [0.0, -10.0], [60.0, 0.0]]))
    assert (rows[0], cols[0]) == (200, 200)
    assert rows[1] < 200 and cols[1] == 200  # ahead: up
    assert cols[2] < 200 < cols[3] and rows[2] == rows[3] == 200  # left: left, right: right
    assert rows[4] == cols[4] == -1  # beyond the range: not drawn
    # nuScenes' LIDAR_TOP looks along its +y: a point ahead of the sensor is ahead of the ego, up in the image.
    scan = mini_scene.keyframes[0]
    ahead = ego_points(np.array([[0.0, 10.0, 0.0], [10.0, 0.0, 0.0]]), scan.sensor_to_ego)
    rows, cols = GRID.pixels(ahead[:, :2])
    assert rows[0] < 180 and abs(cols[0] - 200) <= 1
    assert cols[1] > 220 and 195 <= rows[1] <= 200  # the sensor, 0.94 m ahead of the ego, has its +x to the right
    # The ego drives up the image: where it is two keyframes later lies above the centre.
    later = np.linalg.inv(scan.ego_to_global) @ mini_scene.keyframes[2].ego_to_global
    rows, cols = GRID.pixels(later[None, :2, 3])
    assert rows[0] < 190 and abs(cols[0] - 200) <= 2


def test_things_are_drawn_over_stuff_and_the_higher_point_wins() -> None:
    rows = np.array([5, 5, 5, 7, 7], dtype=np.int32)
    cols = np.array([5, 5, 5, 7, 7], dtype=np.int32)
    colours = np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4], [5, 5, 5]], dtype=np.uint8)
    labels = np.array([4001, 11000, 0, 4001, 4002])
    z = np.array([0.0, 5.0, 9.0, 2.0, 1.0])
    from lptpipe.render.bev import draw_order

    image = rasterise(rows, cols, colours, draw_order(labels, z), 10, dot=1)
    assert tuple(image[5, 5]) == (1, 1, 1)  # the car point, though lower than the road and void points
    assert tuple(image[7, 7]) == (4, 4, 4)  # the higher of two things
    assert tuple(image[0, 0]) != (1, 1, 1)
    big = rasterise(rows, cols, colours, draw_order(labels, z), 10, dot=2)
    assert tuple(big[6, 6]) == (1, 1, 1) and tuple(big[8, 8]) == (4, 4, 4)


def test_stuff_and_void_get_their_class_colours() -> None:
    colours = colour_table(np.array([0, 11000, 16000, 4000, 4003]), {4003: (9, 9, 9)})
    assert tuple(colours[0]) == VOID
    assert tuple(colours[1]) == tuple(CLASS_COLOURS[11]) and tuple(colours[2]) == tuple(CLASS_COLOURS[16])
    assert tuple(colours[3]) == tuple(CLASS_COLOURS[4])  # a car without an instance id: its class colour
    assert tuple(colours[4]) == (9, 9, 9)


def _top_pixel(frame: FrameData, label: int) -> tuple[int, int]:
    index = np.flatnonzero(frame.pred == label)
    top = index[np.argmax(frame.xyz[index, 2])]
    rows, cols = GRID.pixels(frame.xyz[top : top + 1, :2])
    return int(rows[0]), int(cols[0])


def test_a_known_object_has_its_track_colour_in_every_frame(truth_frames) -> None:
    plan = prepare_scene("scene-0103", truth_frames, GRID, compare=False)
    # The nearest car with many points in every keyframe.
    common = set.intersection(*(set(np.unique(f.pred[track_mask(f.pred)]).tolist()) for f in truth_frames))
    cars = []
    for label in sorted(c for c in common if c // 1000 == 4):
        first = truth_frames[0]
        points = first.xyz[first.pred == label]
        cars.append((np.linalg.norm(points[:, :2].mean(axis=0)), label, len(points)))
    _, car, _ = min(c for c in cars if c[2] >= 30)
    colour = plan.pred_colours[car]
    seen = []
    for frame in truth_frames:
        panel = label_panel(frame.xyz, frame.pred, plan.pred_colours, GRID, "prediction")
        row, col = _top_pixel(frame, car)
        assert row >= 0, "the car left the view"
        seen.append(tuple(int(v) for v in panel.image[row, col]))
        assert any(tag.text == str(car % 1000) for tag in panel.tags)
    assert seen == [colour] * len(truth_frames)
    assert colour in {tuple(int(v) for v in c) for c in TRACK_PALETTE}


def test_neighbouring_tracks_get_clearly_different_colours(truth_frames) -> None:
    # Two tracks side by side, 2 m apart: far apart in colour, whatever the palette order gives.
    pairs = neighbour_pairs([(np.array([4001, 4002, 7003]), np.array([[10.0, 0.0], [10.0, 2.0], [40.0, 40.0]]))])
    assert pairs == {(4001, 4002)}
    colours = assign_track_colours([4001, 4002, 7003], pairs)
    assert colour_distance(np.array(colours[4001]), np.array(colours[4002])) > 40
    # Every pair of neighbours of a whole scene.
    colours = track_colours([(f.xyz[:, :2], f.gt) for f in truth_frames])
    centroids = [label_centroids(f.xyz[:, :2], f.gt, track_mask(f.gt))[:2] for f in truth_frames]
    pairs = neighbour_pairs(centroids)
    assert len(pairs) >= 20
    distances = [float(colour_distance(np.array(colours[a]), np.array(colours[b]))) for a, b in pairs]
    assert min(distances) > 20, min(distances)


def test_colours_do_not_depend_on_anything_but_the_scene(truth_frames) -> None:
    once = track_colours([(f.xyz[:, :2], f.gt) for f in truth_frames])
    again = track_colours([(f.xyz[:, :2].copy(), f.gt.copy()) for f in truth_frames])
    assert once == again


def test_a_scan_is_drawn_in_a_few_milliseconds(truth_frames) -> None:
    import time

    frame = truth_frames[0]
    colours = colour_table(frame.pred, {})
    bev_image(frame.xyz, colours, frame.pred, GRID)  # compiled (or loaded from numba's cache) here
    start = time.perf_counter()
    for _ in range(5):
        image = bev_image(frame.xyz, colours, frame.pred, GRID)
    assert (time.perf_counter() - start) / 5 < 0.1  # loose: the goal is 0.2 s for a whole frame of 3 panels
    assert image.shape == (400, 400, 3) and image.dtype == np.uint8

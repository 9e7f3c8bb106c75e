"""The error panel: matches, identity switches, missed instances, false positives and wrong classes, on the
synthetic scene-0103 with its ground truth as prediction, changed on purpose."""

from __future__ import annotations

import numpy as np
import pytest

from lptpipe.render.bev import BevGrid
from lptpipe.render.compose import CAPTION_HEIGHT, GAP, TITLE_HEIGHT
from lptpipe.render.frame_errors import CORRECT, ID_SWITCH, MISSED, NOT_SCORED, WRONG_CLASS
from lptpipe.render.frames import ERROR_COLOURS, FrameData, prepare_scene, render_frame, scene_errors
from lptpipe.render.labels import track_mask
from lptpipe.render.matching import covered_instances, match_instances
from lptpipe.render.palette import UNMATCHED

GRID = BevGrid(50.0, 320)


@pytest.fixture(scope="module")
def truth(truth_frames) -> list[FrameData]:
    return truth_frames


def _car_in_every_frame(frames: list[FrameData], nearest: int = 0) -> int:
    """A car track of 30 points or more in every frame, seen from the ego in the middle of the view."""
    common = set.intersection(*(set(np.unique(f.gt[track_mask(f.gt)]).tolist()) for f in frames))
    cars = []
    for label in sorted(c for c in common if c // 1000 == 4):
        sizes = [int(np.count_nonzero(f.gt == label)) for f in frames]
        centre = frames[0].xyz[frames[0].gt == label, :2].mean(axis=0)
        if min(sizes) >= 30 and np.abs(centre).max() < 40:
            cars.append((float(np.linalg.norm(centre)), label))
    return sorted(cars)[nearest][1]


def _with(frames: list[FrameData], change) -> list[FrameData]:
    out = []
    for t, f in enumerate(frames):
        pred = f.pred.astype(np.int64)
        change(t, pred, f)
        out.append(FrameData(f.xyz, pred.astype(np.uint16), f.gt))
    return out


def _counts(errors) -> list[tuple[int, int, int]]:
    return [(e.switches, e.missed, e.false_positives) for e in errors]


def test_the_ground_truth_with_other_ids_has_no_error(truth) -> None:
    # Renumbered instances, as the oracle's stitched labels are: every track follows its object.
    def renumber(t, pred, f):
        things = track_mask(pred)
        pred[things] = (pred[things] // 1000) * 1000 + (999 - pred[things] % 1000)

    errors = scene_errors(_with(truth, renumber))
    assert _counts(errors) == [(0, 0, 0)] * len(truth)
    assert all(e.wrong_class_points == 0 for e in errors)
    assert all(set(np.unique(e.kind).tolist()) <= {CORRECT, NOT_SCORED} for e in errors)


def _error_panel_pixels(image: np.ndarray, colour: tuple[int, int, int]) -> int:
    x0, y0 = 2 * (GRID.size + GAP), TITLE_HEIGHT + CAPTION_HEIGHT
    panel = image[y0 : y0 + GRID.size, x0 : x0 + GRID.size]
    return int(np.count_nonzero((panel == np.array(colour, dtype=np.uint8)).all(axis=-1)))


def test_an_identity_switch_shows_in_exactly_its_frame(truth) -> None:
    car = _car_in_every_frame(truth)
    new = (car // 1000) * 1000 + 998

    def switch_from_frame_2(t, pred, f):
        if t >= 2:
            pred[f.gt == car] = new

    frames = _with(truth, switch_from_frame_2)
    plan = prepare_scene("scene-0103", frames, GRID, compare=True)
    assert [e.switches for e in plan.errors] == [0, 0, 1, 0, 0]
    assert plan.errors[2].switched_tracks == (new,)
    assert [e.missed + e.false_positives for e in plan.errors] == [0] * 5
    yellow = ERROR_COLOURS[ID_SWITCH]
    shown = [_error_panel_pixels(render_frame(f, t, len(frames), plan), yellow) for t, f in enumerate(frames)]
    assert shown[2] >= 30 and shown[:2] == [0, 0] and shown[3:] == [0, 0], shown
    assert "1 ID switch " in plan.errors[2].summary() and "0 ID switches" in plan.errors[3].summary()


def test_two_tracks_that_swap_ids_are_two_switches(truth) -> None:
    a, b = _car_in_every_frame(truth, 0), _car_in_every_frame(truth, 1)

    def swap_at_3(t, pred, f):
        if t >= 3:
            pred[f.gt == a], pred[f.gt == b] = b, a

    errors = scene_errors(_with(truth, swap_at_3))
    assert [e.switches for e in errors] == [0, 0, 0, 2, 0]
    assert set(errors[3].switched_tracks) == {a, b}


def test_a_track_that_comes_back_with_another_id_after_a_gap_is_a_switch(truth) -> None:
    car = _car_in_every_frame(truth)

    def lose_then_rename(t, pred, f):
        if t == 1:
            pred[f.gt == car] = 11000  # missed in frame 1: drawn as road
        elif t >= 2:
            pred[f.gt == car] = (car // 1000) * 1000 + 997

    errors = scene_errors(_with(truth, lose_then_rename))
    assert _counts(errors) == [(0, 0, 0), (0, 1, 0), (1, 0, 0), (0, 0, 0), (0, 0, 0)]
    assert errors[1].wrong_class_points == int(np.count_nonzero(truth[1].gt == car))
    assert np.all(errors[1].kind[truth[1].gt == car] == MISSED)


def test_false_positives_and_wrong_classes(truth) -> None:
    frame = truth[0]
    road = np.flatnonzero(frame.gt // 1000 == 11)[:40]

    def ghost(t, pred, f):
        if t == 0:
            pred[road] = 4995  # a car where there is road

    errors = scene_errors(_with(truth, ghost))
    assert _counts(errors)[0] == (0, 0, 1)
    assert errors[0].wrong_class_points == 40
    assert set(np.unique(errors[0].kind[road]).tolist()) == {3}  # false positive, the graver error
    small = np.flatnonzero(frame.gt // 1000 == 11)[:5]

    def speck(t, pred, f):
        if t == 0:
            pred[small] = 4995  # fewer than 15 points: the evaluator ignores it, so does the panel

    errors = scene_errors(_with(truth, speck))
    assert _counts(errors)[0] == (0, 0, 0) and set(errors[0].kind[small].tolist()) == {WRONG_CLASS}


def test_a_prediction_takes_the_colour_of_the_instance_it_mostly_covers(truth) -> None:
    frame = truth[0]
    car = _car_in_every_frame(truth)
    pred = frame.gt.astype(np.int64)
    road = np.flatnonzero(frame.gt // 1000 == 11)[:50]
    pred[frame.gt == car] = 4321
    pred[road] = 4777  # covers only road
    covered = covered_instances(pred, frame.gt)
    assert covered[4321] == car and covered[4777] == 0
    plan = prepare_scene("scene-0103", [FrameData(frame.xyz, pred.astype(np.uint16), frame.gt)], GRID, True)
    from lptpipe.render.frames import prediction_colours

    colours = prediction_colours(FrameData(frame.xyz, pred, frame.gt), plan)
    assert colours[4321] == plan.gt_colours[car] and colours[4777] == UNMATCHED
    matches = match_instances(pred, frame.gt)
    assert car in matches.matched_gt.tolist() and 4777 in matches.false_positives.tolist()


def test_without_ground_truth_the_frame_is_the_prediction_alone(truth) -> None:
    frames = [FrameData(f.xyz, f.pred, None) for f in truth]
    plan = prepare_scene("scene-0103", frames, GRID, compare=False)
    image = render_frame(frames[0], 0, len(frames), plan)
    assert plan.errors is None and plan.gt_colours is None
    assert image.shape[1] == -(-GRID.size // 16) * 16 < 2 * GRID.size
    with pytest.raises(ValueError, match="ground truth"):
        prepare_scene("scene-0103", frames, GRID, compare=True)

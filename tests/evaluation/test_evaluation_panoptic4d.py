"""Panoptic4D (SemanticKITTI LSTQ) on hand-computed cases, plus seeded frames against a point-by-point reference.

Frames are written as segments (points, gt class, gt id, pred class, pred id); classes are learning ids of the default
label map: car 1, truck 4, person 6 (things), road 9 (stuff). In the comments |g| is a gt tube's size, |p| a
predicted tube's, TPA their shared points and S(g) = (1/|g|) sum_p TPA * TPA / (|g| + |p| - TPA).
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from lptpipe.data.kitti import load_label_map
from lptpipe.evaluation.panoptic4d import Panoptic4D, Panoptic4DResult

CAR, TRUCK, PERSON, ROAD = 1, 4, 6, 9
TOL = 1e-12

Segment = tuple[int, int, int, int, int]
Frame = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]


def frame(*segments: Segment) -> Frame:
    counts = [s[0] for s in segments]
    columns = np.array([s[1:] for s in segments], dtype=np.int64).T
    gs, gi, ps, pi = (np.repeat(c, counts) for c in columns)
    return gs.astype(np.uint8), gi.astype(np.uint16), ps.astype(np.uint8), pi.astype(np.uint32)


def score(frames: list[tuple[str, Frame]], min_points: int = 0) -> Panoptic4DResult:
    metric = Panoptic4D(min_points=min_points)
    for sequence, arrays in frames:
        metric.add_frame(sequence, *arrays)
    return metric.compute()


def iou_of(result: Panoptic4DResult, cls: int) -> float:
    return result.iou[cls - 1]


def assoc_of(result: Panoptic4DResult, cls: int) -> float:
    return result.assoc[result.thing_classes.index(cls)]


# ------------------------------------------------------------------------------------------------
# Hand-computed cases


def test_perfect_prediction_scores_one() -> None:
    frames = [
        ("00", frame((5, CAR, 1, CAR, 1), (4, PERSON, 2, PERSON, 2), (6, ROAD, 0, ROAD, 0))),
        ("00", frame((3, CAR, 1, CAR, 1), (5, PERSON, 2, PERSON, 2), (2, ROAD, 0, ROAD, 0))),
    ]
    metric = Panoptic4D(load_label_map(), min_points=2)
    for sequence, arrays in frames:
        metric.add_frame(sequence, *arrays)
    result = metric.compute()
    # Car, person and road have IoU 1; the 16 classes with neither gt nor prediction are not averaged (3/19 if they
    # were counted as 0).
    assert result.s_cls == pytest.approx(1.0, abs=TOL)
    assert result.s_assoc == pytest.approx(1.0, abs=TOL)
    assert result.lstq == pytest.approx(1.0, abs=TOL)
    assert len(result.iou) == 19
    assert [c + 1 for c, v in enumerate(result.iou) if v > 0] == [CAR, PERSON, ROAD]
    assert result.thing_classes == (1, 2, 3, 4, 5, 6, 7, 8)
    assert assoc_of(result, CAR) == assoc_of(result, PERSON) == 1.0
    assert assoc_of(result, TRUCK) == 0.0  # no tubes: 0, as the benchmark's eps makes it
    assert (result.tubes_kept, result.tubes_dropped) == (2, 0)


def test_tube_split_in_time_scores_half() -> None:
    # gt car 1: 6 + 6 points, |g| = 12; pred 1 on frame 0 and pred 2 on frame 1: |p| = 6 each, TPA = 6 each.
    # IoU = 6 / (12 + 6 - 6) = 1/2 for both; S(car 1) = (6 * 1/2 + 6 * 1/2) / 12 = 1/2.
    # Semantics are right: S_cls = 1, LSTQ = sqrt(1/2).
    result = score([
        ("00", frame((6, CAR, 1, CAR, 1), (4, ROAD, 0, ROAD, 0))),
        ("00", frame((6, CAR, 1, CAR, 2), (4, ROAD, 0, ROAD, 0))),
    ], min_points=2)
    assert result.s_assoc == pytest.approx(0.5, abs=TOL)
    assert result.s_cls == pytest.approx(1.0, abs=TOL)
    assert result.lstq == pytest.approx(math.sqrt(0.5), abs=TOL)


def test_merged_tubes() -> None:
    # Per frame (twice): car 1 3 points, car 2 1 point, 1 road point, all pred car 7; 2 road points pred road.
    # |g1| = 6, |g2| = 2, |p7| = 10 (the road points it covers count too).
    # S(g1) = 6 * 6/(6 + 10 - 6) / 6 = 0.6; S(g2) = 2 * 2/(2 + 10 - 2) / 2 = 0.2; S_assoc = 0.4.
    # car: TP 8, FP 2 -> 0.8; road: TP 4, FN 2 -> 2/3; S_cls = (0.8 + 2/3) / 2 = 11/15.
    # LSTQ = sqrt(0.4 * 11/15) = sqrt(22/75).
    segments = ((3, CAR, 1, CAR, 7), (1, CAR, 2, CAR, 7), (1, ROAD, 0, CAR, 7), (2, ROAD, 0, ROAD, 0))
    result = score([("00", frame(*segments)), ("00", frame(*segments))])
    assert result.s_assoc == pytest.approx(0.4, abs=TOL)
    assert iou_of(result, CAR) == pytest.approx(0.8, abs=TOL)
    assert iou_of(result, ROAD) == pytest.approx(2 / 3, abs=TOL)
    assert result.s_cls == pytest.approx(11 / 15, abs=TOL)
    assert result.lstq == pytest.approx(math.sqrt(22 / 75), abs=TOL)
    assert result.tubes_kept == 2


def test_class_zero_prediction_is_a_false_negative_and_adds_no_class() -> None:
    # car 1: 4 points, 3 predicted car and 1 predicted class 0 (all with pred id 1); 4 road points right.
    # car IoU = 3 / (3 + 0 + 1) = 0.75, road 1; S_cls = (0.75 + 1) / 2 = 0.875 (the benchmark, which makes class 0
    # a present class here, would give 1.75 / 3).
    # The class-0 point still belongs to pred tube 1: |p| = 4 = |g| = TPA, S_assoc = 1; LSTQ = sqrt(0.875).
    result = score([("00", frame((3, CAR, 1, CAR, 1), (1, CAR, 1, 0, 1), (4, ROAD, 0, ROAD, 0)))])
    assert iou_of(result, CAR) == pytest.approx(0.75, abs=TOL)
    assert iou_of(result, ROAD) == pytest.approx(1.0, abs=TOL)
    assert result.s_cls == pytest.approx(0.875, abs=TOL)
    assert result.s_assoc == pytest.approx(1.0, abs=TOL)
    assert result.lstq == pytest.approx(math.sqrt(0.875), abs=TOL)


def test_gt_class_zero_points_are_ignored_whatever_is_predicted() -> None:
    clean = (4, CAR, 1, CAR, 1), (4, ROAD, 0, ROAD, 0)
    # Ignored points predicted as the car's own tube, as a person tube, and as class 0; one carries a gt id.
    noise = (5, 0, 0, CAR, 1), (3, 0, 9, PERSON, 4), (2, 0, 3, 0, 0)
    base = score([("00", frame(*clean)), ("00", frame(*clean))])
    noisy = score([("00", frame(*clean, *noise)), ("00", frame(*noise, *clean))])
    assert noisy == base
    # Perfect on the valid points: the car tube is not enlarged (|p| stays 8), no person FP, no gt tube for id 9.
    assert noisy.lstq == pytest.approx(1.0, abs=TOL)
    assert iou_of(noisy, PERSON) == 0.0
    assert noisy.tubes_kept == 1


def test_stuff_instance_ids_make_no_tubes() -> None:
    # Road points with gt id 4 are no tube, though predicted as part of the car's pred tube 1:
    # |g_car| = 3, |p1| = 5, TPA = 3: S_assoc = S(car) = 3 * 3/(3 + 5 - 3) / 3 = 3/5.
    # (A road tube would add S = 2 * 2/(2 + 5 - 2) / 2 = 2/5, and S_assoc = 1/2 over 2 tubes.)
    result = score([("00", frame((3, CAR, 1, CAR, 1), (2, ROAD, 4, ROAD, 1)))])
    assert result.tubes_kept == 1
    assert result.s_assoc == pytest.approx(0.6, abs=TOL)


def test_small_tube_is_dropped_per_frame_with_strictly_more_than_min_points() -> None:
    # min_points = 50: car 1 has 51 points in frame 0 (kept) and 50 in frame 1 (not more than 50: left out);
    # person 2 has 50 in both frames, so it never counts and is dropped.
    # |g_car| = 51; pred 5 covers the car in both frames and keeps its frame-1 points: |p5| = 101; TPA = 51.
    # S(car) = 51 * 51/(51 + 101 - 51) / 51 = 51/101 = S_assoc. Semantics perfect: LSTQ = sqrt(51/101).
    frames = [
        ("08", frame((51, CAR, 1, CAR, 5), (50, PERSON, 2, PERSON, 6))),
        ("08", frame((50, CAR, 1, CAR, 5), (50, PERSON, 2, PERSON, 6))),
    ]
    result = score(frames, min_points=50)
    assert (result.tubes_kept, result.tubes_dropped) == (1, 1)
    assert result.s_assoc == pytest.approx(51 / 101, abs=TOL)
    assert assoc_of(result, CAR) == pytest.approx(51 / 101, abs=TOL)
    assert assoc_of(result, PERSON) == 0.0
    assert result.s_cls == pytest.approx(1.0, abs=TOL)
    assert result.lstq == pytest.approx(math.sqrt(51 / 101), abs=TOL)
    # One point lower, every frame of both tubes counts: all perfect.
    relaxed = score(frames, min_points=49)
    assert (relaxed.tubes_kept, relaxed.tubes_dropped) == (2, 0)
    assert relaxed.s_assoc == pytest.approx(1.0, abs=TOL)


def test_default_min_points_is_the_benchmarks_50() -> None:
    metric = Panoptic4D()
    metric.add_frame("08", *frame((50, CAR, 1, CAR, 1)))
    assert (metric.compute().tubes_kept, metric.compute().tubes_dropped) == (0, 1)


def test_same_instance_id_in_two_classes_is_two_tubes() -> None:
    # gt car 3 and gt person 3, 4 points each per frame, twice: two tubes of |g| = 8.
    # Predicted with one id 3 (car points as car, person points as person): predicted ids do not carry the class,
    # so |p3| = 16, and TPA = 8 for each: S = 8 * 8/(8 + 16 - 8) / 8 = 1/2 each, S_assoc = 1/2.
    # (One tube of 16 would give 1; predicted tubes split by class would give 1 too.)
    same = frame((4, CAR, 3, CAR, 3), (4, PERSON, 3, PERSON, 3))
    result = score([("00", same), ("00", same)])
    assert result.tubes_kept == 2
    assert assoc_of(result, CAR) == pytest.approx(0.5, abs=TOL)
    assert assoc_of(result, PERSON) == pytest.approx(0.5, abs=TOL)
    assert result.s_assoc == pytest.approx(0.5, abs=TOL)
    # With distinct predicted ids each tube is matched exactly.
    distinct = frame((4, CAR, 3, CAR, 3), (4, PERSON, 3, PERSON, 4))
    assert score([("00", distinct), ("00", distinct)]).s_assoc == pytest.approx(1.0, abs=TOL)


def test_class_flip_keeps_one_predicted_tube() -> None:
    # gt car 1, 4 points per frame; pred id 1 is car in frame 0 and truck in frame 1: one predicted tube of 8, so
    # S_assoc = 1. car: TP 4, FN 4 -> 1/2; truck: FP 4 -> 0; S_cls = (1/2 + 0) / 2 = 1/4; LSTQ = sqrt(1/4) = 1/2.
    result = score([("00", frame((4, CAR, 1, CAR, 1))), ("00", frame((4, CAR, 1, TRUCK, 1)))])
    assert result.s_assoc == pytest.approx(1.0, abs=TOL)
    assert result.s_cls == pytest.approx(0.25, abs=TOL)
    assert result.lstq == pytest.approx(0.5, abs=TOL)


def test_same_ids_in_two_sequences_are_distinct_tubes() -> None:
    # gt car 1 in both sequences (3 + 3 points in "00", 1 + 1 in "01"), predicted 1 and 2: each sequence is perfect,
    # S_assoc = 1 over 2 tubes. One tube across sequences would be |g| = 8 split 6 / 2:
    # (6 * 6/8 + 2 * 2/8) / 8 = 0.625.
    gt_shared = [
        ("00", frame((3, CAR, 1, CAR, 1))), ("01", frame((1, CAR, 1, CAR, 2))),
        ("00", frame((3, CAR, 1, CAR, 1))), ("01", frame((1, CAR, 1, CAR, 2))),
    ]
    result = score(gt_shared)
    assert result.tubes_kept == 2
    assert result.s_assoc == pytest.approx(1.0, abs=TOL)
    # Pred id 1 in both sequences for gt 1 and gt 2: again perfect. One predicted tube of 8 across sequences would
    # give S = 6/8 and 2/8, S_assoc = 1/2.
    pred_shared = [
        ("00", frame((3, CAR, 1, CAR, 1))), ("01", frame((1, CAR, 2, CAR, 1))),
        ("00", frame((3, CAR, 1, CAR, 1))), ("01", frame((1, CAR, 2, CAR, 1))),
    ]
    assert score(pred_shared).s_assoc == pytest.approx(1.0, abs=TOL)
    # Sequences grouped rather than interleaved: the same result.
    assert score(sorted(gt_shared, key=lambda f: f[0])) == result


def test_frame_order_does_not_change_the_result() -> None:
    frames = [
        ("00", frame((6, CAR, 1, CAR, 1), (2, CAR, 2, CAR, 1), (3, ROAD, 0, CAR, 1), (4, PERSON, 1, PERSON, 9))),
        ("00", frame((5, CAR, 1, CAR, 2), (4, CAR, 2, TRUCK, 3), (2, ROAD, 0, ROAD, 0), (1, PERSON, 1, 0, 9))),
        ("00", frame((7, CAR, 1, CAR, 2), (1, CAR, 2, CAR, 3), (5, 0, 0, CAR, 2), (3, PERSON, 1, PERSON, 4))),
        ("00", frame((2, CAR, 1, CAR, 1), (6, CAR, 2, CAR, 3), (4, ROAD, 0, ROAD, 5), (2, PERSON, 1, PERSON, 9))),
    ]
    expected = score(frames, min_points=2)
    for order in ([3, 2, 1, 0], [1, 3, 0, 2], [2, 0, 3, 1]):
        assert score([frames[i] for i in order], min_points=2) == expected
    assert 0 < expected.s_assoc < 1 and 0 < expected.s_cls < 1


def test_no_tubes_and_no_points() -> None:
    stuff_only = score([("00", frame((4, ROAD, 0, ROAD, 0)))])
    assert math.isnan(stuff_only.s_assoc) and math.isnan(stuff_only.lstq)
    assert stuff_only.s_cls == 1.0 and stuff_only.tubes_kept == 0
    empty = Panoptic4D().compute()
    assert math.isnan(empty.s_cls) and math.isnan(empty.lstq)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("gt_semantic", np.array([1, 20]), "0..19"),
    ("pred_semantic", np.array([-1, 2]), "0..19"),
    ("gt_instance", np.array([1, -3]), "0..4294967295"),
    ("pred_instance", np.array([1.0, 2.0]), "integers"),
    ("pred_instance", np.array([1, 2, 3]), "one value per point"),
    ("gt_semantic", np.array([[1, 1]]), "1-D"),
])
def test_rejects_bad_inputs(field: str, value: np.ndarray, message: str) -> None:
    arrays = dict(zip(("gt_semantic", "gt_instance", "pred_semantic", "pred_instance"),
                      frame((2, CAR, 1, CAR, 1)), strict=True))
    arrays[field] = value
    with pytest.raises(ValueError, match=message):
        Panoptic4D().add_frame("00", **arrays)


# ------------------------------------------------------------------------------------------------
# Seeded frames against a point-by-point reference of the same definitions


def _reference(frames: list[tuple[str, Frame]], min_points: int) -> tuple[float, float]:
    things = load_label_map().things
    confusion = np.zeros((20, 20), dtype=np.int64)
    gt_size: Counter = Counter()
    pred_size: Counter = Counter()
    tpa: Counter = Counter()
    for sequence, (gs, gi, ps, pi) in frames:
        points = [(int(a), int(b), int(c), int(d)) for a, b, c, d in zip(gs, gi, ps, pi, strict=True) if a != 0]
        in_frame = Counter((g, i) for g, i, _, _ in points if things[g] and i)
        for g, i, p, j in points:
            confusion[g, p] += 1
            if j:
                pred_size[sequence, j] += 1
            if things[g] and i and in_frame[g, i] > min_points:
                gt_size[sequence, g, i] += 1
                if j:
                    tpa[(sequence, g, i), (sequence, j)] += 1
    scores = []
    for gt, size in gt_size.items():
        inner = sum(t * t / (size + pred_size[p] - t) for (g, p), t in tpa.items() if g == gt)
        scores.append(inner / size)
    tp = np.diag(confusion)
    union = confusion.sum(axis=0) + confusion.sum(axis=1) - tp
    present = [c for c in range(1, 20) if union[c]]
    return sum(scores) / len(scores), sum(tp[c] / union[c] for c in present) / len(present)


def _random_frames(rng: np.random.Generator, sequences: tuple[str, ...], count: int) -> list[tuple[str, Frame]]:
    frames = []
    for k in range(count):
        n = int(rng.integers(20, 40))
        gs = rng.choice([0, CAR, TRUCK, PERSON, ROAD, 13], size=n, p=[0.1, 0.3, 0.15, 0.15, 0.2, 0.1])
        gi = np.where(np.isin(gs, [CAR, TRUCK, PERSON]), rng.integers(0, 4, size=n), 0)
        # The prediction keeps most labels, and moves the rest to another class or id.
        ps = np.where(rng.random(n) < 0.8, gs, rng.choice([0, CAR, TRUCK, ROAD], size=n))
        pi = np.where(rng.random(n) < 0.7, gi + 10 * (gs == PERSON), rng.integers(0, 5, size=n))
        frames.append((sequences[k % len(sequences)], (gs.astype(np.uint8), gi.astype(np.uint32),
                                                       ps.astype(np.uint8), pi.astype(np.uint16))))
    return frames


@pytest.mark.parametrize(("seed", "sequences", "count", "min_points"), [
    (0, ("00",), 6, 2),
    (1, ("00", "01", "02"), 9, 1),
    (2, ("05",), 80, 3),  # more frames than the tallies hold before they merge
])
def test_matches_point_by_point_reference(seed: int, sequences: tuple[str, ...], count: int, min_points: int) -> None:
    frames = _random_frames(np.random.default_rng(seed), sequences, count)
    result = score(frames, min_points=min_points)
    s_assoc, s_cls = _reference(frames, min_points)
    assert result.s_assoc == pytest.approx(s_assoc, abs=TOL)
    assert result.s_cls == pytest.approx(s_cls, abs=TOL)
    assert result.lstq == pytest.approx(math.sqrt(s_assoc * s_cls), abs=TOL)
    assert result.tubes_kept > 1 and 0 < s_assoc < 1
    shuffled = [frames[i] for i in np.random.default_rng(seed + 100).permutation(len(frames))]
    assert score(shuffled, min_points=min_points) == result

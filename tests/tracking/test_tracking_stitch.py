"""The track-ID stitcher on hand-made and seeded synthetic triplet sequences with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from lptpipe.config_files import load_config_file
from lptpipe.errors import ConfigError
from lptpipe.tracking.ids import IdReused, StitchError
from lptpipe.tracking.later_views import LaterViewVote, vote_labels
from lptpipe.tracking.stitch import StitchParams, TrackStitcher, has_track

CAR, PED, TRUCK, ROAD, SIDEWALK = 4, 7, 10, 11, 13


# ----------------------------------------------------------------------------------------------
# Helpers: a scene is a list of scans, each (semantic, true track) per point; true tracks are
# scene-unique integers (0 for stuff and void). A triplet relabels its members with local ids.


def relabel(track: np.ndarray, mapping: dict[int, int]) -> np.ndarray:
    out = np.zeros(track.shape[0], dtype=np.int64)
    for t, local in mapping.items():
        out[track == t] = local
    return out


def triplet_members(scans, k, rng, *, num_scans=3, local_base=1):
    """Members of triplet k, with the true tracks renumbered at random (one local id per track)."""
    first = max(0, k - num_scans + 1)
    tracks = sorted({int(t) for s in range(first, k + 1) for t in np.unique(scans[s][1]) if t > 0})
    perm = rng.permutation(len(tracks)) * 7 + local_base
    mapping = {t: int(p) for t, p in zip(tracks, perm, strict=True)}
    return [(s, scans[s][0], relabel(scans[s][1], mapping)) for s in range(first, k + 1)]


def run_scene(scans, seed=0, params=None, local_base=1):
    rng = np.random.default_rng(seed)
    stitcher = TrackStitcher(params)
    outs = [stitcher.push(triplet_members(scans, k, rng, local_base=local_base)) for k in range(len(scans))]
    return stitcher, outs


def scan(*parts):
    """A scan from (class, true track, point count) parts, points in the order given."""
    sem = np.concatenate([np.full(n, c, dtype=np.uint8) for c, _, n in parts])
    trk = np.concatenate([np.full(n, t, dtype=np.int64) for _, t, n in parts])
    return sem, trk


# ----------------------------------------------------------------------------------------------
# Hand-made sequences


def test_object_seen_in_every_triplet_keeps_its_id_and_stuff_has_none():
    scans = [scan((ROAD, 0, 5), (CAR, 1, 4), (SIDEWALK, 0, 3), (PED, 2, 2)) for _ in range(6)]
    _, outs = run_scene(scans)
    for k, out in enumerate(outs):
        assert out.scan_index == k
        assert out.semantic.dtype == np.uint8 and out.instance.dtype == np.uint16 and out.panoptic.dtype == np.uint16
        np.testing.assert_array_equal(out.semantic, scans[k][0])
        np.testing.assert_array_equal(out.instance, [0] * 5 + [1] * 4 + [0] * 3 + [1] * 2)
        np.testing.assert_array_equal(out.panoptic, [11000] * 5 + [4001] * 4 + [13000] * 3 + [7001] * 2)
    assert [o.new_tracks for o in outs] == [2, 0, 0, 0, 0, 0]
    assert [o.matched for o in outs] == [0, 2, 2, 2, 2, 2]


def test_renumbered_local_ids_do_not_change_the_result():
    rng = np.random.default_rng(3)
    scans = []
    for _ in range(8):
        parts = [(ROAD, 0, 6)] + [(CAR, t, int(rng.integers(2, 6))) for t in (1, 2, 3)] + [(PED, 4, 3)]
        sem, trk = scan(*parts)
        order = rng.permutation(sem.shape[0])
        scans.append((sem[order], trk[order]))
    _, a = run_scene(scans, seed=0)
    _, b = run_scene(scans, seed=99, local_base=10**12)  # other permutations, huge int64 local ids
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.panoptic, y.panoptic)


def test_an_object_that_leaves_and_one_that_enters_get_different_ids():
    # Car 1 is at scans 0..2; car 2 appears at scan 3 on the same point positions.
    scans = [scan((ROAD, 0, 3), (CAR, 1 if s < 3 else 2, 4)) for s in range(6)]
    _, outs = run_scene(scans)
    assert [int(o.panoptic[3]) for o in outs] == [4001, 4001, 4001, 4002, 4002, 4002]


def test_an_object_missing_from_both_shared_scans_starts_a_new_track():
    # Absent from scans 2 and 3: triplet 4 shares only scans 2 and 3 with triplet 3, so no vote reaches it.
    present = [True, True, False, False, True, True]
    scans = [scan((ROAD, 0, 3), (CAR, 1, 4)) if p else scan((ROAD, 0, 7)) for p in present]
    _, outs = run_scene(scans)
    assert int(outs[1].panoptic[3]) == 4001
    assert int(outs[4].panoptic[3]) == 4002 and int(outs[5].panoptic[3]) == 4002
    # A one-scan gap is bridged: triplet 3 shares scan 1, where the car has points, with triplet 2.
    present = [True, True, False, True, True]
    scans = [scan((ROAD, 0, 3), (CAR, 1, 4)) if p else scan((ROAD, 0, 7)) for p in present]
    _, outs = run_scene(scans)
    assert [int(outs[k].panoptic[3]) for k in (0, 1, 3, 4)] == [4001] * 4


def test_class_disagreement_prevents_a_match():
    scans = [scan((ROAD, 0, 2), (CAR, 1, 4)) for _ in range(5)]
    stitcher = TrackStitcher()
    outs = []
    rng = np.random.default_rng(0)
    for k in range(5):
        members = triplet_members(scans, k, rng)
        if k == 2:  # triplet 2 calls the object a truck in all its scans
            members = [(s, np.where(sem == CAR, TRUCK, sem).astype(np.uint8), inst) for s, sem, inst in members]
        outs.append(stitcher.push(members))
    assert [int(o.panoptic[2]) for o in outs] == [4001, 4001, 10001, 4002, 4002]
    assert [o.new_tracks for o in outs] == [1, 0, 1, 1, 0]


def test_two_local_instances_competing_for_one_track_one_to_one():
    # Triplet 0 sees one car of 10 points; triplet 1 splits it into a 6-point and a 4-point instance.
    sem = np.full(10, CAR, dtype=np.uint8)
    stitcher = TrackStitcher()
    stitcher.push([(0, sem, np.full(10, 5))])
    split = np.array([2, 2, 2, 2, 1, 1, 1, 1, 1, 1])  # local id 1 (6 points) appears after local id 2
    out = stitcher.push([(0, sem, split), (1, sem, split)])
    np.testing.assert_array_equal(out.panoptic, [4002] * 4 + [4001] * 6)
    assert (out.matched, out.new_tracks) == (1, 1)


def test_equal_overlaps_go_to_the_local_instance_that_comes_first():
    sem = np.full(10, CAR, dtype=np.uint8)
    stitcher = TrackStitcher()
    stitcher.push([(0, sem, np.full(10, 3))])
    halves = np.array([9] * 5 + [4] * 5)  # both IoU 0.5 and 5 points: the instance seen first (9) wins
    out = stitcher.push([(0, sem, halves), (1, sem, halves)])
    np.testing.assert_array_equal(out.panoptic, [4001] * 5 + [4002] * 5)


def test_a_merge_keeps_the_larger_track_and_drops_the_other():
    sem = np.full(10, CAR, dtype=np.uint8)
    stitcher = TrackStitcher()
    first = stitcher.push([(0, sem, np.array([1] * 4 + [2] * 6))])
    np.testing.assert_array_equal(first.panoptic, [4001] * 4 + [4002] * 6)
    merged = stitcher.push([(0, sem, np.full(10, 8)), (1, sem, np.full(10, 8))])
    np.testing.assert_array_equal(merged.panoptic, [4002] * 10)  # IoU 0.6 with track 2 beats 0.4 with track 1
    assert (merged.matched, merged.new_tracks) == (1, 0)


def test_iou_threshold_and_min_overlap_points():
    sem = np.full(10, CAR, dtype=np.uint8)
    prev = np.array([1] * 10)
    small = np.array([3] * 2 + [0] * 8)  # 2 of the track's 10 points: IoU 0.2
    small_sem = np.where(small > 0, CAR, ROAD).astype(np.uint8)
    for threshold, expected in ((0.3, 4002), (0.15, 4001)):
        stitcher = TrackStitcher(StitchParams(iou_threshold=threshold))
        stitcher.push([(0, sem, prev)])
        out = stitcher.push([(0, small_sem, small), (1, small_sem, small)])
        assert int(out.panoptic[0]) == expected
    for min_points, expected in ((2, 4001), (3, 4002)):
        stitcher = TrackStitcher(StitchParams(iou_threshold=0.1, min_overlap_points=min_points))
        stitcher.push([(0, sem, prev)])
        out = stitcher.push([(0, small_sem, small), (1, small_sem, small)])
        assert int(out.panoptic[0]) == expected


def test_scene_start_with_one_and_two_members_and_what_is_kept():
    scans = [scan((ROAD, 0, 2), (CAR, 1, 3)) for _ in range(4)]
    stitcher = TrackStitcher()
    rng = np.random.default_rng(1)
    kept = []
    for k in range(4):
        members = triplet_members(scans, k, rng)
        assert len(members) == min(k + 1, 3)
        out = stitcher.push(members)
        assert int(out.panoptic[2]) == 4001
        kept.append(stitcher.summary().stored_scans)
    assert kept == [(0,), (0, 1), (1, 2), (2, 3)]


def test_id_exhaustion_reuses_the_longest_unseen_id_and_says_so():
    # 50 new cars of 3 points in every scan, each seen in that scan only; 20 scans make 1000 tracks.
    per_scan, points = 50, 3
    scans = []
    for s in range(22):
        tracks = np.repeat(np.arange(per_scan) + 1 + s * per_scan, points)
        scans.append((np.full(tracks.shape[0], CAR, dtype=np.uint8), tracks))
    stitcher, outs = run_scene(scans)
    first_ids = [int(o.instance[0]) for o in outs]
    assert first_ids[:19] == [1 + 50 * s for s in range(19)]
    # Scan 19: 49 fresh ids 951..999, then the 1000th track takes id 1, unseen since keyframe 2.
    ids19 = outs[19].instance[::points].tolist()
    assert ids19 == [*range(951, 1000), 1]
    assert outs[19].events == (IdReused(scan_index=19, semantic_class=CAR, track_id=1, unseen_since=2),)
    assert "id 1 given again" in outs[19].events[0].message
    # Scan 20: ids 2..50 (unseen since 2), then 51 (scan 1's cars, unseen since 3); all distinct in triplet 20.
    assert outs[20].instance[::points].tolist() == list(range(2, 52))
    assert [e.unseen_since for e in outs[20].events] == [2] * 49 + [3]
    busy = np.concatenate([outs[k].instance for k in (18, 19, 20)])
    assert np.unique(busy).shape[0] == 150
    assert stitcher.summary().ids_reused == 1 + 50 + 50
    assert stitcher.summary().ids_used == {CAR: 999}


def test_more_instances_of_a_class_than_ids_in_one_triplet_is_an_error():
    stitcher = TrackStitcher(max_id=4)
    sem = np.full(5, CAR, dtype=np.uint8)
    with pytest.raises(StitchError, match="more than 4 instances of class 4"):
        stitcher.push([(0, sem, np.arange(1, 6))])


def test_contract_violations_are_clear_errors():
    sem = np.full(4, CAR, dtype=np.uint8)
    stitcher = TrackStitcher()
    stitcher.push([(0, sem, np.array([1, 1, 2, 2]))])
    with pytest.raises(StitchError, match="scan 0 has 3 points here but 4"):
        stitcher.push([(0, sem[:3], np.array([1, 1, 1])), (1, sem, np.array([1, 1, 1, 1]))])
    with pytest.raises(StitchError, match="local instance 7 has points of class 4 and of class 7"):
        TrackStitcher().push([(0, np.array([CAR, PED], dtype=np.uint8), np.array([7, 7]))])
    with pytest.raises(StitchError, match="oldest first"):
        TrackStitcher().push([(1, sem, np.zeros(4, int)), (0, sem, np.zeros(4, int))])
    with pytest.raises(StitchError, match="scene order"):
        stitcher.push([(0, sem, np.zeros(4, int))])
    with pytest.raises(StitchError, match=r"semantic classes must lie in 0\.\.16"):
        TrackStitcher().push([(0, np.array([17], dtype=np.uint8), np.array([0]))])


def test_params_come_from_the_stage_manifest():
    section = load_config_file("stages.toml")["stitch"]
    params = StitchParams.from_mapping(section)
    assert params.iou_threshold == section["iou_threshold"]
    assert params.min_overlap_points == section["min_overlap_points"]
    assert StitchParams() == params  # the dataclass defaults match the manifest
    with pytest.raises(ConfigError, match="unknown parameter"):
        StitchParams.from_mapping({"iou": 0.5})
    with pytest.raises(ConfigError, match=r"\[0, 1\)"):
        StitchParams(iou_threshold=1.5)
    with pytest.raises(ConfigError, match="at least 1"):
        StitchParams(min_overlap_points=0)
    assert params.bridge_missed_triplet is section["bridge_missed_triplet"] is False
    with pytest.raises(ConfigError, match="true or false"):
        StitchParams.from_mapping({"bridge_missed_triplet": "yes"})


# ----------------------------------------------------------------------------------------------
# bridge_missed_triplet: a track survives one triplet that misses its object


def run_with_misses(scans, missed, params, seed=0):
    """run_scene, except that the triplets in `missed` label every thing point of theirs as void."""
    rng = np.random.default_rng(seed)
    stitcher = TrackStitcher(params)
    outs = []
    for k in range(len(scans)):
        members = triplet_members(scans, k, rng)
        if k in missed:
            members = [(s, np.where(inst > 0, 0, sem).astype(np.uint8), np.zeros_like(inst))
                       for s, sem, inst in members]
        outs.append(stitcher.push(members))
    return outs


def test_bridging_continues_a_track_through_one_triplet_that_missed_it():
    scans = [scan((ROAD, 0, 3), (CAR, 1, 4), (PED, 2, 2)) for _ in range(7)]
    plain = run_with_misses(scans, {3}, StitchParams())
    bridged = run_with_misses(scans, {3}, StitchParams(bridge_missed_triplet=True))
    # Without it, triplet 4 shares scans 2 and 3 with triplet 3, which saw nothing there: new tracks.
    assert [int(o.panoptic[3]) for o in plain] == [4001, 4001, 4001, 0, 4002, 4002, 4002]
    assert [int(o.panoptic[7]) for o in plain] == [7001, 7001, 7001, 0, 7002, 7002, 7002]
    # With it, triplet 3 keeps triplet 2's tracks on scan 2, which triplet 4 still holds.
    assert [int(o.panoptic[3]) for o in bridged] == [4001, 4001, 4001, 0, 4001, 4001, 4001]
    assert [int(o.panoptic[7]) for o in bridged] == [7001, 7001, 7001, 0, 7001, 7001, 7001]
    assert [o.new_tracks for o in bridged] == [2, 0, 0, 0, 0, 0, 0]
    # The missed triplet's own scan is what it saw, bridged or not.
    np.testing.assert_array_equal(bridged[3].panoptic, plain[3].panoptic)
    # Two missed triplets in a row share no scan with both sides: a new track, as without bridging.
    twice = run_with_misses(scans, {3, 4}, StitchParams(bridge_missed_triplet=True))
    assert [int(o.panoptic[3]) for o in twice] == [4001, 4001, 4001, 0, 0, 4002, 4002]


def test_bridging_one_car_while_another_appears_in_the_triplet_that_missed_the_first():
    # Points 3..6 are car 1 in every scan; points 7..9 are road until scan 3, then car 2.
    scans = [scan((ROAD, 0, 3), (CAR, 1, 4), (CAR if s >= 3 else ROAD, 2 if s >= 3 else 0, 3)) for s in range(6)]
    car_1 = np.zeros(10, bool)
    car_1[3:7] = True
    rng = np.random.default_rng(0)
    stitcher = TrackStitcher(StitchParams(bridge_missed_triplet=True))
    outs = []
    for k in range(len(scans)):
        members = triplet_members(scans, k, rng)
        if k == 3:  # car 1 is missed, car 2 is seen
            members = [(s, np.where(car_1, ROAD, sem).astype(np.uint8), np.where(car_1, 0, inst))
                       for s, sem, inst in members]
        outs.append(stitcher.push(members))
    assert [int(o.panoptic[3]) for o in outs] == [4001, 4001, 4001, 11000, 4001, 4001]
    assert [int(o.panoptic[7]) for o in outs] == [11000] * 3 + [4002] * 3
    assert [o.new_tracks for o in outs] == [1, 0, 0, 1, 0, 0]


def test_bridging_takes_back_only_points_the_newer_triplet_left_without_a_track():
    # Triplet 3 calls the car a pedestrian (a track of its own, 7001): car track 1 is lost, but its points
    # of scan 2 carry the pedestrian now and are not given back, so triplet 4's car starts a new track.
    scans = [scan((ROAD, 0, 3), (CAR, 1, 4)) for _ in range(6)]
    for params in (StitchParams(), StitchParams(bridge_missed_triplet=True)):
        rng = np.random.default_rng(0)
        stitcher = TrackStitcher(params)
        outs = []
        for k in range(len(scans)):
            members = triplet_members(scans, k, rng)
            if k == 3:
                members = [(s, np.where(inst > 0, PED, sem).astype(np.uint8), inst) for s, sem, inst in members]
            outs.append(stitcher.push(members))
        assert [int(o.panoptic[3]) for o in outs] == [4001, 4001, 4001, 7001, 4002, 4002]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bridging_joins_tracks_broken_by_missed_triplets_and_joins_nothing_else(seed):
    """Seeded scenes where each triplet misses each object with probability 0.2 (a network that does
    not find an object in one triplet finds it in none of the triplet's scans)."""
    scans, _ = synthetic_scene(seed)
    rng = np.random.default_rng(seed + 10)
    misses = rng.random((len(scans), 31)) < 0.2  # misses[k, t]: triplet k misses true track t
    labels_of_true = {}
    for bridge in (False, True):
        perm_rng = np.random.default_rng(seed)
        stitcher = TrackStitcher(StitchParams(bridge_missed_triplet=bridge))
        true_of_label: dict[int, set[int]] = {}
        label_of_true: dict[int, set[int]] = {}
        for k in range(len(scans)):
            members = []
            for s, sem, inst in triplet_members(scans, k, perm_rng):
                missed = misses[k, scans[s][1]] & (scans[s][1] > 0)
                members.append((s, np.where(missed, 0, sem).astype(np.uint8), np.where(missed, 0, inst)))
            out = stitcher.push(members)
            trk = scans[k][1]
            found = (trk > 0) & (out.instance > 0)
            for t, label in np.unique(np.stack([trk[found], out.panoptic[found].astype(np.int64)]), axis=1).T.tolist():
                true_of_label.setdefault(label, set()).add(t)
                label_of_true.setdefault(t, set()).add(label)
        assert all(len(v) == 1 for v in true_of_label.values())  # a label never spans two true tracks
        labels_of_true[bridge] = sum(len(v) for v in label_of_true.values())
    # Each track breaks at every run of missed triplets without bridging, only at runs of two or more with it.
    assert labels_of_true[True] < labels_of_true[False] - 10


# ----------------------------------------------------------------------------------------------
# Seeded synthetic scenes


def synthetic_scene(seed, *, num_scans=40, num_objects=30, drop=0.0):
    """Objects with contiguous lifetimes moving through the scans; points shuffled in every scan.

    Returns scans (semantic, true track) and a function that labels one triplet with noise: each
    triplet independently drops a fraction of the thing points to void, as a network would.
    """
    rng = np.random.default_rng(seed)
    classes = rng.choice([1, 2, 4, 4, 4, 7, 7, 8, 10], size=num_objects)
    start = rng.integers(0, num_scans - 1, size=num_objects)
    length = rng.integers(1, num_scans, size=num_objects)
    scans = []
    for s in range(num_scans):
        alive = np.flatnonzero((start <= s) & (s < start + length))
        parts = [(int(c), 0, int(rng.integers(20, 60))) for c in (11, 13, 14, 15, 16)]
        parts += [(int(classes[o]), int(o) + 1, int(rng.integers(4, 40))) for o in alive]
        parts.append((0, 0, 10))
        sem, trk = scan(*parts)
        order = rng.permutation(sem.shape[0])
        scans.append((sem[order], trk[order]))
    return scans, classes


def run_noisy(scans, seed, drop, params=None):
    rng = np.random.default_rng(seed)
    stitcher = TrackStitcher(params)
    outs = []
    for k in range(len(scans)):
        members = []
        for s, sem, inst in triplet_members(scans, k, rng):
            lost = (inst > 0) & (rng.random(inst.shape[0]) < drop)
            members.append((s, np.where(lost, 0, sem).astype(np.uint8), np.where(lost, 0, inst)))
        outs.append(stitcher.push(members))
    return stitcher, outs


@pytest.mark.parametrize("drop", [0.0, 0.15])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovered_ids_are_a_one_to_one_relabeling_of_the_true_tracks(seed, drop):
    scans, classes = synthetic_scene(seed)
    _, outs = run_noisy(scans, seed + 100, drop)
    true_of_label: dict[int, set[int]] = {}
    label_of_true: dict[int, set[int]] = {}
    for (sem, trk), out in zip(scans, outs, strict=True):
        np.testing.assert_array_equal(out.panoptic, out.semantic.astype(np.int64) * 1000 + out.instance)
        kept = out.semantic > 0
        np.testing.assert_array_equal(out.semantic[kept], sem[kept])  # only the dropped points changed class
        assert not out.instance[sem >= 11].any()
        things = (trk > 0) & kept
        assert out.instance[things].all()
        pairs = np.unique(np.stack([trk[things], out.panoptic[things].astype(np.int64)]), axis=1)
        for t, label in pairs.T.tolist():
            true_of_label.setdefault(label, set()).add(t)
            label_of_true.setdefault(t, set()).add(label)
    assert all(len(v) == 1 for v in true_of_label.values())
    assert all(len(v) == 1 for v in label_of_true.values())
    # Each class numbers its tracks 1..n with no gap: one id per true track, none wasted.
    for c in np.unique(classes):
        ids = sorted(label % 1000 for label in true_of_label if label // 1000 == c)
        assert ids == list(range(1, len(ids) + 1))
    assert len(label_of_true) >= 20


def test_same_input_gives_identical_output():
    scans, _ = synthetic_scene(5)
    _, a = run_noisy(scans, 7, 0.2)
    _, b = run_noisy(scans, 7, 0.2)
    assert b"".join(o.panoptic.tobytes() for o in a) == b"".join(o.panoptic.tobytes() for o in b)
    assert [o.events for o in a] == [o.events for o in b]


def test_state_stays_bounded_over_a_300_triplet_scene():
    n = 2000
    stitcher = TrackStitcher()
    sizes = []
    for k in range(300):
        # 40 objects live about 20 scans each, so over the scene some 600 tracks come and go.
        members = []
        for s in range(max(0, k - 2), k + 1):
            sem = np.full(n, ROAD, dtype=np.uint8)
            inst = np.zeros(n, dtype=np.int64)
            for j in range(40):
                track = (s + j * 5) // 20 * 40 + j  # changes every 20 scans, staggered by object
                sem[j * 50:(j + 1) * 50] = CAR
                inst[j * 50:(j + 1) * 50] = track * 3 + k + 1  # local ids differ per triplet
            members.append((s, sem, inst))
        out = stitcher.push(members)
        assert out.instance[:2000:50].all()
        sizes.append(stitcher.summary())
    final = sizes[-1]
    assert final.triplets == 300
    assert final.stored_scans == (298, 299) and final.stored_points == 2 * n
    assert len({s.state_nbytes for s in sizes[2:]}) == 1  # constant once the triplets are full
    assert final.state_nbytes <= 2 * n * 2 + 17 * 1000 * 8 + 17 * 8
    assert final.ids_used[CAR] > 500 and final.ids_reused == 0


# ----------------------------------------------------------------------------------------------
# later_view_vote: scan k's labels from triplets k, k+1 and k+2


def stitch_and_vote(scans, params, num_later, *, missed=(), relabel_in=None, seed=0, drop=0.0):
    """run_with_misses (and run_noisy's random drops) with the outputs through LaterViewVote(num_later).

    relabel_in: {triplet: (true track, class)}: that triplet gives the track's points this class instead."""
    rng = np.random.default_rng(seed)
    stitcher = TrackStitcher(params)
    vote = LaterViewVote(num_later)
    written = []
    for k in range(len(scans)):
        members = []
        for s, sem, inst in triplet_members(scans, k, rng):
            lost = (inst > 0) & ((k in missed) | (rng.random(inst.shape[0]) < drop))
            sem = np.where(lost, 0, sem).astype(np.uint8)
            if relabel_in and k in relabel_in:
                track, cls = relabel_in[k]
                sem = np.where(scans[s][1] == track, cls, sem).astype(np.uint8)
            members.append((s, sem, np.where(lost, 0, inst)))
        stitched = stitcher.push(members)
        assert [s for s, _ in stitched.members] == [s for s, _, _ in members]
        np.testing.assert_array_equal(stitched.members[-1][1], stitched.panoptic)
        ready = vote.push(stitched.scan_index, stitched.members)
        # A scan comes out num_later triplets after its own, in order.
        assert [s for s, _ in ready] == ([k - num_later] if k >= num_later else [])
        written += ready
    tail = vote.finish()
    assert [s for s, _ in tail] == list(range(max(0, len(scans) - num_later), len(scans)))
    assert vote.finish() == []
    return [label for _, label in written + tail]


def test_vote_labels_by_hand():
    #               car 1  road   void  void  car 0  ped 2  car 1  road   car 1
    own = np.array([4001, 11000, 0, 0, 4000, 7002, 4001, 11000, 4001], dtype=np.uint16)
    a = np.array([4003, 4001, 4001, 11000, 4005, 4006, 4003, 4001, 4001], dtype=np.uint16)
    b = np.array([4003, 4001, 4002, 4002, 4005, 4007, 11000, 4001, 11000], dtype=np.uint16)
    # Both later views agree: the track wins over a track (0) or a thing without id (4), never over stuff
    # (1, 7). Void takes the first later track (2: the nearer view's; 3: the farther one's, as the nearer
    # one is stuff). One later view against the own: the own stays (5, 6, 8).
    np.testing.assert_array_equal(vote_labels(own, [a, b], 10),
                                  [4003, 11000, 4001, 4002, 4005, 7002, 4001, 11000, 4001])
    # With one later view there is no vote, only the void fill; with none the own labels pass.
    np.testing.assert_array_equal(vote_labels(own, [a], 10), [4001, 11000, 4001, 0, 4000, 7002, 4001, 11000, 4001])
    np.testing.assert_array_equal(vote_labels(own, [], 10), own)
    assert vote_labels(own, [a, b], 10).dtype == np.uint16
    with pytest.raises(ValueError, match="holds 2 points where the scan has 9"):
        vote_labels(own, [a, b[:2]], 10)


def test_vote_gives_a_missed_triplet_its_scan_from_the_later_ones():
    scans = [scan((ROAD, 0, 3), (CAR, 1, 4), (PED, 2, 2)) for _ in range(7)]
    bridged = StitchParams(bridge_missed_triplet=True)
    unvoted = [o.panoptic for o in run_with_misses(scans, {3}, bridged)]
    for labels in (unvoted, stitch_and_vote(scans, bridged, 0, missed={3})):
        assert [int(x[3]) for x in labels] == [4001, 4001, 4001, 0, 4001, 4001, 4001]
    # Triplet 4 holds scan 3 and continues track 1 there (bridged): scan 3 takes it.
    for num_later in (1, 2):
        labels = stitch_and_vote(scans, bridged, num_later, missed={3})
        assert [int(x[3]) for x in labels] == [4001] * 7
        assert [int(x[7]) for x in labels] == [7001] * 7
        assert [int(x[0]) for x in labels] == [11000] * 7
    # Two missed triplets: scan 3 is held by triplet 5 (the second later view), which starts track 2.
    twice = stitch_and_vote(scans, bridged, 1, missed={3, 4})
    assert [int(x[3]) for x in twice] == [4001, 4001, 4001, 0, 4002, 4002, 4002]
    twice = stitch_and_vote(scans, bridged, 2, missed={3, 4})
    assert [int(x[3]) for x in twice] == [4001, 4001, 4001, 4002, 4002, 4002, 4002]


def test_vote_outvotes_a_class_confused_in_one_triplet():
    # Triplet 3 calls car 1 a truck on all its scans. Triplet 4 then shares only trucks with it, so its car
    # starts track 2, with or without the vote; without it scan 3 is a truck, with it the car that both
    # later triplets see there.
    scans = [scan((ROAD, 0, 3), (CAR, 1, 4)) for _ in range(7)]
    plain = stitch_and_vote(scans, StitchParams(), 0, relabel_in={3: (1, TRUCK)})
    voted = stitch_and_vote(scans, StitchParams(), 2, relabel_in={3: (1, TRUCK)})
    assert [int(x[3]) for x in plain] == [4001, 4001, 4001, 10001, 4002, 4002, 4002]
    assert [int(x[3]) for x in voted] == [4001, 4001, 4001, 4002, 4002, 4002, 4002]
    # Scan 2's later views disagree (triplet 3's truck, triplet 4's track 2): its own car 1 stays.
    assert all(int(x[0]) == 11000 for x in voted)


@pytest.mark.parametrize("seed", [0, 1])
def test_vote_recovers_dropped_points_with_their_own_ids(seed):
    scans, _ = synthetic_scene(seed)
    untracked = {}
    for num_later in (0, 1, 2):
        labels = stitch_and_vote(scans, StitchParams(), num_later, seed=seed + 100, drop=0.15)
        label_of_true: dict[int, set[int]] = {}
        true_of_label: dict[int, set[int]] = {}
        count = 0
        for (sem, trk), label in zip(scans, labels, strict=True):
            things = trk > 0
            tracked = has_track(label, 10)
            assert not tracked[~things].any()  # nothing is voted onto stuff or void
            count += int(np.count_nonzero(things & ~tracked))
            both = things & tracked
            np.testing.assert_array_equal(label[both].astype(np.int64) // 1000, sem[both])
            for t, lab in np.unique(np.stack([trk[both], label[both].astype(np.int64)]), axis=1).T.tolist():
                label_of_true.setdefault(t, set()).add(lab)
                true_of_label.setdefault(lab, set()).add(t)
        assert all(len(v) == 1 for v in label_of_true.values())
        assert all(len(v) == 1 for v in true_of_label.values())
        untracked[num_later] = count
    # Each later view recovers most of the points a triplet dropped at random (15 % -> ~2 % -> ~0.3 %).
    assert untracked[1] < 0.25 * untracked[0]
    assert untracked[2] < 0.4 * untracked[1]


def test_later_view_vote_params():
    assert StitchParams().later_view_vote is False
    assert StitchParams.from_mapping({"later_view_vote": True}).later_view_vote is True
    assert load_config_file("stages.toml")["stitch"]["later_view_vote"] is False
    with pytest.raises(ConfigError, match="later_view_vote must be true or false"):
        StitchParams.from_mapping({"later_view_vote": 1})
    with pytest.raises(ConfigError, match="must be an integer >= 0"):
        LaterViewVote(-1)

"""The SemanticKITTI 4D panoptic submission (lptpipe/submission/kitti.py): writing, renumbering, validating."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from lptpipe.data.kitti import KittiReader, LabelMap, load_label_map
from lptpipe.submission.kitti import (
    MAX_OBJECTS,
    prediction_path,
    predictions_dir,
    validate_kitti_submission,
    write_kitti_predictions,
)
from lptpipe.submission.validator import Problem
from lptpipe.submission.writer import SubmissionError

SEQUENCES = ("00", "01")
SCANS = 3
POINTS = 300
# unlabeled, car, moving-car, person, bicycle, road, sidewalk, building, vegetation
GT_RAW = np.array([0, 10, 252, 30, 11, 40, 48, 50, 70], dtype=np.uint32)
TR_ROWS = "0 -1 0 0 0 0 -1 0 1 0 0 -1"  # LiDAR x forward, y left, z up -> camera x right, y down, z forward


def write_layout(root: Path, sequences: tuple[str, ...] = SEQUENCES, scans: int = SCANS, points: int = POINTS,
                 seed: int = 0) -> Path:
    """A SemanticKITTI root: per sequence, scans of random points, labels of GT_RAW ids with instance ids 0..5 on
    every class (stuff too, which a submission must drop), poses 1 m apart, calib.txt and times 0.1 s apart."""
    rng = np.random.default_rng(seed)
    for name in sequences:
        folder = root / "sequences" / name
        (folder / "velodyne").mkdir(parents=True)
        (folder / "labels").mkdir()
        for i in range(scans):
            rng.normal(scale=10.0, size=(points, 4)).astype("<f4").tofile(folder / "velodyne" / f"{i:06d}.bin")
            semantic = rng.choice(GT_RAW, size=points)
            instance = rng.integers(0, 6, size=points, dtype=np.uint32)
            ((instance << 16) | semantic).astype("<u4").tofile(folder / "labels" / f"{i:06d}.label")
        (folder / "poses.txt").write_text("".join(f"1 0 0 0 0 1 0 0 0 0 1 {i}\n" for i in range(scans)),
                                          encoding="utf-8")
        intrinsics = "718.856 0 607.19 0 0 718.856 185.2 0 0 0 1 0"
        (folder / "calib.txt").write_text("".join(f"P{k}: {intrinsics}\n" for k in range(4)) + f"Tr: {TR_ROWS}\n",
                                          encoding="utf-8")
        (folder / "times.txt").write_text("".join(f"{0.1 * i!r}\n" for i in range(scans)), encoding="utf-8")
    return root


@pytest.fixture(scope="module")
def label_map() -> LabelMap:
    return load_label_map()


def ground_truth(reader: KittiReader, sequence: str, label_map: LabelMap):
    """(scan index, learning classes, instance ids) of a sequence's labels: a perfect prediction."""
    for scan in reader.sequence(sequence).scans:
        semantic, instance = scan.load_labels()
        yield scan.index, label_map.to_learning(semantic), instance


def read_prediction(path: Path) -> tuple[np.ndarray, np.ndarray]:
    values = np.fromfile(path, dtype="<u4")
    return values & 0xFFFF, values >> 16


@pytest.fixture
def submission(tmp_path, label_map) -> tuple[Path, KittiReader]:
    """Predictions of both sequences written from the ground truth, under tmp_path/out."""
    reader = KittiReader(write_layout(tmp_path / "kitti"), label_map=label_map)
    out = tmp_path / "out"
    for name in SEQUENCES:
        write_kitti_predictions(out, reader, name, ground_truth(reader, name, label_map), label_map)
    return out, reader


def validate(out: Path, reader: KittiReader, label_map: LabelMap, **kwargs) -> list[Problem]:
    return validate_kitti_submission(out, reader, SEQUENCES, label_map, **kwargs)


# --------------------------------------------------------------------------------------------
# Writing


def test_written_files_hold_raw_ids_and_renumbered_instances(tmp_path, label_map):
    reader = KittiReader(write_layout(tmp_path / "kitti"), label_map=label_map)
    out = tmp_path / "out"
    for name in SEQUENCES:
        written = write_kitti_predictions(out, reader, name, ground_truth(reader, name, label_map), label_map)
        assert written == [prediction_path(out, name, i) for i in range(SCANS)]
        assert sorted(p.name for p in predictions_dir(out, name).iterdir()) == [p.name for p in written]

        numbers: dict[tuple[int, int], int] = {}  # (class, ground-truth id) -> the written id
        order: list[int] = []  # written ids in order of first appearance over the sequence
        for scan, path in zip(reader.sequence(name).scans, written, strict=True):
            semantic, gt_instance = scan.load_labels()
            learning = label_map.to_learning(semantic)
            raw, instance = read_prediction(path)
            assert raw.size == POINTS
            np.testing.assert_array_equal(raw, label_map.to_raw(learning))
            assert 252 in semantic and 252 not in raw  # moving-car is written as car's raw id
            thing = label_map.is_thing(learning)
            assert not instance[~thing].any() and not instance[gt_instance == 0].any()
            objects = thing & (gt_instance != 0)
            assert instance[objects].all()
            for cls, gt_id, number in zip(learning[objects], gt_instance[objects], instance[objects], strict=True):
                assert numbers.setdefault((int(cls), int(gt_id)), int(number)) == number
                if number not in order:
                    order.append(int(number))
        assert len(set(numbers.values())) == len(numbers)  # one number per (class, id): unique across classes
        assert order == list(range(1, len(numbers) + 1))
        assert len({gt_id for _, gt_id in numbers}) < len(numbers)  # the case at hand: ids shared by classes


def test_renumbering_by_hand(tmp_path, label_map):
    car, person, road = (label_map.class_names.index(n) for n in ("car", "person", "road"))
    reader = KittiReader(write_layout(tmp_path / "kitti", sequences=("00",), points=4), label_map=label_map)
    big = 4_000_000_000  # a tracker's id far above 16 bits
    scans = [
        ([car, person, road, car], [5, 5, 0, 7]),  # (car, 5) and (person, 5): two objects
        ([road, car, person, car], [3, big, 0, 5]),  # road's id is dropped; (person, 0) is no instance
        ([car, person, car, road], [7, 5, 0, 2]),  # (car, 7) again: the number it had in scan 0
    ]
    labels = [(i, np.array(c, dtype=np.uint8), np.array(d, dtype=np.uint64)) for i, (c, d) in enumerate(scans)]
    written = write_kitti_predictions(tmp_path / "out", reader, "00", labels, label_map)
    got = [read_prediction(p) for p in written]
    np.testing.assert_array_equal(got[0][0], [10, 30, 40, 10])
    np.testing.assert_array_equal(got[1][0], [40, 10, 30, 10])
    np.testing.assert_array_equal(got[2][0], [10, 30, 10, 40])
    np.testing.assert_array_equal(got[0][1], [1, 2, 0, 3])
    np.testing.assert_array_equal(got[1][1], [0, 4, 0, 1])
    np.testing.assert_array_equal(got[2][1], [3, 2, 0, 0])
    assert validate_kitti_submission(tmp_path / "out", reader, ["00"], label_map) == []


def test_writing_refusals_name_the_scan(tmp_path, label_map):
    reader = KittiReader(write_layout(tmp_path / "kitti", sequences=("00",)), label_map=label_map)
    scan = reader.sequence("00").scans[1]
    out = tmp_path / "out"
    good_classes, good_ids = np.ones(POINTS, dtype=np.uint8), np.zeros(POINTS, dtype=np.int64)
    where = re.escape(str(scan.path))
    cases = [
        (good_classes[:-1], good_ids, rf"{where}: 299 learning classes for a scan of 300 points"),
        (good_classes, np.zeros(POINTS + 1, dtype=np.int64), rf"{where}: 301 instance ids for a scan of 300 points"),
        (good_classes.reshape(2, -1), good_ids, rf"{where}: learning classes must be 1-D"),
        (np.full(POINTS, 20), good_ids, rf"{where}: learning ids must be 0\.\.19"),
        (good_classes.astype(np.float32), good_ids, rf"{where}: learning ids must be integers"),
        (good_classes, np.full(POINTS, -1), rf"{where}: instance ids must be 0\.\.4294967295 .* from -1 to -1"),
        (good_classes, np.full(POINTS, 1 << 40), rf"{where}: instance ids must be 0\.\.4294967295"),
        (good_classes, good_ids.astype(np.float64), rf"{where}: instance ids must be integers, got dtype float64"),
    ]
    for classes, ids, match in cases:
        with pytest.raises(SubmissionError, match=match):
            write_kitti_predictions(out, reader, "00", [(1, classes, ids)], label_map)
    assert list(predictions_dir(out, "00").iterdir()) == []  # refused before anything is written

    with pytest.raises(SubmissionError, match=r"sequence 00: scan 000000 was given twice"):
        write_kitti_predictions(out, reader, "00", [(0, good_classes, good_ids)] * 2, label_map)
    with pytest.raises(SubmissionError, match=r"sequence 00: no scan 3 \(it has 3 scans, 0 to 2\)"):
        write_kitti_predictions(out, reader, "00", [(3, good_classes, good_ids)], label_map)


def test_a_refusal_midway_leaves_whole_files_only(tmp_path, label_map):
    reader = KittiReader(write_layout(tmp_path / "kitti", sequences=("00",)), label_map=label_map)
    out = tmp_path / "out"
    ids = np.arange(POINTS, dtype=np.int64)
    labels = [(0, np.ones(POINTS, dtype=np.uint8), ids), (1, np.ones(POINTS - 1, dtype=np.uint8), ids)]
    with pytest.raises(SubmissionError, match="299 learning classes"):
        write_kitti_predictions(out, reader, "00", labels, label_map)
    files = list(predictions_dir(out, "00").iterdir())
    assert [p.name for p in files] == ["000000.label"]  # no temporary left behind
    raw, instance = read_prediction(files[0])
    np.testing.assert_array_equal(raw, np.full(POINTS, 10))
    np.testing.assert_array_equal(instance, np.arange(POINTS))  # id 0 is no instance; 1.. keep their order


def test_more_than_65535_objects_is_refused_naming_the_sequence(tmp_path, label_map):
    n = MAX_OBJECTS + 1
    reader = KittiReader(write_layout(tmp_path / "kitti", sequences=("07",), scans=1, points=n), label_map=label_map)
    out = tmp_path / "out"
    labels = [(0, np.ones(n, dtype=np.uint8), np.arange(1, n + 1, dtype=np.uint32))]
    with pytest.raises(SubmissionError, match=r"sequence 07: more than 65535 objects .* the 65536th first appears "
                                              r"in .*000000\.bin"):
        write_kitti_predictions(out, reader, "07", labels, label_map)
    assert not prediction_path(out, "07", 0).exists()
    # One object fewer fits: ids 1..65535, the last in the top of the 16 bits.
    labels = [(0, np.ones(n, dtype=np.uint8), np.arange(n, dtype=np.uint32))]
    (path,) = write_kitti_predictions(out, reader, "07", labels, label_map)
    assert int(read_prediction(path)[1].max()) == MAX_OBJECTS


# --------------------------------------------------------------------------------------------
# Validating


def test_ground_truth_submission_is_valid(submission, label_map):
    out, reader = submission
    assert validate(out, reader, label_map) == []


def one_problem(problems: list[Problem], path: Path, kind: str, match: str) -> Problem:
    assert len(problems) == 1, problems
    (p,) = problems
    assert p.path == path and p.kind == kind, p
    assert re.search(match, p.message), p.message
    return p


def test_missing_file_and_folder(submission, label_map):
    out, reader = submission
    path = prediction_path(out, "01", 1)
    path.unlink()
    one_problem(validate(out, reader, label_map), path, "missing file",
                r"^missing: scan 1 of sequence 01 has no predictions$")
    shutil.rmtree(predictions_dir(out, "01"))
    one_problem(validate(out, reader, label_map), predictions_dir(out, "01"), "missing folder",
                r"folder not found: all 3 prediction files of sequence 01 are missing")
    assert validate_kitti_submission(out / "nowhere", reader, SEQUENCES, label_map) == [
        Problem(out / "nowhere", "submission folder not found", "missing folder")]


def test_extra_files_are_named(submission, label_map):
    out, reader = submission
    folder = predictions_dir(out, "00")
    shutil.copy(folder / "000000.label", folder / "000003.label")
    (folder / "notes.txt").write_text("x", encoding="utf-8")
    (folder / ".000001.label.tmp4242").write_bytes(b"")
    (folder / "old").mkdir()
    problems = validate(out, reader, label_map)
    assert all(p.kind == "extra file" for p in problems)
    assert {p.path.name: p.message for p in problems} == {
        ".000001.label.tmp4242": "leftover temporary file of an interrupted write",
        "000003.label": "no scan 3 in sequence 00 (it has 3 scans, 000000 to 000002)",
        "notes.txt": "not a prediction file (names are 000000.label, 000001.label, ...: six digits)",
        "old": "unexpected folder",
    }


def test_wrong_size(submission, label_map):
    out, reader = submission
    path = prediction_path(out, "00", 2)
    path.write_bytes(path.read_bytes()[:-4])
    one_problem(validate(out, reader, label_map), path, "wrong size",
                r"size 1196 bytes is not 4 x 300 \(one uint32 per point")


def rewrite(path: Path, raw: np.ndarray, instance: np.ndarray) -> None:
    ((instance.astype(np.uint32) << 16) | raw.astype(np.uint32)).astype("<u4").tofile(path)


def test_raw_ids_the_inverse_map_does_not_write(submission, label_map):
    out, reader = submission
    path = prediction_path(out, "01", 0)
    raw, instance = read_prediction(path)
    raw[:3], raw[3:5], raw[5] = 7, 1, 252  # no such id; outlier (ignored); moving-car (folded into car)
    instance[:6] = 0
    rewrite(path, raw, instance)
    one_problem(validate(out, reader, label_map), path, "wrong raw id",
                r"^6 points have raw semantic ids that learning_map_inv does not write: "
                r"7 \(3 points: no SemanticKITTI id\), "
                r"1 \(2 points: outlier, which the benchmark maps to 0 \(unlabeled\)\), "
                r"252 \(1 points: moving-car, which the benchmark folds into car, written as 10\); "
                r"a submission holds learning_map_inv's raw ids only")


def test_instance_on_stuff(submission, label_map):
    out, reader = submission
    path = prediction_path(out, "00", 1)
    raw, instance = read_prediction(path)
    road = np.flatnonzero(raw == 40)[:2]
    building = np.flatnonzero(raw == 50)[:1]
    assert road.size == 2 and building.size == 1
    instance[road], instance[building] = 3, 60000
    rewrite(path, raw, instance)
    one_problem(validate(out, reader, label_map), path, "instance on stuff",
                r"^3 points of stuff classes carry an instance id \(road: 2, building: 1\); stuff points must have "
                r"instance 0$")


def test_one_instance_id_on_two_classes(submission, label_map):
    out, reader = submission
    first, third = prediction_path(out, "00", 0), prediction_path(out, "00", 2)
    raw0, instance0 = read_prediction(first)
    car_id = int(instance0[np.flatnonzero((raw0 == 10) & (instance0 != 0))[0]])
    raw2, instance2 = read_prediction(third)
    instance2[np.flatnonzero(raw2 == 30)[0]] = car_id
    rewrite(third, raw2, instance2)
    one_problem(validate(out, reader, label_map), third, "instance on two classes",
                rf"^instance id {car_id} is given to person points here and to car points in 000000\.label: an "
                r"instance id must be one object, of one class, over the whole sequence$")
    # Within one file as well.
    instance0[np.flatnonzero(raw0 == 11)[0]] = car_id
    rewrite(first, raw0, instance0)
    one_problem(validate(out, reader, label_map), first, "instance on two classes",
                rf"^instance id {car_id} is given to bicycle points here and to car points in this file too")


def test_every_problem_at_once_and_the_cap(submission, label_map):
    out, reader = submission
    for i in range(SCANS):
        prediction_path(out, "00", i).unlink()
    bad = prediction_path(out, "01", 2)
    bad.write_bytes(b"\0" * 8)
    (predictions_dir(out, "01") / "readme").write_text("x", encoding="utf-8")
    problems = validate(out, reader, label_map)
    assert sorted(p.kind for p in problems) == ["extra file", "missing file", "missing file", "missing file",
                                                "wrong size"]
    capped = validate(out, reader, label_map, max_per_kind=1)
    assert [(p.kind, p.path) for p in capped] == [
        ("missing file", prediction_path(out, "00", 0)),
        ("extra file", predictions_dir(out, "01") / "readme"),
        ("wrong size", bad),
        ("missing file", out),
    ]
    assert capped[-1].message == "and 2 more problems of this kind, not listed (3 in all)"
    with pytest.raises(ValueError, match="max_per_kind must be at least 1"):
        validate(out, reader, label_map, max_per_kind=0)


# --------------------------------------------------------------------------------------------
# Putting it in place


def test_install_replaces_whole_sequences_or_leaves_the_earlier_submission(tmp_path, label_map, monkeypatch):
    from lptpipe.submission.kitti import install_kitti_submission

    reader = KittiReader(write_layout(tmp_path / "kitti"), label_map=label_map)
    out = tmp_path / "out"
    files, problems = install_kitti_submission(lambda name: ground_truth(reader, name, label_map), reader, SEQUENCES,
                                               out, label_map)
    assert (files, problems) == (2 * SCANS, [])
    earlier = {p.relative_to(out): p.read_bytes() for p in out.rglob("*.label")}
    assert len(earlier) == 2 * SCANS and sorted(p.name for p in out.iterdir()) == ["sequences"]

    # Every scan labelled car 0 the second time; the move of the second sequence fails: both stay as they were.
    def cars(name):
        for scan in reader.sequence(name).scans:
            yield scan.index, np.ones(scan.num_points, dtype=np.uint8), np.zeros(scan.num_points, dtype=np.uint32)

    real_rename = Path.rename
    faults = [predictions_dir(out, SEQUENCES[1])]  # once: the move back succeeds

    def rename(self, target):
        if faults and Path(target) == faults[0]:
            faults.pop()
            raise OSError(28, "No space left on device")
        return real_rename(self, target)

    monkeypatch.setattr(Path, "rename", rename)
    with pytest.raises(OSError, match="No space left"):
        install_kitti_submission(cars, reader, SEQUENCES, out, label_map)
    monkeypatch.undo()
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*.label")} == earlier
    assert sorted(p.name for p in out.iterdir()) == ["sequences"]  # no staging folder left
    # Without the fault the new predictions replace both sequences, and the earlier ones are gone with the staging.
    files, problems = install_kitti_submission(cars, reader, SEQUENCES, out, label_map)
    assert sorted(p.name for p in out.iterdir()) == ["sequences"]
    assert problems == [] and all(read_prediction(p)[0].tolist() == [10] * POINTS for p in out.rglob("*.label"))

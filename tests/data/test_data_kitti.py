"""The SemanticKITTI odometry reader and label map (lptpipe/data/kitti.py) on small layouts written here."""

from __future__ import annotations

import json
import os
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from lptpipe.data.kitti import (
    SPLITS,
    KittiReader,
    default_label_map_path,
    load_label_map,
    select_sequences,
)
from lptpipe.errors import ConfigError, DatasetError

# The usual KITTI mounting: LiDAR x forward, y left, z up -> camera x right, y down, z forward; the LiDAR 1 m behind
# the camera (its origin at camera z = -1).
TR = np.array([[0.0, -1.0, 0.0, 0.0],
               [0.0, 0.0, -1.0, 0.0],
               [1.0, 0.0, 0.0, -1.0],
               [0.0, 0.0, 0.0, 1.0]])
RAW_IDS = (0, 10, 11, 40, 48, 50, 70, 252)


def camera_pose(yaw_left_deg: float, forward: float) -> np.ndarray:
    """A camera pose in the first camera frame: turned left by the angle about the vertical (camera -y), moved
    `forward` along the first camera's z."""
    a = np.radians(yaw_left_deg)
    pose = np.eye(4)
    # A left turn takes forward (z) towards left (-x): a rotation by -a about camera y.
    pose[:3, :3] = [[np.cos(a), 0.0, -np.sin(a)], [0.0, 1.0, 0.0], [np.sin(a), 0.0, np.cos(a)]]
    pose[2, 3] = forward
    return pose


def row_text(values: np.ndarray) -> str:
    return " ".join(repr(float(v)) for v in np.ravel(values))  # repr: the file holds the exact values


def write_lines(path: Path, lines: list[str]) -> None:
    path.write_text("".join(f"{line}\n" for line in lines), encoding="utf-8")


def write_sequence(root: Path, name: str = "00", *, scans: int = 4, points: int = 200, labels: bool = True,
                   poses: list[np.ndarray] | None = None, tr: np.ndarray = TR, seed: int = 0) -> Path:
    """A sequence folder: scans of random points, labels of a few raw ids, poses along a turning trajectory
    (1 m forward and 10 degrees left per scan), calib.txt with P0..P3 and `tr`, and times 0.1 s apart."""
    rng = np.random.default_rng(seed)
    folder = root / "sequences" / name
    (folder / "velodyne").mkdir(parents=True)
    if labels:
        (folder / "labels").mkdir()
    for i in range(scans):
        (rng.normal(scale=10.0, size=(points, 4)).astype("<f4")).tofile(folder / "velodyne" / f"{i:06d}.bin")
        if labels:
            semantic = rng.choice(np.array(RAW_IDS, dtype=np.uint32), size=points)
            instance = rng.integers(0, 40, size=points, dtype=np.uint32)
            ((instance << 16) | semantic).astype("<u4").tofile(folder / "labels" / f"{i:06d}.label")
    if poses is None:
        poses = [camera_pose(10.0 * i, 1.0 * i) for i in range(scans)]
    write_lines(folder / "poses.txt", [row_text(p[:3, :]) for p in poses])
    intrinsics = np.array([[718.856, 0.0, 607.19, 0.0], [0.0, 718.856, 185.2, 0.0], [0.0, 0.0, 1.0, 0.0]])
    write_lines(folder / "calib.txt", [f"P{k}: {row_text(intrinsics)}" for k in range(4)]
                + [f"Tr: {row_text(tr[:3, :])}"])
    write_lines(folder / "times.txt", [repr(0.1 * i) for i in range(scans)])
    return folder


def raises_on(path: Path, match: str):
    """pytest.raises for a DatasetError that names `path` (the check runs on the error after the block)."""
    return _NamedRaises(path, match)


class _NamedRaises:
    def __init__(self, path: Path, match: str) -> None:
        self.path, self.ctx = path, pytest.raises(DatasetError, match=match)

    def __enter__(self):
        self.info = self.ctx.__enter__()
        return self.info

    def __exit__(self, *exc):
        handled = self.ctx.__exit__(*exc)
        if handled:  # else another exception propagates as it is
            assert self.info.value.path == self.path, f"the error names {self.info.value.path}, not {self.path}"
            assert str(self.info.value).startswith(f"{self.path}: ")
        return handled


def edit_line(path: Path, number: int, text: str | None) -> None:
    """Replace line `number` (1-based) of a text file, or delete it (text None)."""
    lines = path.read_text(encoding="utf-8").splitlines()
    if text is None:
        del lines[number - 1]
    else:
        lines[number - 1] = text
    write_lines(path, lines)


# --------------------------------------------------------------------------------------------
# Poses, points, times, labels


def test_pose_of_a_scan_by_hand(tmp_path):
    # Scan 1: the camera 5 m ahead of where it started, turned 90 degrees left. Camera 0 starts 1 m ahead of LiDAR 0,
    # so camera 1 is at x = 6 in the LiDAR-0 frame, facing +y; LiDAR 1 sits 1 m behind it, at (6, -1, 0), and a
    # point 2 m ahead of LiDAR 1 is at (6, 1, 0).
    p1 = np.eye(4)
    p1[:3, :3] = [[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]
    p1[:3, 3] = [0.0, 0.0, 5.0]
    write_sequence(tmp_path, scans=2, poses=[np.eye(4), p1])
    sequence = KittiReader(tmp_path).sequence("00")
    np.testing.assert_array_equal(sequence.lidar_to_camera, TR)
    first, second = sequence.scans
    np.testing.assert_allclose(first.lidar_to_world, np.eye(4), atol=1e-12)
    world = second.lidar_to_world
    assert world.shape == (4, 4) and world.dtype == np.float64
    np.testing.assert_allclose(world @ [2.0, 0.0, 0.0, 1.0], [6.0, 1.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(world @ [0.0, 0.0, 0.0, 1.0], [6.0, -1.0, 0.0, 1.0], atol=1e-12)
    # Turned left: LiDAR x (forward) is now world +y, and z stays up.
    np.testing.assert_allclose(world[:3, :3], [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], atol=1e-12)


def test_poses_over_a_trajectory_are_inv_tr_p_tr(tmp_path):
    c, s = np.cos(0.3), np.sin(0.3)  # a Tr with a rotation off the axes and a lever arm in every direction
    tr = TR @ np.array([[c, -s, 0.0, 0.2], [s, c, 0.0, -0.4], [0.0, 0.0, 1.0, 1.5], [0.0, 0.0, 0.0, 1.0]])
    poses = [camera_pose(10.0 * i, 1.0 * i) for i in range(5)]
    write_sequence(tmp_path, scans=5, poses=poses, tr=tr)
    sequence = KittiReader(tmp_path).sequence("00")
    for scan, pose in zip(sequence.scans, poses, strict=True):
        np.testing.assert_allclose(scan.lidar_to_world, np.linalg.inv(tr) @ pose @ tr, atol=1e-12)
    # The scan's yaw in the LiDAR-0 frame is the camera's turn: 10 degrees a scan about z (the LiDAR's up).
    yaw = np.degrees(np.arctan2(sequence.scans[3].lidar_to_world[1, 0], sequence.scans[3].lidar_to_world[0, 0]))
    assert yaw == pytest.approx(30.0)


def test_scans_points_and_times(tmp_path):
    folder = write_sequence(tmp_path, scans=3, points=150)
    sequence = KittiReader(tmp_path).sequence("00")
    assert sequence.name == "00" and len(sequence) == 3 and sequence.has_labels
    for i, scan in enumerate(sequence.scans):
        assert scan.index == i
        assert scan.path == folder / "velodyne" / f"{i:06d}.bin"
        assert scan.label_path == folder / "labels" / f"{i:06d}.label"
        assert scan.timestamp == pytest.approx(0.1 * i)
        points = scan.load_points()
        assert points.shape == (150, 4) and points.dtype == np.float32
        np.testing.assert_array_equal(points, np.fromfile(scan.path, dtype="<f4").reshape(-1, 4))
        assert scan.num_points == 150


def test_labels_split_into_semantic_and_instance(tmp_path):
    folder = write_sequence(tmp_path, scans=1)
    np.zeros((4, 4), dtype="<f4").tofile(folder / "velodyne" / "000000.bin")
    values = np.array([(5 << 16) | 10, (65535 << 16) | 259, 0, (1 << 16) | 252], dtype="<u4")
    values.tofile(folder / "labels" / "000000.label")
    scan = KittiReader(tmp_path).sequence("00").scans[0]
    for semantic, instance in (scan.load_labels(), scan.load_labels(4)):
        assert semantic.dtype == np.uint16 and instance.dtype == np.uint16
        np.testing.assert_array_equal(semantic, [10, 259, 0, 252])
        np.testing.assert_array_equal(instance, [5, 65535, 0, 1])


def test_a_sequence_without_labels(tmp_path):
    write_sequence(tmp_path, name="11", labels=False)
    sequence = KittiReader(tmp_path).sequence("11")
    assert not sequence.has_labels
    assert all(scan.label_path is None for scan in sequence.scans)
    with raises_on(sequence.scans[0].path, "has no label file"):
        sequence.scans[0].load_labels()


# --------------------------------------------------------------------------------------------
# Label map


@pytest.fixture(scope="module")
def label_map():
    return load_label_map()


def test_learning_classes_round_trip(label_map):
    learning = np.arange(20, dtype=np.uint8)
    raw = label_map.to_raw(learning)
    assert raw.dtype == np.uint16
    np.testing.assert_array_equal(label_map.to_learning(raw), learning)
    assert label_map.class_names[1:] == ("car", "bicycle", "motorcycle", "truck", "other-vehicle", "person",
                                         "bicyclist", "motorcyclist", "road", "parking", "sidewalk", "other-ground",
                                         "building", "fence", "vegetation", "trunk", "terrain", "pole", "traffic-sign")
    assert [label_map.labels[int(r)] for r in raw] == list(label_map.class_names)
    assert label_map.thing_classes == tuple(range(1, 9))
    np.testing.assert_array_equal(label_map.is_thing(learning), (learning >= 1) & (learning <= 8))


def test_moving_and_folded_classes(label_map):
    moving = {raw: name.removeprefix("moving-") for raw, name in label_map.labels.items()
              if name.startswith("moving-")}
    assert sorted(moving) == list(range(252, 260))
    by_name = {name: raw for raw, name in label_map.labels.items()}
    raw = np.array(sorted(moving), dtype=np.uint32)
    static = np.array([by_name[moving[r]] for r in sorted(moving)], dtype=np.uint32)
    np.testing.assert_array_equal(label_map.to_learning(raw), label_map.to_learning(static))
    np.testing.assert_array_equal(label_map.to_learning(raw), [1, 7, 6, 8, 5, 5, 4, 5])
    # The benchmark's folds: outlier, other-structure, other-object ignored; bus and on-rails other-vehicle;
    # lane-marking road.
    folded = {1: 0, 52: 0, 99: 0, 13: 5, 16: 5, 60: 9}
    np.testing.assert_array_equal(label_map.to_learning(np.array(list(folded), dtype=np.uint16)),
                                  list(folded.values()))
    assert len(label_map.labels) == 34


def test_unknown_and_bad_raw_ids(label_map, tmp_path):
    raw = np.array([[7, 10], [300, 40]], dtype=np.uint32)
    np.testing.assert_array_equal(label_map.to_learning(raw), [[0, 1], [0, 9]])  # the benchmark's: unknown -> 0
    with pytest.raises(ValueError, match=r"raw semantic id\(s\) 7, 300 \(2 points\) are not in the label map"):
        label_map.to_learning(raw, unknown="raise")
    label_file = tmp_path / "000000.label"
    with raises_on(label_file, r"7, 300 \(2 points\)"):
        label_map.to_learning(raw, unknown="raise", path=label_file)
    with pytest.raises(ValueError, match=r"must be 0\.\.65535 .* from 10 to 655370"):
        label_map.to_learning(np.array([10, (10 << 16) | 10], dtype=np.uint32))
    with pytest.raises(ValueError, match="must be integers"):
        label_map.to_learning(np.array([10.0]))
    with pytest.raises(ValueError, match=r"learning ids must be 0\.\.19"):
        label_map.to_raw(np.array([20]))


def test_yaml_label_map_is_the_same(label_map, tmp_path):
    yaml = pytest.importorskip("yaml")
    path = tmp_path / "semantic-kitti.yaml"
    # The benchmark's file: integer keys, and no class_names or things (the benchmark's thing names stand in).
    path.write_text(yaml.safe_dump({
        "name": "kitti",
        "labels": dict(label_map.labels),
        "learning_map": dict(label_map.learning_map),
        "learning_map_inv": dict(enumerate(label_map.learning_map_inv)),
        "learning_ignore": {c: c == 0 for c in range(20)},
        "split": {"train": [0, 1, 2, 3, 4, 5, 6, 7, 9, 10], "valid": [8], "test": list(range(11, 22))},
    }), encoding="utf-8")
    loaded = load_label_map(path)
    assert loaded.source == path
    assert loaded.labels == label_map.labels and loaded.learning_map == label_map.learning_map
    assert loaded.learning_map_inv == label_map.learning_map_inv and loaded.class_names == label_map.class_names
    assert loaded.thing_classes == label_map.thing_classes
    np.testing.assert_array_equal(loaded.learning_lut, label_map.learning_lut)


def test_yaml_without_pyyaml(tmp_path, monkeypatch):
    path = tmp_path / "semantic-kitti.yml"
    path.write_text("labels: {0: unlabeled}\n", encoding="utf-8")
    monkeypatch.setitem(sys.modules, "yaml", None)  # import yaml now raises ImportError
    with pytest.raises(ConfigError, match=r"needs PyYAML.*pip install pyyaml, or convert the file to TOML"):
        load_label_map(path)


def dump_toml(data: dict) -> str:
    """The label map's TOML shape: top-level lists, then tables of "key" = value (JSON's scalars are TOML's)."""
    lines = [f"{k} = {json.dumps(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for k, table in data.items():
        if isinstance(table, dict):
            lines += [f"[{k}]", *(f"{json.dumps(str(kk))} = {json.dumps(vv)}" for kk, vv in table.items())]
    return "\n".join(lines) + "\n"


def _set(table: str, key: str, value):
    def edit(d):
        d[table][key] = value
    return edit


def _drop(table: str, key: str | None = None):
    def edit(d):
        if key is None:
            del d[table]
        else:
            del d[table][key]
    return edit


@pytest.mark.parametrize(("edit", "match"), [
    (_set("learning_map", "252", 20), r"\[learning_map\] key '252' = 20: must be a learning id 0\.\.19"),
    (_set("learning_map", "10", True), r"\[learning_map\] key '10' = True: must be a learning id"),
    (_set("learning_map", "7", 1), r"\[learning_map\] key '7': raw id 7 is not in \[labels\]"),
    (_drop("learning_map", "99"), r"\[labels\] key '99' \(other-object\) has no \[learning_map\] entry"),
    (_set("learning_map_inv", "5", 10), r"\[learning_map_inv\] key '5' = 10, but \[learning_map\] maps 10 \(car\) "
                                        r"to 1, not 5"),
    (_drop("learning_map_inv", "7"), r"\[learning_map_inv\] has no key '7'"),
    (_set("learning_map_inv", "20", 0), r"\[learning_map_inv\] key '20' is outside 0\.\.19"),
    (_set("labels", "abc", "thing"), r"\[labels\] key 'abc' is not an id"),
    (_set("labels", "70000", "thing"), r"\[labels\] key '70000' is outside 0\.\.65535"),
    (_drop("labels"), r"no \[labels\] table"),
    (lambda d: d["class_names"].__setitem__(3, "lorry"), r"class_names\[3\] \(learning id 4\) is 'lorry', but "
                                                          r"\[learning_map_inv\] maps 4 to raw id 18, whose \[labels\] "
                                                          r"name is 'truck'"),
    (lambda d: d.__setitem__("things", [0, 1]), r"things must be a list of learning ids 1\.\.19"),
    (lambda d: d.__setitem__("things", [1, 1]), r"things lists a learning id twice"),
])
def test_label_map_refusals(tmp_path, edit, match):
    with open(default_label_map_path(), "rb") as f:
        data = tomllib.load(f)
    edit(data)
    path = tmp_path / "map.toml"
    path.write_text(dump_toml(data), encoding="utf-8")
    with pytest.raises(ConfigError, match=match) as info:
        load_label_map(path)
    assert str(info.value).startswith(f"{path}: ")


def test_label_map_file_refusals(tmp_path):
    with pytest.raises(ConfigError, match=r"must be a \.toml file"):
        load_label_map(tmp_path / "map.json")
    with pytest.raises(ConfigError, match="manifest not found"):
        load_label_map(tmp_path / "absent.toml")
    (tmp_path / "bad.toml").write_text("[labels\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_label_map(tmp_path / "bad.toml")


# --------------------------------------------------------------------------------------------
# Refusals of the reader


def test_root_refusals(tmp_path):
    with raises_on(tmp_path / "absent", "dataset root not found"):
        KittiReader(tmp_path / "absent")
    (tmp_path / "file").write_text("", encoding="utf-8")
    with raises_on(tmp_path / "file", "is a file, not a dataset root"):
        KittiReader(tmp_path / "file")
    with raises_on(tmp_path, r"no sequences/ folder: not a SemanticKITTI odometry root"):
        KittiReader(tmp_path)
    write_sequence(tmp_path / "kitti" / "dataset")
    with raises_on(tmp_path / "kitti", r"pass .*kitti/dataset, which has one"):
        KittiReader(tmp_path / "kitti")
    sequences = tmp_path / "kitti" / "dataset" / "sequences"
    with raises_on(sequences, r"looks like the sequences/ folder itself: pass .*dataset$"):
        KittiReader(sequences)


def test_sequence_without_velodyne(tmp_path):
    (tmp_path / "sequences" / "03").mkdir(parents=True)
    reader = KittiReader(tmp_path)
    with raises_on(tmp_path / "sequences" / "03" / "velodyne", "velodyne/ folder not found"):
        reader.sequence("03")
    with raises_on(tmp_path / "sequences", r"no sequence named '04' \(it holds 03\)"):
        reader.sequence("04")


def test_scan_numbering_refusals(tmp_path):
    folder = write_sequence(tmp_path, scans=4)
    velodyne = folder / "velodyne"
    (velodyne / "000002.bin").unlink()
    with raises_on(velodyne, r"without gaps: 000002\.bin is missing \(the 3 files run from 000000 to 000003\)"):
        KittiReader(tmp_path).sequence("00")
    (velodyne / "000003.bin").rename(velodyne / "000002.bin")
    (velodyne / "000000.bin").unlink()
    with raises_on(velodyne, r"000000\.bin is missing"):
        KittiReader(tmp_path).sequence("00")
    (velodyne / "12.bin").write_bytes(b"")
    with raises_on(velodyne / "12.bin", "six digits"):
        KittiReader(tmp_path).sequence("00")
    for p in velodyne.iterdir():
        p.unlink()
    with raises_on(velodyne, "no scan files"):
        KittiReader(tmp_path).sequence("00")


def test_scan_and_label_size_refusals(tmp_path):
    folder = write_sequence(tmp_path, scans=3, points=100)
    with open(folder / "velodyne" / "000001.bin", "ab") as f:
        f.write(b"\0\0\0")
    (folder / "velodyne" / "000002.bin").write_bytes(b"")
    np.zeros(99, dtype="<u4").tofile(folder / "labels" / "000000.label")
    scans = KittiReader(tmp_path).sequence("00").scans  # sizes are checked when read, not when listed
    with raises_on(scans[1].path, "size 1603 bytes is not a multiple of 16"):
        scans[1].load_points()
    with raises_on(scans[2].path, "scan file is empty"):
        scans[2].load_points()
    with raises_on(scans[0].label_path, r"size 396 bytes is not 4 x 100"):
        scans[0].load_labels()


def test_label_presence_refusals(tmp_path):
    folder = write_sequence(tmp_path, scans=4)
    (folder / "labels" / "000001.label").unlink()
    with raises_on(folder / "labels", r"labels for 3 of 4 scans \(000001\.label is missing\): a sequence has a label "
                                      r"file for every scan or for none"):
        KittiReader(tmp_path).sequence("00")
    (folder / "labels" / "000004.label").write_bytes(b"")
    with raises_on(folder / "labels" / "000004.label", "no scan of this number"):
        KittiReader(tmp_path).sequence("00")


@pytest.mark.parametrize(("file", "line", "text", "match"), [
    ("poses.txt", 4, None, "3 lines for 4 scans"),
    ("poses.txt", 3, " ".join(["1"] * 11), r"line 3 has 11 values, expected 12"),
    ("poses.txt", 2, "1 0 0 0 0 1 0 0 0 0 1 abc", r"line 2: 'abc' is not a number"),
    ("poses.txt", 4, "1 0 0 0 0 1 0 0 0 0 1 nan", r"line 4: the numbers must be finite"),
    ("poses.txt", 3, "1.01 0 0 0 0 1 0 0 0 0 1 0", r"line 3: the rotation part is not orthonormal"),
    ("poses.txt", 2, "-1 0 0 0 0 1 0 0 0 0 1 0", r"line 2: the rotation part is a reflection"),
    ("poses.txt", 2, "", r"line 2 has 0 values"),
    ("times.txt", 1, None, "3 lines for 4 scans"),
    ("times.txt", 2, "0.1 0.2", r"line 2 has 2 values, expected 1"),
    ("times.txt", 3, "0.1", r"line 3: time 0\.1 is not after line 2's 0\.1; scan times must increase"),
    ("times.txt", 4, "inf", r"line 4: the numbers must be finite"),
    ("calib.txt", 5, None, r"no 'Tr:' line .*; found P0, P1, P2, P3"),
    ("calib.txt", 5, "Tr: " + " ".join(["0"] * 11), r"line 5 \('Tr:'\) has 11 values, expected 12"),
    ("calib.txt", 5, "Tr: 1 0 0 0 0 1 0 0 0 0 1 x", r"line 5: 'x' is not a number"),
    ("calib.txt", 5, "Tr: 2 0 0 0 0 1 0 0 0 0 1 0", r"line 5 \('Tr:'\): the rotation part is not orthonormal"),
    ("calib.txt", 1, "Tr: 1 0 0 0 0 1 0 0 0 0 1 0", r"two 'Tr:' lines \(1 and 5\)"),
])
def test_text_file_refusals(tmp_path, file, line, text, match):
    folder = write_sequence(tmp_path, scans=4)
    edit_line(folder / file, line, text)
    with raises_on(folder / file, match):
        KittiReader(tmp_path).sequence("00")


@pytest.mark.parametrize(("file", "what"), [("poses.txt", "poses"), ("times.txt", "times"),
                                            ("calib.txt", "calibration")])
def test_missing_text_files(tmp_path, file, what):
    folder = write_sequence(tmp_path, scans=2)
    (folder / file).unlink()
    with raises_on(folder / file, f"{what} file not found"):
        KittiReader(tmp_path).sequence("00")


def test_text_files_tolerate_crlf_and_a_missing_final_newline(tmp_path):
    folder = write_sequence(tmp_path, scans=3)
    times = folder / "times.txt"
    times.write_bytes(times.read_bytes().replace(b"\n", b"\r\n").rstrip())
    assert [s.timestamp for s in KittiReader(tmp_path).sequence("00").scans] == pytest.approx([0.0, 0.1, 0.2])


# --------------------------------------------------------------------------------------------
# Splits and sequence lists


def test_sequence_names_and_splits(tmp_path):
    for name in ("11", "08", "00", "xx", "123"):
        (tmp_path / "sequences" / name).mkdir(parents=True)
    (tmp_path / "sequences" / "09").write_text("", encoding="utf-8")  # a file, not a sequence
    reader = KittiReader(tmp_path)
    assert reader.sequence_names == ("00", "08", "11")
    assert reader.split_sequence_names("train") == ["00"]
    assert reader.split_sequence_names("valid") == ["08"]
    assert reader.split_sequence_names("test") == ["11"]
    with raises_on(tmp_path, r"unknown split 'val'; the standard splits are test, train, valid"):
        reader.split_sequence_names("val")
    only = tmp_path / "only"
    (only / "sequences" / "00").mkdir(parents=True)
    with raises_on(only / "sequences", r"holds no sequence of split valid \(08\)"):
        KittiReader(only).split_sequence_names("valid")
    everything = [s for names in SPLITS.values() for s in names]
    assert sorted(everything) == [f"{i:02d}" for i in range(22)]
    assert len(SPLITS["train"]) == 10


def test_select_sequences(tmp_path):
    for name in ("00", "08", "11"):
        (tmp_path / "sequences" / name).mkdir(parents=True)
    reader = KittiReader(tmp_path)
    assert select_sequences(reader, ["8", 0, "11"]) == ["08", "00", "11"]
    with pytest.raises(ConfigError, match=r"no sequence 05; it holds 00, 08, 11"):
        select_sequences(reader, ["08", "05"])
    with pytest.raises(ConfigError, match="sequence 08 is given twice"):
        select_sequences(reader, ["8", "08"])
    with pytest.raises(ConfigError, match="'x' is not a sequence number"):
        select_sequences(reader, ["x"])
    with pytest.raises(ConfigError, match="no sequence given"):
        select_sequences(reader, [])


# --------------------------------------------------------------------------------------------
# Symbolic links


def test_a_folder_linked_out_of_the_root(tmp_path):
    outside = write_sequence(tmp_path / "elsewhere", scans=2)
    root = tmp_path / "root"
    folder = write_sequence(root, scans=2)
    for p in (folder / "velodyne").iterdir():
        p.unlink()
    (folder / "velodyne").rmdir()
    os.symlink(outside / "velodyne", folder / "velodyne")
    with raises_on(folder / "velodyne", r"resolves outside the dataset root .* through the symbolic link "
                                        r".*velodyne -> .*elsewhere.*--allow-symlinks-outside"):
        KittiReader(root).sequence("00")
    scans = KittiReader(root, allow_symlinks_outside=True).sequence("00").scans
    assert scans[1].load_points().shape == (200, 4)


def test_a_file_linked_out_of_the_root(tmp_path):
    outside = write_sequence(tmp_path / "elsewhere", scans=2)
    root = tmp_path / "root"
    folder = write_sequence(root, scans=2)
    scan = folder / "velodyne" / "000001.bin"
    scan.unlink()
    os.symlink(outside / "velodyne" / "000001.bin", scan)
    with raises_on(scan, "resolves outside the dataset root"):
        KittiReader(root).sequence("00")
    KittiReader(root, allow_symlinks_outside=True).sequence("00")
    (folder / "poses.txt").unlink()
    os.symlink(outside / "poses.txt", folder / "poses.txt")
    (folder / "velodyne" / "000001.bin").unlink()
    os.symlink("000000.bin", folder / "velodyne" / "000001.bin")  # a link inside the root is no problem
    with raises_on(folder / "poses.txt", "resolves outside the dataset root"):
        KittiReader(root).sequence("00")


def test_sequences_linked_out_of_the_root(tmp_path):
    write_sequence(tmp_path / "elsewhere", scans=2)
    root = tmp_path / "root"
    root.mkdir()
    os.symlink(tmp_path / "elsewhere" / "sequences", root / "sequences")
    with raises_on(root / "sequences", "resolves outside the dataset root"):
        KittiReader(root)
    assert len(KittiReader(root, allow_symlinks_outside=True).sequence("00")) == 2


def test_links_inside_the_root_are_accepted(tmp_path):
    folder = write_sequence(tmp_path, scans=2)
    (folder / "velodyne").rename(tmp_path / "scans")
    os.symlink(tmp_path / "scans", folder / "velodyne")
    assert len(KittiReader(tmp_path).sequence("00")) == 2

"""A reader of the SemanticKITTI odometry layout, and the benchmark's label map.

    ROOT/sequences/NN/velodyne/000000.bin   float32 x, y, z, remission per point (N x 4, little-endian, no header)
    ROOT/sequences/NN/labels/000000.label   uint32 per point: semantic id in the low 16 bits, instance in the high 16
                                            (absent for the test sequences 11-21)
    ROOT/sequences/NN/poses.txt             one line per scan: the 3x4 pose of the left camera in the first camera frame
    ROOT/sequences/NN/calib.txt             "P0: ..." .. "P3: ...", and "Tr: ..." (12 numbers: LiDAR -> camera 0)
    ROOT/sequences/NN/times.txt             one line per scan: its time in seconds

`KittiReader.sequence` lists a sequence's scans (os.scandir, no file opened but the three text files) and checks that
the numbering, poses, times and labels agree; points and labels are read by `KittiScan.load_points` and
`KittiScan.load_labels`, one scan at a time. As in the nuScenes reader (lptpipe/data/nuscenes.py), every problem with
the data is a DatasetError naming the file and what is wrong, and a path that a symbolic link takes out of the root is
refused unless the reader is made with allow_symlinks_outside. Problems with a label map file are ConfigErrors, as for
the other manifests.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import numpy as np

from lptpipe.config_files import config_dir, load_toml
from lptpipe.data.tables import ALLOW_SYMLINKS_OPTION, outside_link
from lptpipe.errors import ConfigError, DatasetError
from lptpipe.geometry.transforms import invert_transform
from lptpipe.label_space import LabelSpace

log = logging.getLogger("lptpipe.data")

POINT_COLUMNS = 4  # x, y, z, remission
POINT_BYTES = POINT_COLUMNS * 4
LABEL_BYTES = 4
SCAN_SUFFIX = ".bin"
LABEL_SUFFIX = ".label"
NUM_LEARNING_CLASSES = 20  # 0 (ignored) and the 19 scored classes
MAX_RAW_ID = 0xFFFF  # a raw semantic id is the low 16 bits of a .label value
RIGID_TOLERANCE = 1e-3
LABEL_MAP_FILE = "semantic_kitti.toml"

# The benchmark's fixed splits (semantic-kitti.yaml `split`); the test sequences come without labels.
SPLITS: dict[str, tuple[str, ...]] = {
    "train": ("00", "01", "02", "03", "04", "05", "06", "07", "09", "10"),
    "valid": ("08",),
    "test": tuple(f"{i:02d}" for i in range(11, 22)),
}
# The panoptic benchmark's thing classes (evaluate_panoptic.py), by name: the default where a label map file does not
# say which learning classes are things, as semantic-kitti.yaml does not.
BENCHMARK_THING_NAMES = ("car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
                         "motorcyclist")


# --------------------------------------------------------------------------------------------
# Label map


@dataclass(frozen=True, eq=False)
class LabelMap:
    """The raw semantic ids of a SemanticKITTI label file, the 20 learning ids they map to, and back.

    Build it with `load_label_map`; the lookup tables are read-only."""

    source: Path
    labels: dict[int, str]  # raw id -> name
    learning_map: dict[int, int]  # raw id -> learning id
    learning_map_inv: tuple[int, ...]  # by learning id 0..19: its raw id
    class_names: tuple[str, ...]  # by learning id 0..19 (0: the name of learning_map_inv[0], "unlabeled")
    thing_classes: tuple[int, ...]  # learning ids, ascending
    things: np.ndarray = field(repr=False)  # (20,) bool by learning id
    learning_lut: np.ndarray = field(repr=False)  # (65536,) uint8 by raw id: 0 where the raw id is unknown
    known_lut: np.ndarray = field(repr=False)  # (65536,) bool by raw id: in learning_map
    raw_lut: np.ndarray = field(repr=False)  # (20,) uint16 by learning id

    def to_learning(self, raw_semantic: np.ndarray, *, unknown: Literal["ignore", "raise"] = "ignore",
                    path: str | Path | None = None) -> np.ndarray:
        """Learning ids (uint8, same shape) of raw semantic ids (any integer dtype, values 0..65535).

        unknown: what a raw id that the map does not list becomes. "ignore" maps it to 0, as the benchmark's
        remap table does (its entries default to 0); "raise" refuses it, naming the ids: a DatasetError on `path` (the
        label file they came from) where given, else a ValueError."""
        raw = _id_array(raw_semantic, MAX_RAW_ID, "raw semantic ids", "the low 16 bits of a .label value: "
                        "split the label first (KittiScan.load_labels)")
        if unknown not in ("ignore", "raise"):
            raise ValueError(f"unknown must be 'ignore' or 'raise', got {unknown!r}")
        if unknown == "raise":
            bad = ~self.known_lut[raw]
            if bad.any():
                ids = np.unique(raw[bad])
                shown = ", ".join(str(int(i)) for i in ids[:10]) + (", ..." if ids.size > 10 else "")
                message = (f"raw semantic id(s) {shown} ({int(np.count_nonzero(bad))} points) are not in the label "
                           f"map {self.source}")
                if path is not None:
                    raise DatasetError(path, message)
                raise ValueError(message)
        return self.learning_lut[raw]

    def to_raw(self, learning: np.ndarray) -> np.ndarray:
        """Raw semantic ids (uint16, same shape) of learning ids 0..19, as a submission's .label files hold them."""
        ids = _id_array(learning, NUM_LEARNING_CLASSES - 1, "learning ids", "the classes of this label map")
        return self.raw_lut[ids]

    def label_space(self) -> LabelSpace:
        """The pipeline's label space of these classes; ConfigError unless the things are the first learning ids, as
        the pipeline numbers things before stuff."""
        if self.thing_classes != tuple(range(1, len(self.thing_classes) + 1)):
            raise ConfigError(f"{self.source}: the thing classes must be the first learning ids "
                              f"1..{len(self.thing_classes)}, got {list(self.thing_classes)}: the pipeline numbers "
                              f"things before stuff")
        return LabelSpace("semantic-kitti", tuple(self.class_names), len(self.thing_classes))

    def is_thing(self, learning: np.ndarray) -> np.ndarray:
        """True where a learning id is a thing class (one with instances)."""
        ids = _id_array(learning, NUM_LEARNING_CLASSES - 1, "learning ids", "the classes of this label map")
        return self.things[ids]


def _id_array(values: np.ndarray, largest: int, what: str, hint: str) -> np.ndarray:
    """`values` as an integer array that can index a table of largest + 1 entries; ValueError otherwise."""
    a = np.asarray(values)
    if not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"{what} must be integers, got dtype {a.dtype}")
    # A dtype whose every value fits the table (uint16 for raw ids, as load_labels gives them) needs no O(N) check.
    if a.size and (np.iinfo(a.dtype).min < 0 or np.iinfo(a.dtype).max > largest):
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or hi > largest:
            raise ValueError(f"{what} must be 0..{largest} ({hint}); got values from {lo} to {hi}")
    return a


def default_label_map_path() -> Path:
    return config_dir() / LABEL_MAP_FILE


def load_label_map(path: str | Path | None = None) -> LabelMap:
    """The label map of a TOML file laid out as manifests/semantic_kitti.toml (default: that file), or of a
    semantic-kitti.yaml-style .yaml/.yml file when PyYAML is installed. ConfigError names the file and the problem."""
    if path is None:
        return _default_label_map()
    path = Path(path)
    return _parse_label_map(_read_label_map_file(path), path)


def semantic_kitti_label_space() -> LabelSpace:
    """SemanticKITTI's 19 learning classes of the benchmark's label map: 8 things (1..8), 11 stuff (9..19)."""
    return _default_label_map().label_space()


@lru_cache(maxsize=1)
def _default_label_map() -> LabelMap:
    # Cached: every reader made without a label map shares it, and it is immutable.
    path = default_label_map_path()
    return _parse_label_map(_read_label_map_file(path), path)


def _read_label_map_file(path: Path) -> dict[str, Any]:
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return load_toml(path)
    if suffix not in (".yaml", ".yml"):
        raise ConfigError(f"{path}: a label map must be a .toml file (laid out as {default_label_map_path()}) or a "
                          f"semantic-kitti.yaml-style .yaml/.yml file, not {path.suffix or 'a file without suffix'}")
    try:
        import yaml  # optional: only this form of the label map needs it
    except ImportError:
        raise ConfigError(f"{path}: reading a .yaml label map needs PyYAML, which is not installed: "
                          f"pip install pyyaml, or convert the file to TOML laid out as "
                          f"{default_label_map_path()}") from None
    try:
        with open(path, encoding="utf-8") as f:
            data = yaml.safe_load(f)
    except FileNotFoundError:
        raise ConfigError(f"{path}: label map not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read the label map ({e})") from None
    except yaml.YAMLError as e:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: a label map must be a mapping with labels, learning_map and learning_map_inv, "
                          f"got {type(data).__name__}")
    return data


def _id_key(key: Any, source: Path, table: str, largest: int) -> int:
    """A table key as an id: an int (YAML) or a decimal string (TOML, whose keys are strings)."""
    if type(key) is int:
        k = key
    elif isinstance(key, str) and key.isascii() and key.isdigit():
        k = int(key)
    else:
        raise ConfigError(f"{source}: [{table}] key {key!r} is not an id (a non-negative integer)")
    if not 0 <= k <= largest:
        raise ConfigError(f"{source}: [{table}] key {key!r} is outside 0..{largest}")
    return k


def _table(data: Mapping[str, Any], name: str, source: Path) -> Mapping[Any, Any]:
    table = data.get(name)
    if table is None:
        raise ConfigError(f"{source}: no [{name}] table")
    if not isinstance(table, Mapping) or not table:
        raise ConfigError(f"{source}: [{name}] must be a non-empty table of id = value")
    return table


def _learning_id(value: Any, source: Path, table: str, key: Any) -> int:
    # bool is an int subclass: `true` must not pass for class 1.
    if type(value) is not int or not 0 <= value < NUM_LEARNING_CLASSES:
        raise ConfigError(f"{source}: [{table}] key {str(key)!r} = {value!r}: must be a learning id "
                          f"0..{NUM_LEARNING_CLASSES - 1}")
    return value


def _parse_label_map(data: Mapping[str, Any], source: Path) -> LabelMap:
    """Check a label map's tables against each other and build its lookup tables."""
    labels: dict[int, str] = {}
    for key, name in _table(data, "labels", source).items():
        raw = _id_key(key, source, "labels", MAX_RAW_ID)
        if not (isinstance(name, str) and name.strip() and name.isprintable()):
            raise ConfigError(f"{source}: [labels] key {str(key)!r} = {name!r}: must be a class name")
        if raw in labels:
            raise ConfigError(f"{source}: [labels] id {raw} appears twice")
        labels[raw] = name

    learning_map: dict[int, int] = {}
    for key, value in _table(data, "learning_map", source).items():
        raw = _id_key(key, source, "learning_map", MAX_RAW_ID)
        if raw not in labels:
            raise ConfigError(f"{source}: [learning_map] key {str(key)!r}: raw id {raw} is not in [labels]")
        if raw in learning_map:
            raise ConfigError(f"{source}: [learning_map] id {raw} appears twice")
        learning_map[raw] = _learning_id(value, source, "learning_map", key)
    unmapped = sorted(set(labels) - set(learning_map))
    if unmapped:
        # Silently 0 would hide a class from training; the benchmark's file maps every label.
        raise ConfigError(f"{source}: [labels] key {str(unmapped[0])!r} ({labels[unmapped[0]]}) has no "
                          f"[learning_map] entry")

    inverse: dict[int, int] = {}
    for key, value in _table(data, "learning_map_inv", source).items():
        learning = _id_key(key, source, "learning_map_inv", NUM_LEARNING_CLASSES - 1)
        if type(value) is not int or value not in labels:
            raise ConfigError(f"{source}: [learning_map_inv] key {str(key)!r} = {value!r}: must be a raw id of "
                              f"[labels]")
        if learning_map[value] != learning:
            raise ConfigError(f"{source}: [learning_map_inv] key {str(key)!r} = {value}, but [learning_map] maps "
                              f"{value} ({labels[value]}) to {learning_map[value]}, not {learning}: the two tables "
                              f"must be inverses")
        inverse[learning] = value
    missing = [c for c in range(NUM_LEARNING_CLASSES) if c not in inverse]
    if missing:
        raise ConfigError(f"{source}: [learning_map_inv] has no key {str(missing[0])!r}: it must list every learning "
                          f"id 0..{NUM_LEARNING_CLASSES - 1}")
    inv = tuple(inverse[c] for c in range(NUM_LEARNING_CLASSES))
    derived = tuple(labels[r] for r in inv)

    names = data.get("class_names")
    if names is not None:
        if not (isinstance(names, list) and len(names) == NUM_LEARNING_CLASSES - 1):
            raise ConfigError(f"{source}: class_names must list the {NUM_LEARNING_CLASSES - 1} learning classes "
                              f"1..{NUM_LEARNING_CLASSES - 1} in order")
        for c, name in enumerate(names, start=1):
            if name != derived[c]:
                raise ConfigError(f"{source}: class_names[{c - 1}] (learning id {c}) is {name!r}, but "
                                  f"[learning_map_inv] maps {c} to raw id {inv[c]}, whose [labels] name is "
                                  f"{derived[c]!r}")

    thing_ids = data.get("things")
    if thing_ids is None:
        absent = [n for n in BENCHMARK_THING_NAMES if n not in derived[1:]]
        if absent:
            raise ConfigError(f"{source}: no `things` list, and the benchmark's thing class {absent[0]!r} is not one "
                              f"of its learning classes: add things = [learning ids]")
        thing_ids = [derived.index(n) for n in BENCHMARK_THING_NAMES]
    if not isinstance(thing_ids, list) or any(type(t) is not int or not 1 <= t < NUM_LEARNING_CLASSES
                                              for t in thing_ids):
        raise ConfigError(f"{source}: things must be a list of learning ids 1..{NUM_LEARNING_CLASSES - 1}, "
                          f"got {thing_ids!r}")
    if len(set(thing_ids)) != len(thing_ids):
        raise ConfigError(f"{source}: things lists a learning id twice: {thing_ids!r}")

    raw_ids = np.fromiter(learning_map, dtype=np.int64, count=len(learning_map))
    learning_lut = np.zeros(MAX_RAW_ID + 1, dtype=np.uint8)
    learning_lut[raw_ids] = np.fromiter(learning_map.values(), dtype=np.uint8, count=len(learning_map))
    known_lut = np.zeros(MAX_RAW_ID + 1, dtype=bool)
    known_lut[raw_ids] = True
    things = np.zeros(NUM_LEARNING_CLASSES, dtype=bool)
    things[thing_ids] = True
    raw_lut = np.array(inv, dtype=np.uint16)
    for table in (learning_lut, known_lut, things, raw_lut):
        table.setflags(write=False)
    return LabelMap(source=source, labels=labels, learning_map=learning_map, learning_map_inv=inv,
                    class_names=derived, thing_classes=tuple(sorted(thing_ids)), things=things,
                    learning_lut=learning_lut, known_lut=known_lut, raw_lut=raw_lut)


# --------------------------------------------------------------------------------------------
# Scan and label files


def scan_point_count(path: str | Path) -> int:
    """Points of a .bin scan, from its size (16 bytes a point)."""
    try:
        size = os.path.getsize(path)
    except FileNotFoundError:
        raise DatasetError(path, "scan file not found") from None
    except OSError as e:
        raise DatasetError(path, f"cannot read scan ({e.strerror or e})") from None
    if size % POINT_BYTES != 0:
        raise DatasetError(path, f"size {size} bytes is not a multiple of {POINT_BYTES} (4 float32 columns per "
                                 f"point: x, y, z, remission)")
    if size == 0:
        raise DatasetError(path, "scan file is empty (no points)")
    return size // POINT_BYTES


def read_points(path: str | Path) -> np.ndarray:
    """A .bin scan as (N, 4) float32 [x, y, z, remission]."""
    n = scan_point_count(path)
    try:
        points = np.fromfile(path, dtype="<f4")
    except OSError as e:
        raise DatasetError(path, f"cannot read scan ({e})") from None
    if points.size != n * POINT_COLUMNS:  # the file changed between the size check and the read
        raise DatasetError(path, f"read {points.size} values where its size promised {n * POINT_COLUMNS}")
    points = points.reshape(n, POINT_COLUMNS).astype(np.float32, copy=False)
    bad = n - int(np.count_nonzero(np.isfinite(points).all(axis=1)))
    if bad:
        log.warning("%s: %d of %d points have NaN or infinite values", path, bad, n)
    return points


def read_labels(path: str | Path, num_points: int) -> tuple[np.ndarray, np.ndarray]:
    """A .label file as (semantic, instance), both (N,) uint16: the low and the high 16 bits of each uint32."""
    try:
        size = os.path.getsize(path)
    except FileNotFoundError:
        raise DatasetError(path, "label file not found") from None
    except OSError as e:
        raise DatasetError(path, f"cannot read labels ({e.strerror or e})") from None
    if size != LABEL_BYTES * num_points:
        raise DatasetError(path, f"size {size} bytes is not {LABEL_BYTES} x {num_points} (one uint32 per point of "
                                 f"its scan's {num_points})")
    try:
        labels = np.fromfile(path, dtype="<u4")
    except OSError as e:
        raise DatasetError(path, f"cannot read labels ({e})") from None
    if labels.size != num_points:
        raise DatasetError(path, f"read {labels.size} labels for a scan of {num_points} points")
    return (labels & 0xFFFF).astype(np.uint16), (labels >> 16).astype(np.uint16)


# --------------------------------------------------------------------------------------------
# Text files: poses.txt, times.txt, calib.txt


def _read_lines(path: Path, what: str) -> list[str]:
    """The lines of a text file, without the blank lines at its end."""
    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise DatasetError(path, f"{what} not found") from None
    except IsADirectoryError:
        raise DatasetError(path, f"is a folder, not the {what}") from None
    except OSError as e:
        raise DatasetError(path, f"cannot read the {what} ({e.strerror or e})") from None
    except UnicodeDecodeError as e:
        raise DatasetError(path, f"not a text file ({e.reason} at byte {e.start})") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    return lines


def _number_rows(path: Path, rows: Sequence[Sequence[str]], first_line: Sequence[int], meaning: str) -> np.ndarray:
    """rows of number strings (all of one length) as a float64 array; rows[i] is from line first_line[i].

    A DatasetError names the first line with a word that is no number, or a number that is not finite."""
    try:
        values = np.array(rows, dtype=np.float64).reshape(len(rows), -1)
    except ValueError:
        values = None
    if values is None:
        # The slow path only finds which line to name.
        for row, line in zip(rows, first_line, strict=True):
            for word in row:
                try:
                    float(word)
                except ValueError:
                    raise DatasetError(path, f"line {line}: {word!r} is not a number ({meaning})") from None
        raise DatasetError(path, f"cannot parse the numbers ({meaning})")  # numpy and float() disagree on a word
    finite = np.isfinite(values).all(axis=1)
    if not finite.all():
        i = int(np.argmin(finite))
        raise DatasetError(path, f"line {first_line[i]}: the numbers must be finite, got {' '.join(rows[i])}")
    return values


def read_number_table(path: Path, columns: int, expected_lines: int, meaning: str, what: str) -> np.ndarray:
    """A text file of `expected_lines` lines of `columns` whitespace-separated finite numbers, as (lines, columns)
    float64; DatasetError naming the file and the line otherwise."""
    lines = _read_lines(path, what)
    if len(lines) != expected_lines:
        raise DatasetError(path, f"{len(lines)} lines for {expected_lines} scans: the {what} needs one line per scan "
                                 f"({meaning})")
    rows = [line.split() for line in lines]
    bad = next((i for i, row in enumerate(rows) if len(row) != columns), None)
    if bad is not None:
        raise DatasetError(path, f"line {bad + 1} has {len(rows[bad])} values, expected {columns} ({meaning})")
    return _number_rows(path, rows, range(1, len(rows) + 1), meaning)


def _rigid_problem(rotations: np.ndarray) -> tuple[int, str] | None:
    """The first of (n, 3, 3) matrices that is not a rotation within RIGID_TOLERANCE, and why; None if all are."""
    gram = rotations @ rotations.transpose(0, 2, 1)
    deviation = np.abs(gram - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(rotations)
    bad = np.flatnonzero((deviation > RIGID_TOLERANCE) | (det <= 0))
    if bad.size == 0:
        return None
    i = int(bad[0])
    if deviation[i] > RIGID_TOLERANCE:
        return i, (f"the rotation part is not orthonormal (max |R R^T - I| = {deviation[i]:.3g} > {RIGID_TOLERANCE}): "
                   f"not a rigid transform")
    return i, f"the rotation part is a reflection (determinant {det[i]:.3g}), not a rotation"


def _as_4x4(rows: np.ndarray) -> np.ndarray:
    """(n, 12) row-major 3x4 matrices as (n, 4, 4) homogeneous ones."""
    out = np.zeros((rows.shape[0], 4, 4), dtype=np.float64)
    out[:, :3, :] = rows.reshape(-1, 3, 4)
    out[:, 3, 3] = 1.0
    return out


def read_poses(path: Path, num_scans: int) -> np.ndarray:
    """poses.txt as (num_scans, 4, 4) float64 camera poses, each checked to be rigid."""
    meaning = "12 numbers: a 3x4 pose, row by row"
    poses = _as_4x4(read_number_table(path, 12, num_scans, meaning, "poses file"))
    problem = _rigid_problem(poses[:, :3, :3])
    if problem is not None:
        raise DatasetError(path, f"line {problem[0] + 1}: {problem[1]}")
    return poses


def read_times(path: Path, num_scans: int) -> np.ndarray:
    """times.txt as (num_scans,) float64 seconds, checked to increase."""
    times = read_number_table(path, 1, num_scans, "1 number: the scan's time in seconds", "times file")[:, 0]
    step = np.diff(times)
    bad = np.flatnonzero(step <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise DatasetError(path, f"line {i + 1}: time {float(times[i])} is not after line {i}'s "
                                 f"{float(times[i - 1])}; scan times must increase")
    return times


def read_calib_tr(path: Path) -> np.ndarray:
    """The 'Tr:' line of calib.txt (LiDAR -> camera 0) as a 4x4 float64 rigid transform."""
    lines = _read_lines(path, "calibration file")
    found: list[tuple[int, list[str]]] = []
    keys: list[str] = []
    for number, line in enumerate(lines, start=1):
        key, sep, rest = line.partition(":")
        if not sep:
            continue
        keys.append(key.strip())
        if key.strip() == "Tr":
            found.append((number, rest.split()))
    if not found:
        seen = f"found {', '.join(keys)}" if keys else "no 'KEY: numbers' line at all"
        raise DatasetError(path, f"no 'Tr:' line (the 12 numbers of the LiDAR-to-camera-0 transform); {seen}")
    if len(found) > 1:
        raise DatasetError(path, f"two 'Tr:' lines ({found[0][0]} and {found[1][0]}): which one holds is unclear")
    number, words = found[0]
    meaning = "'Tr:' and 12 numbers: the 3x4 LiDAR-to-camera-0 transform, row by row"
    if len(words) != 12:
        raise DatasetError(path, f"line {number} ('Tr:') has {len(words)} values, expected 12 ({meaning})")
    tr = _as_4x4(_number_rows(path, [words], [number], meaning))
    problem = _rigid_problem(tr[:, :3, :3])
    if problem is not None:
        raise DatasetError(path, f"line {number} ('Tr:'): {problem[1]}")
    return tr[0]


def lidar_poses(camera_poses: np.ndarray, lidar_to_camera: np.ndarray) -> np.ndarray:
    """The pose of each scan in the LiDAR frame of scan 0: inv(Tr) @ P_i @ Tr, (n, 4, 4).

    P_i maps camera-0 coordinates at scan i to the first camera frame and Tr maps LiDAR coordinates to camera 0
    (the same at every scan: the sensors are bolted together). A LiDAR point x of scan i is Tr x in the camera at
    scan i, P_i Tr x in the first camera frame, and inv(Tr) P_i Tr x in the LiDAR frame of scan 0. That frame, not the
    camera's, is the world here: it keeps the LiDAR's axes (z up), where the first camera frame has y down and z
    forward, so accumulated scans keep their ground level as the single scans have it."""
    return invert_transform(lidar_to_camera)[None] @ camera_poses @ lidar_to_camera[None]


# --------------------------------------------------------------------------------------------
# Paths inside the root


def _link_out(root: Path, path: Path) -> str:
    """The first symbolic link on the way from root to path that leads out of the root, for the message."""
    try:
        return outside_link(root, path.relative_to(root))
    except ValueError:
        return "a symbolic link"


def _check_inside(root: Path, real_root: Path | None, path: Path) -> None:
    """Refuse a path that resolves outside the dataset root (real_root: root.resolve(); None allows it)."""
    if real_root is None:
        return
    try:
        resolved = path.resolve()
        inside = resolved.is_relative_to(real_root)
    except (OSError, RuntimeError) as e:  # RuntimeError: a symbolic link loop (Python < 3.13)
        raise DatasetError(path, f"cannot be resolved ({e})") from None
    if not inside:
        raise DatasetError(
            path,
            f"resolves outside the dataset root {root}, to {resolved}, through {_link_out(root, path)}; refused: "
            f"paths must stay inside the root. If the link is yours (part of the dataset kept on another disk), "
            f"pass {ALLOW_SYMLINKS_OPTION} (allow_symlinks_outside=True)",
        )


def _numbered_files(folder: Path, suffix: str, root: Path, real_root: Path | None) -> dict[int, Path]:
    """The files NNNNNN<suffix> of a folder by number (other names are not looked at), each checked to be a file
    inside the root. One os.scandir: no file is opened, and a regular file costs no stat."""
    found: dict[int, Path] = {}
    try:
        with os.scandir(folder) as it:
            entries = [e for e in it if e.name.endswith(suffix)]
    except NotADirectoryError:
        raise DatasetError(folder, "is a file, not a folder") from None
    except OSError as e:
        raise DatasetError(folder, f"cannot list the folder ({e.strerror or e})") from None
    for entry in entries:  # one per scan file, not per point
        stem = entry.name[: -len(suffix)]
        path = folder / entry.name
        if not (len(stem) == 6 and stem.isascii() and stem.isdigit()):
            raise DatasetError(path, f"not a scan number: {suffix} files must be named 000000{suffix}, "
                                     f"000001{suffix}, ... (six digits)")
        if not entry.is_file():
            raise DatasetError(path, "is not a file")
        if entry.is_symlink():  # the folder itself was checked: only a link can lead out of it
            _check_inside(root, real_root, path)
        found[int(stem)] = path
    return found


def _first_missing(numbers: Mapping[int, Any] | set[int], count: int) -> int | None:
    return next((i for i in range(count) if i not in numbers), None)


# --------------------------------------------------------------------------------------------
# The reader


@dataclass(frozen=True, eq=False)  # eq=False: == on the ndarray field would be ambiguous
class KittiScan:
    """One LiDAR scan of a sequence; its files are read by load_points and load_labels."""

    sequence: str
    index: int
    path: Path
    label_path: Path | None
    timestamp: float  # seconds from the sequence's start (times.txt)
    lidar_to_world: np.ndarray = field(repr=False)  # (4, 4) float64: LiDAR frame -> LiDAR frame of scan 0

    @property
    def num_points(self) -> int:
        return scan_point_count(self.path)

    def load_points(self) -> np.ndarray:
        """(N, 4) float32 [x, y, z, remission]."""
        return read_points(self.path)

    def load_labels(self, num_points: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(semantic raw ids, instance ids), both (N,) uint16, checked against the scan's N points (num_points:
        that N where the caller has it, else the scan file's size tells it)."""
        if self.label_path is None:
            raise DatasetError(self.path, f"scan {self.index:06d} of sequence {self.sequence} has no label file "
                                          f"(a test sequence, or labels/ missing)")
        if num_points is None:
            num_points = scan_point_count(self.path)
        return read_labels(self.label_path, num_points)


@dataclass(frozen=True, eq=False)  # eq=False: == on the ndarray field would be ambiguous
class KittiSequence:
    """A sequence's scans in order, with the LiDAR-to-camera calibration their poses were computed with."""

    name: str
    path: Path
    scans: tuple[KittiScan, ...]
    lidar_to_camera: np.ndarray = field(repr=False)  # (4, 4) float64: calib.txt's Tr

    @property
    def has_labels(self) -> bool:
        return self.scans[0].label_path is not None

    def __len__(self) -> int:
        return len(self.scans)


def _is_sequence_name(name: str) -> bool:
    return len(name) == 2 and name.isascii() and name.isdigit()


class KittiReader:
    """The sequences of a SemanticKITTI odometry root (the folder that holds sequences/).

    >>> reader = KittiReader("/data/sets/semantickitti/dataset")
    >>> sequence = reader.sequence("08")
    >>> points = sequence.scans[0].load_points()
    """

    def __init__(self, root: str | Path, *, label_map: LabelMap | None = None,
                 allow_symlinks_outside: bool = False) -> None:
        """allow_symlinks_outside: accept files that a symbolic link inside the root takes out of it (velodyne/ kept
        on another disk, say). label_map: default the benchmark's (manifests/semantic_kitti.toml)."""
        self.root = Path(root)
        self.allow_symlinks_outside = allow_symlinks_outside
        self.label_map = label_map if label_map is not None else load_label_map()
        if not self.root.is_dir():
            raise DatasetError(self.root, "is a file, not a dataset root" if self.root.exists()
                               else "dataset root not found")
        self._real_root = None if allow_symlinks_outside else self.root.resolve()
        sequences = self.root / "sequences"
        if not sequences.is_dir():
            raise DatasetError(self.root, f"no sequences/ folder: not a SemanticKITTI odometry root (one that holds "
                                          f"sequences/NN/velodyne/){self._root_hint()}")
        _check_inside(self.root, self._real_root, sequences)
        try:
            with os.scandir(sequences) as it:
                names = [e.name for e in it if _is_sequence_name(e.name) and e.is_dir()]
        except OSError as e:
            raise DatasetError(sequences, f"cannot list the folder ({e.strerror or e})") from None
        self._names = tuple(sorted(names))

    def _root_hint(self) -> str:
        """Where the root the user gave is a folder inside or above the real one, say which to pass."""
        if (self.root / "dataset" / "sequences").is_dir():
            return f"; pass {self.root / 'dataset'}, which has one"
        if (self.root / "velodyne").is_dir():
            return f"; {self.root} looks like one sequence: pass the folder above its sequences/ folder"
        if self.root.name == "sequences" or any(
                (self.root / f"{i:02d}" / "velodyne").is_dir() for i in range(22)):
            return f"; {self.root} looks like the sequences/ folder itself: pass {self.root.parent}"
        return ""

    @property
    def sequence_names(self) -> tuple[str, ...]:
        """The two-digit folders under sequences/, sorted."""
        return self._names

    def split_sequence_names(self, split: str) -> list[str]:
        """The sequences of a standard split (train, valid, test) that the root holds, in order."""
        if split not in SPLITS:
            raise DatasetError(self.root, f"unknown split {split!r}; the standard splits are "
                                          f"{', '.join(sorted(SPLITS))}")
        present = set(self._names)
        names = [s for s in SPLITS[split] if s in present]
        if not names:
            raise DatasetError(self.root / "sequences", f"holds no sequence of split {split} "
                                                        f"({', '.join(SPLITS[split])})")
        return names

    def sequences(self, names: Sequence[str] | None = None) -> Iterator[KittiSequence]:
        for name in names if names is not None else self._names:
            yield self.sequence(name)

    def sequence(self, name: str) -> KittiSequence:
        """The sequence's scans, with their poses and times; DatasetError where its files disagree."""
        if name not in self._names:
            held = ", ".join(self._names) if self._names else "none"
            raise DatasetError(self.root / "sequences", f"no sequence named {name!r} (it holds {held})")
        root, real_root = self.root, self._real_root
        folder = root / "sequences" / name
        _check_inside(root, real_root, folder)

        velodyne = folder / "velodyne"
        if not velodyne.is_dir():
            raise DatasetError(velodyne, "velodyne/ folder not found: a sequence needs its scans there")
        _check_inside(root, real_root, velodyne)
        scan_files = _numbered_files(velodyne, SCAN_SUFFIX, root, real_root)
        n = len(scan_files)
        if n == 0:
            raise DatasetError(velodyne, f"no scan files (000000{SCAN_SUFFIX}, ...)")
        gap = _first_missing(scan_files, n)
        if gap is not None:
            raise DatasetError(velodyne, f"scan files must be numbered 000000{SCAN_SUFFIX} upwards without gaps: "
                                         f"{gap:06d}{SCAN_SUFFIX} is missing (the {n} files run from "
                                         f"{min(scan_files):06d} to {max(scan_files):06d})")

        label_files = self._label_files(folder / "labels", n)
        times = read_times(self._text_file(folder, "times.txt"), n)
        poses = read_poses(self._text_file(folder, "poses.txt"), n)
        tr = read_calib_tr(self._text_file(folder, "calib.txt"))
        world = lidar_poses(poses, tr)
        world.setflags(write=False)  # the scans hold views of it
        tr.setflags(write=False)
        scans = tuple(
            KittiScan(sequence=name, index=i, path=scan_files[i], label_path=label_files.get(i),
                      timestamp=float(times[i]), lidar_to_world=world[i])
            for i in range(n)
        )
        return KittiSequence(name=name, path=folder, scans=scans, lidar_to_camera=tr)

    def _text_file(self, folder: Path, name: str) -> Path:
        path = folder / name
        _check_inside(self.root, self._real_root, path)
        return path

    def _label_files(self, labels: Path, n: int) -> dict[int, Path]:
        """The label file of every scan, or none where labels/ is absent or empty (a test sequence)."""
        if not labels.exists():
            return {}
        _check_inside(self.root, self._real_root, labels)
        files = _numbered_files(labels, LABEL_SUFFIX, self.root, self._real_root)
        extra = sorted(i for i in files if i >= n)
        if extra:
            raise DatasetError(files[extra[0]], f"no scan of this number: velodyne/ holds {n} scans, 000000 to "
                                                f"{n - 1:06d}")
        if files and len(files) < n:
            gap = _first_missing(files, n)
            raise DatasetError(labels, f"labels for {len(files)} of {n} scans ({gap:06d}{LABEL_SUFFIX} is missing): "
                                       f"a sequence has a label file for every scan or for none")
        return files


def select_sequences(reader: KittiReader, names: Sequence[str | int]) -> list[str]:
    """A user's list of sequences ("8", "08" or 8), as the reader's two-digit names in the order given;
    ConfigError naming any the root lacks, or given twice."""
    if not names:
        raise ConfigError(f"{reader.root}: no sequence given")
    out: list[str] = []
    for raw in names:
        if type(raw) is int and 0 <= raw <= 99:
            name = f"{raw:02d}"
        elif isinstance(raw, str) and 1 <= len(raw.strip()) <= 2 and raw.strip().isascii() and raw.strip().isdigit():
            name = raw.strip().zfill(2)
        else:
            raise ConfigError(f"{reader.root}: sequence {raw!r} is not a sequence number 00..99")
        if name in out:
            raise ConfigError(f"{reader.root}: sequence {name} is given twice")
        out.append(name)
    held_names = set(reader.sequence_names)
    unknown = [s for s in out if s not in held_names]
    if unknown:
        held = ", ".join(reader.sequence_names) if reader.sequence_names else "none"
        raise ConfigError(f"{reader.root}: no sequence {', '.join(unknown)}; it holds {held}")
    return out

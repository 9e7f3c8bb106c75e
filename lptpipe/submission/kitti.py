"""The SemanticKITTI 4D panoptic benchmark's submission layout: writing it, and checking it; every problem at once.

    <out>/sequences/NN/predictions/000000.label   uint32 little-endian per point, in the scan's point order:
                                                  the raw semantic id in the low 16 bits, the instance id in the high

A prediction is written with raw ids (learning_map_inv of the label map: car is 10, not its learning id 1) and
instance ids that are unique over the sequence whatever the class: the benchmark associates predicted instances over
time class-agnostically, so one id on a car and on a person would be one object. `write_kitti_predictions` takes the
caller's instance ids (a tracker's, of any size below 2**32) and renumbers them 1..K per sequence by first appearance,
keyed by (class, id), so two classes never share a number and 16 bits suffice up to 65,535 objects a sequence.
Learning class 0 is written as raw 0 (unlabeled), which the benchmark takes as no prediction.

What `validate_kitti_submission` checks, per sequence asked for:
- predictions/ holds one NNNNNN.label per scan of the sequence and nothing else (extras are named);
- each file is 4 bytes a point of its scan;
- every raw id is one that learning_map_inv writes (an id the benchmark folds into another class or into 0, or no
  SemanticKITTI id at all, is named with its points);
- points of stuff classes (and of class 0) carry instance 0;
- one instance id is not given to two classes within the sequence.
Problems of one kind are capped (max_per_kind), with one more saying how many were left out.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import numpy as np

from lptpipe.atomic import WriteError, atomic_write_bytes, is_write_refused
from lptpipe.data.kitti import (
    LABEL_BYTES,
    LABEL_SUFFIX,
    NUM_LEARNING_CLASSES,
    KittiReader,
    KittiSequence,
    LabelMap,
    scan_point_count,
)
from lptpipe.errors import ConfigError, DatasetError
from lptpipe.locks import FolderItselfLock
from lptpipe.paths import check_folder_target
from lptpipe.submission.layout import is_leftover_temporary, temporary_path
from lptpipe.submission.validator import Problem
from lptpipe.submission.writer import SubmissionError

PREDICTIONS_DIR = "predictions"
MAX_OBJECTS = 0xFFFF  # instance ids 1..65535 fit the high 16 bits; 0 is no instance
MAX_CALLER_INSTANCE = (1 << 32) - 1  # as lptpipe/evaluation takes them: a tracker's ids need not be small
MAX_PROBLEMS_PER_KIND = 20
_IDS_SHOWN = 10


def predictions_dir(out: Path, sequence: str) -> Path:
    return Path(out) / "sequences" / sequence / PREDICTIONS_DIR


def prediction_path(out: Path, sequence: str, index: int) -> Path:
    return predictions_dir(out, sequence) / f"{index:06d}{LABEL_SUFFIX}"


# --------------------------------------------------------------------------------------------
# Writing


class _SequenceInstances:
    """The numbers 1..K given to the (class, caller id) objects of one sequence, in order of first appearance."""

    def __init__(self, sequence: str, label_map: LabelMap) -> None:
        self.sequence = sequence
        self.label_map = label_map
        self._numbers: dict[int, int] = {}

    def number(self, classes: np.ndarray, ids: np.ndarray, where: Path) -> np.ndarray:
        """(N,) uint32 instance numbers of one scan's points: 0 on stuff and on caller id 0."""
        out = np.zeros(classes.shape[0], dtype=np.uint32)
        instance = self.label_map.things[classes] & (ids != 0)
        if not instance.any():
            return out
        # The class below the id in one integer: ids < 2**32 and classes < 20 keep it inside uint64.
        key = ids[instance].astype(np.uint64) * np.uint64(NUM_LEARNING_CLASSES) + classes[instance].astype(np.uint64)
        objects, first, inverse = np.unique(key, return_index=True, return_inverse=True)
        numbers = np.empty(objects.size, dtype=np.uint32)
        for j in np.argsort(first, kind="stable"):  # one step per object of the scan, in point order
            k = int(objects[j])
            number = self._numbers.get(k)
            if number is None:
                number = len(self._numbers) + 1
                if number > MAX_OBJECTS:
                    raise SubmissionError(
                        f"sequence {self.sequence}: more than {MAX_OBJECTS} objects (distinct (class, instance id) "
                        f"pairs of thing classes), the most a .label file's 16 instance bits can number; the "
                        f"{MAX_OBJECTS + 1}th first appears in {where}")
                self._numbers[k] = number
            numbers[j] = number
        out[instance] = numbers[inverse.ravel()]
        return out


def _checked_classes(values: np.ndarray, num_points: int, where: Path,
                     label_map: LabelMap) -> tuple[np.ndarray, np.ndarray]:
    """(learning classes as intp, their raw ids), or a SubmissionError naming the scan file."""
    classes = np.asarray(values)
    if classes.ndim != 1:
        raise SubmissionError(f"{where}: learning classes must be 1-D (one per point), got shape {classes.shape}")
    if classes.shape[0] != num_points:
        raise SubmissionError(f"{where}: {classes.shape[0]} learning classes for a scan of {num_points} points")
    try:
        raw = label_map.to_raw(classes)  # its checks: integers, 0..19
    except ValueError as e:
        raise SubmissionError(f"{where}: {e}") from None
    return classes.astype(np.intp, copy=False), raw


def _checked_instances(values: np.ndarray, num_points: int, where: Path) -> np.ndarray:
    ids = np.asarray(values)
    if ids.ndim != 1:
        raise SubmissionError(f"{where}: instance ids must be 1-D (one per point), got shape {ids.shape}")
    if ids.shape[0] != num_points:
        raise SubmissionError(f"{where}: {ids.shape[0]} instance ids for a scan of {num_points} points")
    if not np.issubdtype(ids.dtype, np.integer):
        raise SubmissionError(f"{where}: instance ids must be integers, got dtype {ids.dtype}")
    info = np.iinfo(ids.dtype)
    if ids.size and (info.min < 0 or info.max > MAX_CALLER_INSTANCE):
        lo, hi = int(ids.min()), int(ids.max())
        if lo < 0 or hi > MAX_CALLER_INSTANCE:
            raise SubmissionError(f"{where}: instance ids must be 0..{MAX_CALLER_INSTANCE} (0: no instance); got "
                                  f"values from {lo} to {hi}")
    return ids


def encode_kitti_labels(raw: np.ndarray, instance: np.ndarray) -> bytes:
    """The bytes of a .label file: (instance << 16) | raw, uint32 little-endian."""
    values = (instance.astype(np.uint32) << np.uint32(16)) | raw.astype(np.uint32)
    return values.astype("<u4", copy=False).tobytes()


def write_kitti_predictions(out: Path, reader: KittiReader, sequence: str,
                            labels: Iterable[tuple[int, np.ndarray, np.ndarray]], label_map: LabelMap) -> list[Path]:
    """Write one sequence's predictions under `out` (the submission root, which holds sequences/); returns the files.

    labels: (scan index, learning class 0..19 per point, instance id per point) for each scan, in the scan's point
    order. Instance ids are renumbered over the sequence in the order the scans come (module docstring); stuff points
    get instance 0. Every file is written under a temporary name and renamed into place: a failure leaves the files
    before it whole and no half file. SubmissionError names the scan file and what is wrong with its arrays."""
    seq: KittiSequence = reader.sequence(sequence)
    folder = predictions_dir(out, seq.name)
    folder.mkdir(parents=True, exist_ok=True)
    numbering = _SequenceInstances(seq.name, label_map)
    written: list[Path] = []
    done: set[int] = set()
    for index, classes, ids in labels:
        if type(index) is not int and not isinstance(index, np.integer):
            raise SubmissionError(f"sequence {seq.name}: scan index {index!r} is not an integer")
        i = int(index)
        if not 0 <= i < len(seq):
            raise SubmissionError(f"sequence {seq.name}: no scan {i} (it has {len(seq)} scans, 0 to {len(seq) - 1})")
        if i in done:
            raise SubmissionError(f"sequence {seq.name}: scan {i:06d} was given twice")
        scan = seq.scans[i]
        n = scan_point_count(scan.path)
        classes, raw = _checked_classes(classes, n, scan.path, label_map)
        ids = _checked_instances(ids, n, scan.path)
        instance = numbering.number(classes, ids, scan.path)
        path = prediction_path(out, seq.name, i)
        data = encode_kitti_labels(raw, instance)
        atomic_write_bytes(path, data, tmp=temporary_path(path, os.getpid()))
        done.add(i)
        written.append(path)
    return written


# --------------------------------------------------------------------------------------------
# Checking


def validate_kitti_submission(root: Path, reader: KittiReader, sequences: Sequence[str], label_map: LabelMap, *,
                              max_per_kind: int = MAX_PROBLEMS_PER_KIND) -> list[Problem]:
    """Every problem of the submission under `root` for `sequences`; an empty list means valid. At most
    max_per_kind problems of one kind are listed, and one more of that kind says how many were left out."""
    root = Path(root)
    if max_per_kind < 1:
        raise ValueError(f"max_per_kind must be at least 1, got {max_per_kind}")
    if not root.is_dir():
        return [Problem(root, "submission folder not found", "missing folder")]
    allowed = np.zeros(1 << 16, dtype=bool)
    allowed[list(label_map.learning_map_inv)] = True
    problems: list[Problem] = []
    for name in sequences:
        problems.extend(_check_sequence(root, reader.sequence(name), label_map, allowed))
    return _capped(problems, root, max_per_kind)


def _capped(problems: list[Problem], root: Path, max_per_kind: int) -> list[Problem]:
    counts: dict[str, int] = {}
    kept: list[Problem] = []
    for p in problems:
        counts[p.kind] = counts.get(p.kind, 0) + 1
        if counts[p.kind] <= max_per_kind:
            kept.append(p)
    for kind, count in counts.items():
        if count > max_per_kind:
            kept.append(Problem(root, f"and {count - max_per_kind} more problems of this kind, not listed "
                                      f"({count} in all)", kind))
    return kept


def _check_sequence(root: Path, seq: KittiSequence, label_map: LabelMap, allowed: np.ndarray) -> list[Problem]:
    n = len(seq)
    folder = predictions_dir(root, seq.name)
    if not folder.is_dir():
        what = "is a file, not a folder" if folder.exists() else "folder not found"
        return [Problem(folder, f"{what}: all {n} prediction files of sequence {seq.name} are missing",
                        "missing folder")]
    problems: list[Problem] = []
    present: set[int] = set()
    try:
        with os.scandir(folder) as entries:  # one listing: no stat for a regular file
            listing = sorted((e.name, e.is_file(), e.is_dir()) for e in entries)
    except OSError as e:
        return [Problem(folder, f"cannot list the folder ({e.strerror or e})", "unreadable file")]
    for entry_name, is_file, is_dir in listing:
        number = _scan_number(entry_name)
        path = folder / entry_name
        if number is not None and number < n and is_file:
            present.add(number)
        else:
            problems.append(Problem(path, _extra_message(entry_name, number, is_dir, seq), "extra file"))

    seen: dict[int, tuple[int, Path]] = {}  # instance id -> (learning class, the file it was first seen in)
    reported: set[int] = set()
    for scan in seq.scans:
        path = folder / f"{scan.index:06d}{LABEL_SUFFIX}"
        if scan.index not in present:
            problems.append(Problem(path, f"missing: scan {scan.index} of sequence {seq.name} has no predictions",
                                    "missing file"))
            continue
        try:
            num_points = scan_point_count(scan.path)
        except DatasetError as e:
            problems.append(Problem(scan.path, f"cannot check {path.name} against its scan: {e.problem}", "dataset"))
            continue
        problems.extend(_check_file(path, num_points, label_map, allowed, seen, reported))
    return problems


def _scan_number(name: str) -> int | None:
    stem = name[: -len(LABEL_SUFFIX)] if name.endswith(LABEL_SUFFIX) else ""
    return int(stem) if len(stem) == 6 and stem.isascii() and stem.isdigit() else None


def _extra_message(name: str, number: int | None, is_dir: bool, seq: KittiSequence) -> str:
    if is_dir:
        return "unexpected folder"
    if is_leftover_temporary(name):
        return "leftover temporary file of an interrupted write"
    if number is None:
        return f"not a prediction file (names are 000000{LABEL_SUFFIX}, 000001{LABEL_SUFFIX}, ...: six digits)"
    if number >= len(seq):
        return f"no scan {number} in sequence {seq.name} (it has {len(seq)} scans, 000000 to {len(seq) - 1:06d})"
    return "not a regular file"


def _check_file(path: Path, num_points: int, label_map: LabelMap, allowed: np.ndarray,
                seen: dict[int, tuple[int, Path]], reported: set[int]) -> list[Problem]:
    try:
        size = path.stat().st_size
        if size != LABEL_BYTES * num_points:
            # Whatever the values mean at the wrong size (uint16 written, say), they are not labels of these points.
            return [Problem(path, f"size {size} bytes is not {LABEL_BYTES} x {num_points} (one uint32 per point of "
                                  f"its scan's {num_points})", "wrong size")]
        values = np.fromfile(path, dtype="<u4")
    except OSError as e:
        return [Problem(path, f"cannot read ({e.strerror or e})", "unreadable file")]
    if values.size != num_points:  # the file changed between the size check and the read
        return [Problem(path, f"read {values.size} labels where its size promised {num_points}", "unreadable file")]
    raw = (values & 0xFFFF).astype(np.intp)
    instance = values >> 16
    problems: list[Problem] = []
    good = allowed[raw]
    if not good.all():
        problems.append(Problem(path, _raw_id_message(raw[~good], label_map), "wrong raw id"))
    learning = label_map.learning_lut[raw]
    thing = label_map.things[learning]

    # Points whose raw id is already reported are left out: their class is in doubt.
    on_stuff = good & ~thing & (instance != 0)
    if on_stuff.any():
        per_class = np.bincount(learning[on_stuff], minlength=NUM_LEARNING_CLASSES)
        shown = ", ".join(f"{label_map.class_names[c]}: {int(per_class[c])}" for c in np.flatnonzero(per_class))
        problems.append(Problem(path, f"{int(np.count_nonzero(on_stuff))} points of stuff classes carry an instance "
                                      f"id ({shown}); stuff points must have instance 0", "instance on stuff"))

    objects = thing & (instance != 0)
    if objects.any():
        pairs = np.unique(instance[objects].astype(np.int64) * NUM_LEARNING_CLASSES + learning[objects])
        for pair in pairs.tolist():  # one step per object of the scan
            inst, cls = divmod(pair, NUM_LEARNING_CLASSES)
            first = seen.setdefault(inst, (cls, path))
            if first[0] == cls or inst in reported:
                continue
            reported.add(inst)
            where = "in this file too" if first[1] == path else f"in {first[1].name}"
            problems.append(Problem(
                path, f"instance id {inst} is given to {label_map.class_names[cls]} points here and to "
                      f"{label_map.class_names[first[0]]} points {where}: an instance id must be one object, of one "
                      f"class, over the whole sequence", "instance on two classes"))
    return problems


def _raw_id_message(bad: np.ndarray, label_map: LabelMap) -> str:
    ids, counts = np.unique(bad, return_counts=True)
    order = np.argsort(-counts, kind="stable")  # the most points first: the likeliest cause
    parts = []
    for j in order[:_IDS_SHOWN]:
        raw, count = int(ids[j]), int(counts[j])
        name = label_map.labels.get(raw)
        if name is None:
            why = "no SemanticKITTI id"
        elif label_map.learning_map[raw] == 0:
            why = f"{name}, which the benchmark maps to 0 (unlabeled)"
        else:
            c = label_map.learning_map[raw]
            why = (f"{name}, which the benchmark folds into {label_map.class_names[c]}, written as "
                   f"{label_map.raw_lut[c]}")
        parts.append(f"{raw} ({count} points: {why})")
    more = f", and {ids.size - _IDS_SHOWN} more ids" if ids.size > _IDS_SHOWN else ""
    return (f"{bad.size} points have raw semantic ids that learning_map_inv does not write: {', '.join(parts)}{more}; "
            f"a submission holds learning_map_inv's raw ids only ({label_map.source})")


# --------------------------------------------------------------------------------------------
# Putting it in place

_STAGING_PREFIX = ".lptpipe-submit-kitti-"


def install_kitti_submission(
    labels: Callable[[str], Iterable[tuple[int, np.ndarray, np.ndarray]]],
    reader: KittiReader,
    sequences: Sequence[str],
    results_dir: Path,
    label_map: LabelMap,
) -> tuple[int, list[Problem]]:
    """Write the predictions of `sequences` under results_dir/sequences/NN/predictions/, validated: labels(name)
    gives a sequence's scans as write_kitti_predictions takes them. Everything is written and validated in a staging
    folder inside results_dir first; only a valid submission replaces those sequences' earlier predictions, each
    folder whole, and a failure on the way leaves results_dir as it was. Returns (files written, problems with
    results_dir's paths: empty when installed). A second submit into the same folder meanwhile is refused."""
    results_dir = Path(results_dir)
    check_folder_target(results_dir, "--out")
    results_dir.mkdir(parents=True, exist_ok=True)
    lock = FolderItselfLock(results_dir, "another `lptpipe submit`")
    lock.acquire()
    staging = results_dir / f"{_STAGING_PREFIX}{os.getpid()}"
    installed = False
    try:
        for leftover in results_dir.glob(f"{_STAGING_PREFIX}*"):  # a submit that was killed: never installed
            kept = sorted(leftover.glob("old-*"))
            if kept:  # a move back that failed: the earlier predictions are there, and only there
                raise ConfigError(f"{leftover}: holds the earlier predictions of {', '.join(p.name[4:] for p in kept)}"
                                  f" that a failed submit could not move back; move each old-NN to "
                                  f"{results_dir}/sequences/NN/{PREDICTIONS_DIR} (or delete it), then submit again")
            shutil.rmtree(leftover, ignore_errors=True)
        files = 0
        for name in sequences:
            files += len(write_kitti_predictions(staging, reader, name, labels(name), label_map))
        problems = validate_kitti_submission(staging, reader, sequences, label_map)
        if problems:
            return files, [dataclasses.replace(p, path=results_dir / p.path.relative_to(staging))
                           if p.path.is_relative_to(staging) else p for p in problems]
        _move_in(staging, results_dir, sequences)
        installed = True
        return files, []
    except OSError as e:
        if isinstance(e, WriteError) or is_write_refused(e):
            raise WriteError(results_dir, e) from e
        raise
    finally:
        # Not where a move back failed: the old-NN folders left in it are the earlier submission.
        if installed or not list(staging.glob("old-*")):
            shutil.rmtree(staging, ignore_errors=True)
        lock.release()


def _move_in(staging: Path, results_dir: Path, sequences: Sequence[str]) -> None:
    """Each sequence's predictions/ from staging into results_dir, the earlier one set aside in staging; where a move
    fails, every one done is undone, so results_dir holds the earlier submission whole."""
    aside: list[str] = []
    moved: list[str] = []
    try:
        for name in sequences:
            target = predictions_dir(results_dir, name)
            target.parent.mkdir(parents=True, exist_ok=True)
            if target.exists():
                target.rename(staging / f"old-{name}")
                aside.append(name)
            predictions_dir(staging, name).rename(target)
            moved.append(name)
    except BaseException:  # Ctrl-C too
        for name in reversed(moved):
            predictions_dir(results_dir, name).rename(predictions_dir(staging, name))
        for name in aside:
            (staging / f"old-{name}").rename(predictions_dir(results_dir, name))
        raise

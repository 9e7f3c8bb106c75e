"""Checking a Panoptic nuScenes submission before it is scored or uploaded; every problem at once.

What is checked (and what the nuscenes-devkit 1.2.0 evaluator would do about it, see the messages):
- submission.json: present, JSON, {"meta": {...}} with task exactly "segmentation" or "tracking",
  every use_* flag present and a JSON bool, no unknown key; the task agrees with the one asked for.
- panoptic/<split>/: one <token>_panoptic.npz per LIDAR_TOP keyframe of every scene of the split
  that the reader holds, and nothing else.
- each file: a readable .npz archive with exactly one array, `data`; dtype uint16; 1-D; one label
  per point of the scan; values class * 1000 + instance with class 0..16 and instance 0 on void
  and stuff (lptpipe/submission/labels.py).
Identity rules of tracking (the same object keeps one label over a scene) cannot be checked per
file and are not checked. Decoding costs about 1 ms per 35k-point file (values are checked over
their distinct values, not per point), so val's 6,019 files take seconds.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lptpipe.data.npz import read_single_array_npz
from lptpipe.data.nuscenes import NuScenesReader, read_panoptic, scan_point_count
from lptpipe.errors import DatasetError
from lptpipe.submission.labels import label_value_problems
from lptpipe.submission.layout import (
    META_FLAGS,
    NPZ_KEY,
    NPZ_SUFFIX,
    TASKS,
    check_task,
    is_leftover_temporary,
    npz_dir,
    submission_json_path,
)

_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_NPY_MAGIC = b"\x93NUMPY"


@dataclass
class DecodeCounts:
    """What check_panoptic_file has read in this process, as DigestCache counts what it hashes, so that the cost
    of checking a split shows as counts: each file is read once, whole, and decoded from those bytes.
    np_load_decodes are the files the one-array decoder left to np.load (anything but what np.savez_compressed
    writes)."""

    files_read: int = 0
    bytes_read: int = 0
    np_load_decodes: int = 0


decode_counts = DecodeCounts()


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a submission: the file it concerns and what is wrong.

    kind groups problems of one sort for reports (e.g. "missing file"); it takes no part in equality.
    """

    path: Path
    message: str
    kind: str = field(default="other", compare=False)


@dataclass(frozen=True)
class ExpectedKeyframe:
    token: str
    scene: str
    index: int            # position in the scene, 0 = first keyframe
    scan_path: Path
    panoptic_path: Path | None = None  # its ground truth, where the version has it


def expected_keyframes(reader: NuScenesReader, split: str) -> list[ExpectedKeyframe]:
    """Every LIDAR_TOP keyframe of the split, in evaluation order (DatasetError unless the reader holds the
    whole split: the server takes whole splits only)."""
    out = []
    for name in reader.whole_split_scene_names(split):
        for i, scan in enumerate(reader.scene(name).keyframes):
            out.append(ExpectedKeyframe(scan.token, name, i, scan.path, scan.panoptic_path))
    return out


def validate_submission(
    results_dir: Path,
    reader: NuScenesReader,
    split: str,
    *,
    task: str | None = None,
    progress: Callable[[list[ExpectedKeyframe]], Iterable[ExpectedKeyframe]] | None = None,
) -> list[Problem]:
    """Every problem of the submission in results_dir for split; an empty list means valid.
    progress: wraps the keyframes as they are checked (a tqdm bar), or None."""
    results_dir = Path(results_dir)
    if task is not None:
        check_task(task)
    expected = expected_keyframes(reader, split)
    if not results_dir.is_dir():
        return [Problem(results_dir, "results folder not found", "missing folder")]

    problems = check_submission_json(submission_json_path(results_dir, split), task)
    folder = npz_dir(results_dir, split)
    if not folder.is_dir():
        scenes = len({k.scene for k in expected})
        problems.append(Problem(
            folder,
            f"folder not found: all {len(expected)} keyframe files of the {scenes} scenes of {split} are missing",
            "missing folder",
        ))
        return problems

    by_token = {k.token: k for k in expected}
    present: set[str] = set()
    extras: list[tuple[str, Path, bool]] = []
    with os.scandir(folder) as entries:
        for entry in entries:
            token = entry.name[: -len(NPZ_SUFFIX)] if entry.name.endswith(NPZ_SUFFIX) else None
            if token in by_token and entry.is_file():
                present.add(token)
            elif token in by_token:
                problems.append(Problem(Path(entry.path), "not a regular file", "unreadable file"))
                present.add(token)
            else:
                extras.append((entry.name, Path(entry.path), entry.is_dir()))
    problems.extend(_extra_problems(sorted(extras), reader, split))

    for k in progress(expected) if progress is not None else expected:
        path = folder / f"{k.token}{NPZ_SUFFIX}"
        if k.token not in present:
            problems.append(Problem(
                path, f"missing: keyframe {k.index} of {k.scene}; the devkit stops at the first missing file",
                "missing file",
            ))
        elif path.is_file():
            problems.extend(_check_keyframe(path, k))
    return problems


# --------------------------------------------------------------------------------------------
# submission.json


def check_submission_json(path: Path, task: str | None = None) -> list[Problem]:
    def problem(message: str, kind: str = "submission.json") -> Problem:
        return Problem(path, message, kind)

    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        return [problem("missing (it must say the task and the sensors used)")]
    except (OSError, UnicodeDecodeError) as e:
        return [problem(f"unreadable ({e})")]
    try:
        data: Any = json.loads(text)
    except json.JSONDecodeError as e:
        return [problem(f"not valid JSON ({e}); the devkit's command line fails on it")]
    if not isinstance(data, dict):
        return [problem(f"must be a JSON object {{\"meta\": {{...}}}}, got {type(data).__name__}")]
    problems = []
    unknown = sorted(set(data) - {"meta"})
    if unknown:
        problems.append(problem(f"unknown top-level key(s) {', '.join(map(repr, unknown))}; only 'meta' is allowed"))
    meta = data.get("meta")
    if meta is None:
        return [*problems, problem("no 'meta' object")]
    if not isinstance(meta, dict):
        return [*problems, problem(f"'meta' must be an object, got {type(meta).__name__}")]
    unknown = sorted(set(meta) - {"task", *META_FLAGS})
    if unknown:
        problems.append(problem(
            f"unknown meta key(s) {', '.join(map(repr, unknown))}; allowed: task, {', '.join(META_FLAGS)}"
        ))
    if "task" not in meta:
        problems.append(problem("meta has no 'task'"))
    elif meta["task"] not in TASKS:
        problems.append(problem(
            f"meta task is {meta['task']!r}; it must be exactly \"segmentation\" or \"tracking\" "
            f"(the devkit raises ValueError otherwise)"
        ))
    elif task is not None and meta["task"] != task:
        problems.append(problem(
            f"meta task is {meta['task']!r} but {task!r} was asked for; the devkit scores the task "
            f"submission.json names", "task mismatch",
        ))
    for flag in META_FLAGS:
        if flag not in meta:
            problems.append(problem(f"meta has no {flag!r}"))
        elif not isinstance(meta[flag], bool):
            problems.append(problem(f"meta {flag} must be true or false, got {json.dumps(meta[flag])}"))
    return problems


# --------------------------------------------------------------------------------------------
# The folder and the files


def _extra_problems(extras: list[tuple[str, Path, bool]], reader: NuScenesReader, split: str) -> list[Problem]:
    if not extras:
        return []
    scene_of: dict[str, str] = {}
    for name in reader.scene_names:
        for scan in reader.scene(name).keyframes:
            scene_of[scan.token] = name
    problems = []
    for name, path, is_dir in extras:
        token = name[: -len(NPZ_SUFFIX)] if name.endswith(NPZ_SUFFIX) else None
        if is_dir:
            message = "unexpected folder"
        elif is_leftover_temporary(name):
            message = "leftover temporary file of an interrupted write"
        elif token is None:
            message = f"not a keyframe file (names are <lidar token>{NPZ_SUFFIX})"
        elif token in scene_of:
            message = f"keyframe of {scene_of[token]}, which is not in split {split}"
        else:
            message = f"{token} is no LIDAR_TOP keyframe of {reader.version}"
        problems.append(Problem(path, message, "extra file"))
    return problems


def _check_keyframe(path: Path, keyframe: ExpectedKeyframe) -> list[Problem]:
    problems: list[Problem] = []
    try:
        num_points: int | None = scan_point_count(keyframe.scan_path)
    except DatasetError as e:
        num_points = _ground_truth_length(keyframe)
        if num_points is None:
            problems.append(Problem(keyframe.scan_path, f"cannot check the length of {path.name}: {e.problem}",
                                    "dataset"))
    problems.extend(Problem(path, message, kind) for kind, message in check_panoptic_file(path, num_points))
    return problems


def _ground_truth_length(keyframe: ExpectedKeyframe) -> int | None:
    """The points of a keyframe whose scan file is not there, from its panoptic ground truth (what the devkit
    checks a submission against, without reading scans); None where that cannot be read either."""
    if keyframe.panoptic_path is None:
        return None
    try:
        return int(read_panoptic(keyframe.panoptic_path, None).shape[0])
    except DatasetError:  # a damaged ground truth: the length stays unchecked, and the scan's problem is reported
        return None


def check_panoptic_file(path: Path, num_points: int | None) -> list[tuple[str, str]]:
    """(kind, message) for everything wrong with one keyframe file; num_points None skips the length."""
    try:
        raw = Path(path).read_bytes()
    except OSError as e:
        return [("unreadable file", f"cannot read ({e})")]
    decode_counts.files_read += 1
    decode_counts.bytes_read += len(raw)
    if raw.startswith(_NPY_MAGIC):
        return [("unreadable file", "a bare .npy array, not an .npz archive; the devkit fails (no key 'data')")]
    if not raw.startswith(_ZIP_MAGIC):
        return [("unreadable file", "not an .npz (zip) archive; the devkit fails to load it")]
    # The common case, a file as np.savez_compressed writes it, decodes without zipfile; anything else
    # goes through np.load, which decides what is readable exactly as the devkit's loader does.
    data = read_single_array_npz(raw, NPZ_KEY)
    keys = [NPZ_KEY]
    if data is None:
        decode_counts.np_load_decodes += 1
        try:
            with np.load(io.BytesIO(raw), allow_pickle=False) as npz:
                keys = list(npz.files)
                if NPZ_KEY not in keys:
                    shown = ", ".join(map(repr, keys)) or "none"
                    return [("wrong key", f"no array under key 'data' (keys: {shown}); the devkit fails (KeyError)")]
                data = npz[NPZ_KEY]
        except MemoryError:
            return [("unreadable file", "its array header declares more data than memory can hold (a corrupt "
                                        "header); the devkit fails to load it")]
        except Exception as e:
            # np.load's errors on a damaged archive are many (BadZipFile, zlib.error, EOFError, ValueError, a
            # tokenize error from a garbled header...): whatever it raises, the devkit's np.load raises too.
            return [("unreadable file", f"cannot decode ({type(e).__name__}: {e}); the devkit fails to load it")]

    problems: list[tuple[str, str]] = []
    if len(keys) > 1:
        others = ", ".join(repr(k) for k in keys if k != NPZ_KEY)
        problems.append(("wrong key", f"extra arrays {others or repr(NPZ_KEY) + ' (twice)'} beside 'data'; a "
                                      "submission file holds 'data' only"))
    if not isinstance(data, np.ndarray):
        problems.append(("wrong dtype", "'data' is not a numpy array; the devkit fails"))
        return problems
    dtype_problem = _dtype_problem(data.dtype)
    if dtype_problem:
        problems.append(("wrong dtype", dtype_problem))
    if data.ndim != 1:
        crash = "TypeError" if data.ndim == 0 else "ValueError"
        problems.append(("wrong shape", f"labels must be 1-D, got shape {data.shape}; the devkit fails ({crash})"))
    elif data.shape[0] == 0:
        problems.append(("wrong length", "no labels; the devkit fails (AssertionError: empty file)"))
    elif num_points is not None and data.shape[0] != num_points:
        problems.append((
            "wrong length",
            f"{data.shape[0]} labels for a scan of {num_points} points; the devkit fails (ValueError)",
        ))
    if data.dtype.kind in "iu" and data.size:
        problems.extend(label_value_problems(data.ravel()))
    return problems


def _dtype_problem(dtype: np.dtype) -> str | None:
    if dtype.kind == "u" and dtype.itemsize == 2:
        return None  # uint16, either byte order: numpy reads both
    kind, size = dtype.kind, dtype.itemsize
    if (kind == "i" and size >= 2) or (kind == "u" and size == 4):
        verdict = "the devkit still accepts it"
    elif kind in "iu" and size == 1:
        verdict = "the devkit fails (OverflowError: 1000 does not fit the type)"
    elif kind == "u" and size == 8:
        verdict = "the devkit fails (IndexError: uint64 mixed with int64 gives float class indices)"
    elif kind == "b":
        verdict = "the devkit runs but reads every point as class 0"
    elif kind == "f":
        verdict = "the devkit fails (IndexError: float class indices)"
    else:
        verdict = "the devkit cannot use it"
    return f"dtype {dtype}, must be uint16; {verdict}"

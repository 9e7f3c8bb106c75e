"""Writing a challenge submission: one uint16 .npz per keyframe and the split's submission.json.

    writer = SubmissionWriter(results_dir, "val", "tracking", parse_meta_overrides(["use_map=true"]))
    for scan in keyframes:
        writer.add(scan.token, labels)             # class * 1000 + id, one per point, in file order
    summary = writer.finish()                      # writes <results>/val/submission.json

The .npz files are what np.savez_compressed(path, data=labels.astype(np.uint16)) would give, except
that the zip member's timestamp and attributes are fixed, so identical labels give identical bytes.
Every file goes to a temporary name in its folder first and is renamed into place, so an
interrupted run never leaves a truncated file under a real name (the validator reports leftovers).
"""

from __future__ import annotations

import io
import json
import os
import re
import shutil
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lptpipe.atomic import atomic_write_bytes
from lptpipe.errors import LptpipeError
from lptpipe.submission.labels import label_value_problems
from lptpipe.submission.layout import (
    NPZ_KEY,
    NPZ_SUFFIX,
    check_task,
    is_leftover_temporary,
    npz_dir,
    npz_path,
    submission_json_path,
    submission_meta,
    temporary_path,
)

# The earliest time a zip entry can record; any fixed value makes the bytes reproducible.
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)
_TOKEN = re.compile(r"[A-Za-z0-9_-]+")


class SubmissionError(LptpipeError):
    """Labels or a token that cannot go into a valid submission."""


def encode_npz(labels: np.ndarray) -> bytes:
    """The bytes of a compressed .npz holding `labels` as little-endian uint16 under key 'data'."""
    array = np.ascontiguousarray(labels, dtype="<u2")
    npy = io.BytesIO()
    np.lib.format.write_array(npy, array, allow_pickle=False)
    member = zipfile.ZipInfo(f"{NPZ_KEY}.npy", date_time=_ZIP_EPOCH)
    member.compress_type = zipfile.ZIP_DEFLATED
    member.create_system = 3  # unix, whatever the writing machine
    member.external_attr = 0o644 << 16
    out = io.BytesIO()
    with zipfile.ZipFile(out, mode="w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(member, npy.getvalue())
    return out.getvalue()


def check_labels(labels: np.ndarray, where: str) -> np.ndarray:
    """Labels as uint16, or a SubmissionError naming every rule they break."""
    labels = np.asarray(labels)
    if labels.ndim != 1:
        raise SubmissionError(f"{where}: labels must be 1-D, got shape {labels.shape}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise SubmissionError(f"{where}: labels must be integers, got {labels.dtype}")
    if labels.shape[0] == 0:
        raise SubmissionError(f"{where}: no labels (the devkit rejects empty files)")
    problems = label_value_problems(labels)
    if problems:
        raise SubmissionError(f"{where}: " + "; ".join(message for _, message in problems))
    return labels.astype(np.uint16)


def encode_submission_json(task: str, flags: Mapping[str, bool] | None = None) -> bytes:
    meta = submission_meta(task, flags)
    return (json.dumps({"meta": meta}, indent=2) + "\n").encode()


@dataclass(frozen=True)
class WrittenSubmission:
    npz_dir: Path
    submission_json: Path
    files: int                  # keyframe files written by this writer
    stale: tuple[Path, ...]     # .npz files in the folder that this writer did not write (kept unless removed)


class SubmissionWriter:
    """Writes one split of a submission; `add` every keyframe, then `finish`.

    flags: use_* overrides of submission.json's meta (defaults: LiDAR only), e.g. from
    layout.parse_meta_overrides(--meta items). Files of an earlier run in the same folder are
    overwritten where this run writes the same keyframe; `finish` lists the others as stale.
    """

    def __init__(self, results_dir: Path, split: str, task: str, flags: Mapping[str, bool] | None = None) -> None:
        self.results_dir = Path(results_dir)
        self.split = split
        self.task = check_task(task)
        self._json = encode_submission_json(task, flags)  # bad flags fail here, before any file is written
        self.npz_dir = npz_dir(self.results_dir, split)
        self.npz_dir.mkdir(parents=True, exist_ok=True)
        self._written: set[str] = set()

    def add(self, lidar_token: str, labels: np.ndarray) -> Path:
        """Write one keyframe's labels (class * 1000 + instance per point, in the scan's point order)."""
        if not isinstance(lidar_token, str) or not _TOKEN.fullmatch(lidar_token):
            raise SubmissionError(f"{lidar_token!r} is not a sample_data token (letters, digits, '-' and '_')")
        if lidar_token in self._written:
            raise SubmissionError(f"keyframe {lidar_token} was already added to this submission")
        path = npz_path(self.results_dir, self.split, lidar_token)
        atomic_write_bytes(path, encode_npz(check_labels(labels, str(path))), tmp=temporary_path(path, os.getpid()))
        self._written.add(lidar_token)
        return path

    def finish(self, *, remove_stale: bool = False) -> WrittenSubmission:
        """Write submission.json; with remove_stale, delete .npz files this writer did not write."""
        json_path = submission_json_path(self.results_dir, self.split)
        json_path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(json_path, self._json, tmp=temporary_path(json_path, os.getpid()))
        stale = tuple(
            p for p in sorted(self.npz_dir.glob(f"*{NPZ_SUFFIX}"))
            if p.name[: -len(NPZ_SUFFIX)] not in self._written
        )
        if remove_stale:
            for p in stale:
                p.unlink()
        return WrittenSubmission(self.npz_dir, json_path, len(self._written), stale)


def foreign_entries(results_dir: Path, split: str) -> list[Path]:
    """What a submission of `split` in results_dir would replace and did not write: anything in panoptic/<split>/
    but keyframe files, anything in <split>/ but submission.json. A submission replaces both folders whole."""
    found = []
    folder = npz_dir(results_dir, split)
    if folder.is_dir():
        found += [p for p in sorted(folder.iterdir())
                  if not (p.name.endswith(NPZ_SUFFIX) and p.is_file()) and not is_leftover_temporary(p.name)]
    elif folder.exists():
        found.append(folder)
    meta = submission_json_path(results_dir, split)
    if meta.parent.is_dir():
        found += [p for p in sorted(meta.parent.iterdir()) if p != meta and not is_leftover_temporary(p.name)]
    elif meta.parent.exists():
        found.append(meta.parent)
    return found


_REPLACED = ".replaced"  # in a staging folder: the earlier submission's folders while the new ones move in
_INSTALLED = ".installed"  # in a staging folder: both moved in; what is left is to delete the earlier ones


def _split_folders(results_dir: Path, split: str) -> tuple[Path, Path]:
    return npz_dir(results_dir, split), submission_json_path(results_dir, split).parent


def install_split(staging: Path, results_dir: Path, split: str) -> tuple[Path, ...]:
    """Move a split's submission, written whole under `staging` (a results folder on the same file system),
    into results_dir, replacing an earlier one of the split; returns the earlier one's keyframe files that
    the new one does not have (now removed). Each folder moves by renames, the earlier one into staging first;
    a run killed before both are in leaves staging to roll_back_install."""
    new_names = {p.name for p in npz_dir(staging, split).glob(f"*{NPZ_SUFFIX}")}
    old_files = sorted(npz_dir(results_dir, split).glob(f"*{NPZ_SUFFIX}"))
    replaced = staging / _REPLACED
    replaced.mkdir()
    for i, (new, dest) in enumerate(zip(_split_folders(staging, split), _split_folders(results_dir, split),
                                        strict=True)):
        if dest.exists():
            os.replace(dest, replaced / str(i))
        else:
            (replaced / f"{i}.absent").touch()  # nothing to put back: the new folder just goes
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(new, dest)
    (staging / _INSTALLED).touch()
    shutil.rmtree(replaced)
    return tuple(npz_dir(results_dir, split) / p.name for p in old_files if p.name not in new_names)


def roll_back_install(staging: Path, results_dir: Path, split: str) -> None:
    """Undo what a killed install_split did with `staging`: the earlier submission goes back in place (unless the
    new one was in whole), so a kill leaves the earlier submission or the new one, never a mix or neither."""
    replaced = staging / _REPLACED
    if (staging / _INSTALLED).exists() or not replaced.is_dir():
        return
    for i, dest in enumerate(_split_folders(results_dir, split)):
        old, absent = replaced / str(i), replaced / f"{i}.absent"
        if not (old.exists() or absent.exists()):
            continue  # the install had not reached this folder
        if dest.exists():  # the new folder had moved in: it goes back to staging, deleted with it
            os.replace(dest, staging / f".discarded-{i}")
        if old.exists():
            os.replace(old, dest)

"""Putting a submission in place: written and validated aside, then moved over the split's earlier one."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import shutil
import socket
from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np

from lptpipe.atomic import WriteError, is_write_refused
from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.errors import ConfigError, LptpipeError
from lptpipe.locks import FolderItselfLock, pid_alive
from lptpipe.paths import check_folder_target
from lptpipe.submission.layout import npz_dir, submission_json_path
from lptpipe.submission.validator import Problem, validate_submission
from lptpipe.submission.writer import (
    SubmissionWriter,
    WrittenSubmission,
    foreign_entries,
    install_split,
    roll_back_install,
)

_STAGING_PREFIX = ".lptpipe-submit-"


def install_submission(
    labels: Iterable[tuple[str, np.ndarray]],
    reader: NuScenesReader,
    results_dir: Path,
    split: str,
    task: str,
    flags: Mapping[str, bool] | None = None,
) -> tuple[WrittenSubmission, list[Problem]]:
    """Write the challenge submission of `split` from `labels`, (lidar token, uint16 labels) of every keyframe,
    validated.

    Everything is written and validated in a staging folder inside results_dir first, and only a valid
    submission replaces the split's earlier one (its keyframe files the new one lacks go with it): a failure
    on the way (a corrupt label file, a full disk, Ctrl-C) or an invalid result leaves results_dir as it was.
    Returns (the writer's WrittenSubmission, its `stale` the earlier files removed; the validator's problems,
    with results_dir's paths: empty when the submission was installed).
    A second submit into the same results_dir while one runs is refused before it writes anything.
    """
    results_dir = Path(results_dir)
    check_folder_target(results_dir, "--out")
    made = not results_dir.exists()
    results_dir.mkdir(parents=True, exist_ok=True)
    # Two submits into one folder would move each other's folders out from under them.
    lock = FolderItselfLock(results_dir, "another `lptpipe submit`")
    try:
        lock.acquire()
    except LptpipeError:
        if made:
            with contextlib.suppress(OSError):
                results_dir.rmdir()
        raise
    try:
        return _install_locked(labels, reader, results_dir, made, split, task, flags)
    finally:
        lock.release()


def _install_locked(
    labels: Iterable[tuple[str, np.ndarray]],
    reader: NuScenesReader,
    results_dir: Path,
    made: bool,
    split: str,
    task: str,
    flags: Mapping[str, bool] | None,
) -> tuple[WrittenSubmission, list[Problem]]:
    host = socket.gethostname().replace("/", "_")
    prefix = f"{_STAGING_PREFIX}{split}-{host}-"
    for leftover in sorted(results_dir.glob(f"{prefix}*")):
        pid = leftover.name[len(prefix):]
        if pid.isdigit() and not pid_alive(int(pid)):  # a submit on this host that was killed
            roll_back_install(leftover, results_dir, split)
            shutil.rmtree(leftover, ignore_errors=True)
    foreign = foreign_entries(results_dir, split)
    if foreign:
        shown = ", ".join(str(p) for p in foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        raise ConfigError(
            f"{results_dir}: a submission of {split} replaces {npz_dir(results_dir, split)} and "
            f"{submission_json_path(results_dir, split).parent} whole, and they hold what no submission writes: "
            f"{shown}; move it away or give another --out"
        )
    staging = results_dir / f"{prefix}{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    installed = False
    try:
        writer = SubmissionWriter(staging, split, task, flags)
        for token, scan_labels in labels:
            writer.add(token, scan_labels)
        written = dataclasses.replace(writer.finish(), npz_dir=npz_dir(results_dir, split),
                                      submission_json=submission_json_path(results_dir, split))
        problems = validate_submission(staging, reader, split, task=task)
        if problems:
            moved = [dataclasses.replace(p, path=results_dir / p.path.relative_to(staging))
                     if p.path.is_relative_to(staging) else p for p in problems]
            return written, moved
        stale = install_split(staging, results_dir, split)
        installed = True
    except OSError as e:
        if isinstance(e, WriteError) or is_write_refused(e):  # name --out, not the staging folder just removed
            raise WriteError(results_dir, e) from e
        raise
    finally:
        if not installed:
            roll_back_install(staging, results_dir, split)  # interrupted while moving in: the earlier one back
        shutil.rmtree(staging, ignore_errors=True)
        if made and not installed:  # made for this submission, which is not there: "as it was" is no folder
            for folder in (npz_dir(results_dir, split).parent, results_dir):
                with contextlib.suppress(OSError):
                    folder.rmdir()
    return dataclasses.replace(written, stale=stale), []

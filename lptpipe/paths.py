"""Checks that a path given on the command line can take what the command will write there, made before any work
starts: a run that fails after minutes of work because --out names a file under a file would waste them, and an
output folder that is `/`, the home folder, the dataset or a work dir would put what the user cannot afford to
lose in the way of what the command replaces (check_not_precious)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

from lptpipe.errors import ConfigError


def _nearest_existing(paths: tuple[Path, ...]) -> Path | None:
    return next((p for p in paths if p.exists()), None)


def check_folder_target(path: Path, option: str) -> None:
    """ConfigError where `path`, a folder the command makes or writes into, or a folder above it, is a file."""
    path = Path(path)
    found = _nearest_existing((path, *path.parents))
    if found is not None and not found.is_dir():
        raise ConfigError(f"{option} {path}: {found} is a file, not a folder")


def check_file_target(path: Path, option: str, expected: str) -> None:
    """ConfigError where `path`, a file the command writes, is a folder, or a folder above it is a file.

    expected: what the option should name, for the message (e.g. "the metrics file to write").
    """
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{option} {path} is a folder; give {expected}")
    found = _nearest_existing(path.parents)
    if found is not None and not found.is_dir():
        raise ConfigError(f"{option} {path}: {found} is a file, not a folder")


def path_kind(path: Path) -> str:
    """What is at `path`, symlinks followed: "file", "folder", "device file", "named pipe (FIFO)", "socket", or
    "missing" (nothing there, or a dangling link)."""
    try:
        mode = Path(path).stat().st_mode
    except (FileNotFoundError, NotADirectoryError):
        return "missing"
    if stat.S_ISREG(mode):
        return "file"
    if stat.S_ISDIR(mode):
        return "folder"
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return "device file"
    if stat.S_ISFIFO(mode):
        return "named pipe (FIFO)"
    return "socket" if stat.S_ISSOCK(mode) else "special file"


def _resolved(path: Path) -> Path:
    return Path(os.path.realpath(Path(path).expanduser()))


def _home() -> Path | None:
    try:
        return _resolved(Path.home())
    except (RuntimeError, KeyError):  # no HOME and no password entry: there is no home folder to protect
        return None


def check_not_precious(
    path: Path,
    option: str,
    *,
    dataset_root: Path | None = None,
    work_dir: Path | None = None,
    effect: str = "what the command writes there could replace what is there",
) -> None:
    """ConfigError where `path`, a folder a command writes into, is `/`, the home folder, or the dataset root, the
    work dir or a folder inside either (symlinks and '..' resolved first): the dataset cannot be made again and a
    work dir holds hours of work, so no command output may land among them. A folder beside them is fine.

    effect: why writing there would do harm, for the message (e.g. "a submission replaces its split's folders
    whole").
    """
    resolved = _resolved(path)
    reason = None
    if resolved == Path(resolved.anchor):
        reason = "is the root folder"
    elif resolved == _home():
        reason = "is your home folder"
    else:
        for what, root in (("dataset root", dataset_root), ("work dir", work_dir)):
            if root is None:
                continue
            precious = _resolved(root)
            if resolved == precious:
                reason = f"is the {what}"
            elif resolved.is_relative_to(precious):
                reason = f"lies inside the {what} {precious}"
            if reason:
                break
    if reason is not None:
        given = Path(path).expanduser()
        shown = "" if Path(os.path.abspath(given)) == resolved else f" (that is {resolved})"
        raise ConfigError(f"{option} {path}{shown}: {reason}, and {effect}; give {option} a folder of its own")

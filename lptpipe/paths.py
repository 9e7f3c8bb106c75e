"""Checks that a path given on the command line can take what the command will write there, made before any work
starts: a run that fails after minutes of work because --out names a file under a file would waste them."""

from __future__ import annotations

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

"""Writing files so that a reader, or a run killed at any instant, sees the old content or the new, never a mix.

Every file lptpipe writes goes through here: written under a temporary name in the same folder, flushed, renamed
over the final name, and the rename itself flushed (it lives in the folder's entry, not in the file).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path


def fsync_dir(directory: Path) -> None:
    """Make a rename inside `directory` durable."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_file(path: Path) -> None:
    with open(path, "rb+") as f:
        os.fsync(f.fileno())


def commit_file(tmp: Path, final: Path) -> None:
    """Flush `tmp` to disk and rename it over `final` (same folder, so the rename is atomic)."""
    fsync_file(tmp)
    os.replace(tmp, final)
    fsync_dir(final.parent)


def atomic_write(path: Path, write: Callable[[Path], None], tmp: Path | None = None) -> None:
    """Replace `path` by what `write(tmp)` writes to `tmp` (same folder; default `<name>.<pid>.tmp`).

    A failure on the way, Ctrl-C included, leaves `path` as it was and removes `tmp`.
    """
    path = Path(path)
    tmp = tmp if tmp is not None else path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        commit_file(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_bytes(path: Path, data: bytes, tmp: Path | None = None) -> None:
    atomic_write(path, lambda t: t.write_bytes(data), tmp)


def atomic_write_text(path: Path, text: str, tmp: Path | None = None) -> None:
    atomic_write(path, lambda t: t.write_text(text, encoding="utf-8"), tmp)

"""Writing files so that a reader, or a run killed at any instant, sees the old content or the new, never a mix.

Every file lptpipe writes goes through here: written under a temporary name in the same folder, flushed, renamed
over the final name, and the rename itself flushed (it lives in the folder's entry, not in the file).

A write that fails (a read-only folder, a full disk, a quota) raises WriteError naming the final path, never the
temporary one, which is gone by then: "<path>: cannot write: No space left on device".
"""

from __future__ import annotations

import errno
import os
import re
from collections.abc import Callable
from pathlib import Path

from lptpipe.errors import LptpipeError, PathError

# Errors that say the file system takes no more data there, whichever file is written: "cannot write".
WRITE_ERRNOS = frozenset({errno.EROFS, errno.ENOSPC, errno.EDQUOT, errno.EFBIG})


class WriteError(PathError, OSError):
    """A file or folder could not be written: "<path>: cannot write: <cause>". An OSError too, so that a caller
    that can do without the file (a cache) still catches it as one."""

    def __init__(self, path: str | Path, cause: OSError) -> None:
        super().__init__(path, f"cannot write: {os_error_cause(cause)}")
        self.errno = cause.errno


def os_error_cause(error: OSError) -> str:
    """What went wrong, without the path: "No space left on device". Errors of other libraries (pyarrow's) carry
    a long strerror of their own; the errno's standard text says the same in the words a user knows."""
    if error.errno is not None and (error.errno in WRITE_ERRNOS or not error.strerror):
        return os.strerror(error.errno)
    return error.strerror or str(error) or type(error).__name__


_LIBRARY_OS_ERROR = re.compile(r"\(os error (\d+)\)")  # how Rust libraries (safetensors) report an I/O error


def as_os_error(error: BaseException) -> OSError | None:
    """The OSError behind a failed write: `error` itself, or the one a library reports only in its message
    (safetensors: "I/O error: No space left on device (os error 28)"); None for anything else."""
    if isinstance(error, OSError):
        return error
    found = _LIBRARY_OS_ERROR.search(str(error)) if isinstance(error, Exception) else None
    if found is None:
        return None
    number = int(found.group(1))
    return OSError(number, os.strerror(number))


def is_write_refused(error: BaseException) -> bool:
    """The file system refused data (read-only, full, quota): the path and the cause say all, no traceback."""
    return isinstance(error, OSError) and error.errno in WRITE_ERRNOS


def describe_os_error(error: OSError, writing: str | Path | None = None) -> str:
    """One line for an OSError: "<path>: cannot write: <cause>" where the file system refuses data (read-only,
    full, quota), "<path>: <cause>" otherwise. The path is the error's own file name; for a refused write that
    names none (pyarrow's, a plain file's flush), `writing`, the file being written."""
    if isinstance(error, LptpipeError):
        return str(error)
    cause = os_error_cause(error)
    where = error.filename
    if is_write_refused(error):
        cause = f"cannot write: {cause}"
        where = where if where is not None else writing
    return f"{where}: {cause}" if where is not None else f"{type(error).__name__}: {cause}"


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

    A failure on the way, Ctrl-C included, leaves `path` as it was and removes `tmp`; an OSError is raised as a
    WriteError naming `path`.
    """
    path = Path(path)
    tmp = tmp if tmp is not None else path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        commit_file(tmp, path)
    except BaseException as e:
        _remove_quietly(tmp)
        cause = as_os_error(e)
        if cause is None or isinstance(e, LptpipeError):
            raise
        raise WriteError(path, cause) from e


def _remove_quietly(tmp: Path) -> None:
    """Remove a temporary file; where that fails too (a folder made read-only meanwhile), the first error is the
    one to report, and the next run's stray-temporary sweep or the validator's leftover check finds the file."""
    try:
        tmp.unlink(missing_ok=True)
    except OSError:
        pass


def atomic_write_bytes(path: Path, data: bytes, tmp: Path | None = None) -> None:
    atomic_write(path, lambda t: t.write_bytes(data), tmp)


def atomic_write_text(path: Path, text: str, tmp: Path | None = None) -> None:
    atomic_write(path, lambda t: t.write_text(text, encoding="utf-8"), tmp)

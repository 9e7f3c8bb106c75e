"""One lock per folder a process writes, so two lptpipe runs never write the same scene
(lptpipe.pipeline.lock.SceneLock) or train the same run folder (lptpipe.training.run_dir.RunLock): both are a
FolderLock. A results folder, which is uploaded as it
is, takes a FolderItselfLock instead, which puts no file in it.

fcntl.flock on <scene>/lptpipe.lock, non-blocking: the second run fails that scene at once, naming
the holder. The kernel drops a flock when its process dies, however it dies, so a killed run never
leaves a scene locked. The holder writes its pid and start time into the file for that message and
empties it on release; the file itself stays. Only RunLock removes its file, with a run folder that it
made and that a refused run left unused (RunLock.discard_if_unused). Unlinking a flock file could let two
processes lock two different inodes, so acquire takes a lock only on the file that is at the path once
it is locked, and opens the path again otherwise.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
from pathlib import Path
from typing import Any, ClassVar

from lptpipe.errors import LptpipeError
from lptpipe.timestamps import utc_now

LOCK_NAME = "lptpipe.lock"


def _read_holder(path: Path) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


class FolderLock:
    """`with FolderLock(folder):` holds <folder>/lptpipe.lock or raises locked_error(holder) at once; subclasses
    say in locked_error what is locked."""

    # flock attempts in this process that found their lock held by someone else. acquire never waits or retries
    # on a held lock, so each is one refused acquire; counted, as DigestCache counts its hashing, so that a lock
    # which starts to poll shows as several attempts for one refused folder, not only as a slower run.
    attempts_refused: ClassVar[int] = 0

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / LOCK_NAME
        self._fd: int | None = None

    def locked_error(self, holder: dict[str, Any]) -> Exception:
        return LptpipeError(f"{self.path.parent} is in use by another lptpipe process (pid {holder.get('pid')}); "
                            f"lock file {self.path}")

    def _open(self) -> int:
        return os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)

    def _prepare(self) -> None:
        """Before each open: what must exist for it (RunLock makes its folder here)."""

    def _still_at_path(self, fd: int) -> bool:
        """Whether the file locked through fd is still the one at self.path (not unlinked meanwhile)."""
        try:
            at_path = os.stat(self.path)
        except FileNotFoundError:
            return False
        locked = os.fstat(fd)
        return (at_path.st_dev, at_path.st_ino) == (locked.st_dev, locked.st_ino)

    def _holder(self) -> dict[str, Any]:
        return _read_holder(self.path) or {}

    def _record(self, fd: int) -> None:
        """Who holds it, for the second process's message; emptied again by _clear."""
        info = {"pid": os.getpid(), "host": socket.gethostname(), "started": utc_now()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)

    def _clear(self, fd: int) -> None:
        os.ftruncate(fd, 0)

    def acquire(self) -> None:
        while True:
            self._prepare()
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                FolderLock.attempts_refused += 1
                os.close(fd)
                raise self.locked_error(self._holder()) from None
            if self._still_at_path(fd):
                break
            os.close(fd)  # its holder removed it before letting go: lock the path's new file instead
        self._record(fd)
        self._fd = fd

    def release(self) -> None:
        if self._fd is None:
            return
        try:
            self._clear(self._fd)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> FolderLock:
        self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


class FolderItselfLock(FolderLock):
    """`with FolderItselfLock(folder, what):` a FolderLock on the folder's own inode rather than a file in it, or a
    LptpipeError that says `what` holds it. Nothing is written into the folder, so its contents stay exactly what
    is delivered; the price is that the error cannot name the holder's pid."""

    def __init__(self, folder: Path, what: str) -> None:
        super().__init__(folder)
        self.folder = Path(folder)
        self.what = what

    def locked_error(self, holder: dict[str, Any]) -> Exception:
        return LptpipeError(f"{self.folder} is in use: {self.what} is writing it now; wait for it to end")

    def _open(self) -> int:
        return os.open(self.folder, os.O_RDONLY | os.O_DIRECTORY)

    def _still_at_path(self, fd: int) -> bool:
        return True  # the folder is the lock: nothing removes it while it is held

    def _holder(self) -> dict[str, Any]:
        return {}

    def _record(self, fd: int) -> None:
        pass

    def _clear(self, fd: int) -> None:
        pass


def live_lock_holder(folder: Path) -> dict[str, Any] | None:
    """Who holds the folder's lock, as far as the lock file says: its {pid, host, started} if that
    process is alive on this host, else None. Does not take the lock, so it never gets in a run's way."""
    holder = _read_holder(folder / LOCK_NAME)
    if not holder or holder.get("host") != socket.gethostname() or not isinstance(holder.get("pid"), int):
        return None
    return holder if pid_alive(holder["pid"]) else None


def pid_alive(pid: int) -> bool:
    """Whether a process of this pid runs on this host (perhaps another user's); a zombie, killed and not yet
    reaped by its parent, does not."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            # pid (comm) state ...: comm may hold spaces and parentheses, the state follows the last ')'.
            return f.read().rpartition(b")")[2].split()[:1] != [b"Z"]
    except OSError:
        return True  # no /proc here: os.kill's answer stands

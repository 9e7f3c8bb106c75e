"""The run folder of `lptpipe train`: what the run is (run.json), its log (log.jsonl), its checkpoints.

run.json pins what decides the run's numbers (data, split, model and training configs, projection,
seed, ImageNet init). A second run into the same folder must be a --resume of the same run; anything
else is refused, so one folder never mixes two runs' checkpoints.

RUN/lptpipe.lock is flock-ed by the process training the run (RunLock), so two `lptpipe train` never
train one folder at the same time; the kernel drops the lock when its holder dies, however it dies.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, TextIO

from lptpipe.atomic import WriteError, atomic_write_text
from lptpipe.errors import ConfigError
from lptpipe.locks import LOCK_NAME as LOCK_FILE
from lptpipe.locks import FolderLock
from lptpipe.paths import check_folder_target

RUN_FILE = "run.json"
LOG_FILE = "log.jsonl"
FINAL_MODEL = "model.safetensors"
RUN_FORMAT = "lptpipe-train-run/1"
# What every run.json's identity holds (write_run's callers put them all there); init_from only when used.
IDENTITY_KEYS = ("data", "version", "split", "model", "training", "project", "num_scans", "init_imagenet")
IDENTITY_TABLES = ("model", "training", "project")


def read_run(run_dir: Path) -> dict[str, Any] | None:
    path = run_dir / RUN_FILE
    if not path.is_file():
        return None
    try:
        run = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: unreadable run description ({e})") from e
    if not isinstance(run, dict) or run.get("format") != RUN_FORMAT:
        raise ConfigError(f"{path}: not a lptpipe training run (format {RUN_FORMAT} expected)")
    _check_run_record(path, run)
    return run


def _check_run_record(path: Path, run: dict[str, Any]) -> None:
    """What resolve reads from run.json is there, so a hand-edited file is an error naming it, not a KeyError."""
    identity = run.get("identity")
    if not isinstance(identity, dict):
        raise ConfigError(f"{path}: damaged run description: no 'identity' table (what the run is)")
    missing = [key for key in IDENTITY_KEYS if key not in identity]
    if missing:
        raise ConfigError(f"{path}: damaged run description: 'identity' lacks {', '.join(missing)}")
    not_tables = [key for key in IDENTITY_TABLES if not isinstance(identity[key], dict)]
    if not_tables:
        raise ConfigError(f"{path}: damaged run description: identity.{', identity.'.join(not_tables)} "
                          f"must be a table")
    if not isinstance(run.get("training"), dict):
        raise ConfigError(f"{path}: damaged run description: no 'training' table (the run's training config)")


def differences(saved: Any, current: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two JSON-like trees."""
    if isinstance(saved, dict) and isinstance(current, dict):
        out = []
        for key in sorted(set(saved) | set(current)):
            name = f"{prefix}.{key}" if prefix else str(key)
            if key not in saved or key not in current:
                out.append(name)
            else:
                out += differences(saved[key], current[key], name)
        return out
    return [] if saved == current else [prefix]


def check_same_run(run_dir: Path, saved: dict[str, Any], identity: dict[str, Any]) -> None:
    diffs = differences(saved["identity"], identity)
    if diffs:
        details = "; ".join(
            f"{d}: run has {_lookup(saved['identity'], d)!r}, now {_lookup(identity, d)!r}" for d in diffs[:6]
        )
        raise ConfigError(f"{run_dir / RUN_FILE}: --out holds another run ({details}); use a new --out")


def _lookup(tree: Any, dotted: str) -> Any:
    for key in dotted.split("."):
        if not isinstance(tree, dict) or key not in tree:
            return None
        tree = tree[key]
    return tree


def write_run(run_dir: Path, identity: dict[str, Any], extra: dict[str, Any]) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    record = {"format": RUN_FORMAT, "identity": identity, **extra}
    atomic_write_text(run_dir / RUN_FILE, json.dumps(record, indent=1, sort_keys=True) + "\n")


def check_fresh_out(run_dir: Path) -> None:
    """A new run needs a new or empty folder (the lock file of the command starting it aside)."""
    if read_run(run_dir) is not None:
        raise ConfigError(
            f"{run_dir}: already holds a training run ({RUN_FILE}); pass --resume to continue it, or use a new --out"
        )
    if run_dir.exists() and (not run_dir.is_dir() or any(p.name != LOCK_FILE for p in run_dir.iterdir())):
        raise ConfigError(f"{run_dir}: exists and is not an empty folder; use a new --out")


class RunLock(FolderLock):
    """`with RunLock(run_dir):` holds the run folder's lock for the whole run, or raises ConfigError at once.

    lptpipe.locks.FolderLock on RUN/lptpipe.lock; a folder that does not exist is made for it. The lock
    file stays when the run ends, as SceneLock's does, and check_fresh_out takes a folder holding only it for a
    new one. A run refused before it wrote anything calls discard_if_unused, so that it leaves no folder behind.
    """

    def __init__(self, run_dir: Path) -> None:
        super().__init__(run_dir)
        self.run_dir = Path(run_dir)
        self._made: list[Path] = []  # the folders acquire made, deepest first

    def _prepare(self) -> None:
        missing = [p for p in (self.run_dir, *self.run_dir.parents) if not p.exists()]
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._made.extend(p for p in missing if p not in self._made)

    def discard_if_unused(self) -> None:
        """While the lock is held: where acquire made the run folder and it holds nothing but the lock file,
        remove both, and the folders above it that acquire made and that are empty now. Another process that
        opened the lock file meanwhile finds it gone once it gets the lock, and starts again (FolderLock.acquire).
        """
        if self._fd is None or not self._made or any(p.name != LOCK_FILE for p in self.run_dir.iterdir()):
            return
        self.path.unlink(missing_ok=True)
        for folder in self._made:
            try:
                folder.rmdir()
            except OSError:  # no longer empty: something else writes there now
                break

    def locked_error(self, holder: dict[str, Any]) -> Exception:
        return ConfigError(
            f"{self.run_dir}: another lptpipe train is training this run (pid {holder.get('pid', 'unknown')}"
            f" on {holder.get('host', 'unknown host')}, started {holder.get('started', 'unknown')}); wait for "
            f"it to end, or stop it, before training this folder (lock file {self.path})"
        )

    def acquire(self) -> None:
        check_folder_target(self.run_dir, "--out")
        super().acquire()


class TrainingLog:
    """log.jsonl: one JSON object per iteration (iteration, lr, each loss, total, grad norm, time)."""

    def __init__(self, run_dir: Path, start_iteration: int) -> None:
        self.path = run_dir / LOG_FILE
        self._truncate(start_iteration)
        self._file: TextIO = open(self.path, "a", encoding="utf-8")  # closed in close()

    def _truncate(self, start_iteration: int) -> None:
        """Keep the entries of iterations before `start_iteration`: those after the checkpoint are redone."""
        if not self.path.exists():
            return
        kept = [line for line, entry in log_lines(self.path) if entry["iteration"] < start_iteration]
        atomic_write_text(self.path, "".join(f"{line}\n" for line in kept))

    def write(self, entry: dict[str, Any]) -> None:
        try:
            self._file.write(json.dumps(entry) + "\n")
            self._file.flush()
        except OSError as e:  # a full disk names no file: say which
            raise WriteError(self.path, e) from e

    def close(self) -> None:
        self._file.close()


def log_lines(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """(line, entry) for each entry of a log.jsonl; the file is only read.

    An unparsable last line is left out: a run killed while writing it leaves it half-written. Any other line
    that is not an entry with an integer iteration is a ConfigError naming the file and the line, since
    dropping it would lose a logged iteration without a word.
    """
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: unreadable training log ({e})") from e
    while lines and not lines[-1].strip():
        lines.pop()
    out = []
    for number, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            entry = json.loads(line)
        except ValueError as e:
            if number == len(lines):
                break  # the half-written last line of a killed run
            raise ConfigError(
                f"{path}: line {number} of {len(lines)} is not a JSON log entry ({e}); only a half-written last "
                f"line is dropped on --resume, so the log is left as it is: repair or remove that line"
            ) from None
        if not isinstance(entry, dict) or isinstance(entry.get("iteration"), bool) or not isinstance(
            entry.get("iteration"), int
        ):
            raise ConfigError(f"{path}: line {number} is not a log entry with an integer iteration; the log is "
                              f"left as it is: repair or remove that line")
        out.append((line, entry))
    return out


def check_log(run_dir: Path) -> None:
    """ConfigError if the run's log.jsonl has a damaged line other than a half-written last one."""
    if (run_dir / LOG_FILE).exists():
        log_lines(run_dir / LOG_FILE)


def read_log(run_dir: Path) -> list[dict[str, Any]]:
    return [entry for _, entry in log_lines(run_dir / LOG_FILE)]

"""The run folder of `lptpipe train`: what the run is (run.json), its log (log.jsonl), its checkpoints.

run.json pins what decides the run's numbers (data, split, model and training configs, projection,
seed, ImageNet init). A second run into the same folder must be a --resume of the same run; anything
else is refused, so one folder never mixes two runs' checkpoints.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, TextIO

from lptpipe.errors import ConfigError
from lptpipe.pipeline.atomic import atomic_write_text

RUN_FILE = "run.json"
LOG_FILE = "log.jsonl"
FINAL_MODEL = "model.safetensors"
RUN_FORMAT = "lptpipe-train-run/1"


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
    return run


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
    """A new run needs a new or empty folder."""
    if read_run(run_dir) is not None:
        raise ConfigError(
            f"{run_dir}: already holds a training run ({RUN_FILE}); pass --resume to continue it, or use a new --out"
        )
    if run_dir.exists() and (not run_dir.is_dir() or any(run_dir.iterdir())):
        raise ConfigError(f"{run_dir}: exists and is not an empty folder; use a new --out")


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
        kept = []
        for line in self.path.read_text(encoding="utf-8").splitlines():
            try:
                entry = json.loads(line)
            except ValueError:
                continue  # the half-written last line of a killed run
            iteration = entry.get("iteration") if isinstance(entry, dict) else None
            if isinstance(iteration, int) and iteration < start_iteration:
                kept.append(line)
        atomic_write_text(self.path, "".join(f"{line}\n" for line in kept))

    def write(self, entry: dict[str, Any]) -> None:
        self._file.write(json.dumps(entry) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def read_log(run_dir: Path) -> list[dict[str, Any]]:
    path = run_dir / LOG_FILE
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]

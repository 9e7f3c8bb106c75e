"""The Panoptic nuScenes submission layout and its submission.json metadata.

    <results>/panoptic/<split>/<lidar_sd_token>_panoptic.npz   uint16 `data`: class * 1000 + instance
    <results>/<split>/submission.json                           {"meta": {"task": ..., "use_*": bool}}

(eval/panoptic/README.md "Results format" and evaluate.py in the nuscenes-devkit; docs/formats.md, "Submission".)
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from pathlib import Path

from lptpipe.errors import ConfigError

TASKS = ("segmentation", "tracking")
META_FLAGS = ("use_camera", "use_lidar", "use_radar", "use_map", "use_external")
# lptpipe's method reads the LiDAR only.
DEFAULT_FLAGS: dict[str, bool] = {
    "use_camera": False,
    "use_lidar": True,
    "use_radar": False,
    "use_map": False,
    "use_external": False,
}
NPZ_SUFFIX = "_panoptic.npz"
NPZ_KEY = "data"

# What the writer's atomic write is named while it writes, and leaves if killed: `.<name>.tmp<pid>`.
_TEMPORARY = re.compile(r"\..+\.tmp\d+")


def temporary_path(path: Path, pid: int) -> Path:
    """Where the writer puts `path`'s bytes before renaming them into place."""
    return path.with_name(f".{path.name}.tmp{pid}")


def is_leftover_temporary(name: str) -> bool:
    """Whether a file name is what temporary_path makes: the writer replaces such a file, the validator calls it
    the leftover of an interrupted write."""
    return _TEMPORARY.fullmatch(name) is not None

_TRUE = ("true", "1", "yes")
_FALSE = ("false", "0", "no")


def npz_dir(results_dir: Path, split: str) -> Path:
    return Path(results_dir) / "panoptic" / split


def npz_path(results_dir: Path, split: str, lidar_token: str) -> Path:
    return npz_dir(results_dir, split) / f"{lidar_token}{NPZ_SUFFIX}"


def submission_json_path(results_dir: Path, split: str) -> Path:
    return Path(results_dir) / split / "submission.json"


def check_task(task: str) -> str:
    if task not in TASKS:
        raise ConfigError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
    return task


def parse_meta_overrides(items: Iterable[str]) -> dict[str, bool]:
    """'use_camera=true'-style strings (the CLI's --meta) -> {flag: bool}; every bad item is named."""
    flags: dict[str, bool] = {}
    errors: list[str] = []
    for item in items:
        key, sep, value = item.partition("=")
        key, value = key.strip(), value.strip()
        if not sep:
            errors.append(f"{item!r} is not key=value")
        elif key not in META_FLAGS:
            hint = " (the task is set with --task)" if key == "task" else ""
            errors.append(f"unknown key {key!r}{hint}; known: {', '.join(META_FLAGS)}")
        elif value.lower() in _TRUE:
            flags[key] = True
        elif value.lower() in _FALSE:
            flags[key] = False
        else:
            errors.append(f"{key}={value!r} is not a boolean (true/false, 1/0, yes/no)")
    if errors:
        raise ConfigError("--meta: " + "; ".join(errors))
    return flags


def submission_meta(task: str, flags: Mapping[str, bool] | None = None) -> dict[str, object]:
    """The "meta" object: the task, then every use_* flag (the defaults, overridden by `flags`)."""
    check_task(task)
    merged = dict(DEFAULT_FLAGS)
    for key, value in (flags or {}).items():
        if key not in META_FLAGS:
            raise ConfigError(f"submission meta: unknown key {key!r}; known: {', '.join(META_FLAGS)}")
        if not isinstance(value, bool):
            raise ConfigError(f"submission meta: {key} must be a bool, got {value!r}")
        merged[key] = value
    if not merged["use_lidar"]:
        # The flags put a submission in the lidar track or the open one: this one would say that a method that
        # reads only the LiDAR did not use it.
        raise ConfigError("submission meta: use_lidar=false, but lptpipe's method reads the LiDAR (it is the "
                          "input of every stage); its submissions say use_lidar=true")
    return {"task": task, **{key: merged[key] for key in META_FLAGS}}

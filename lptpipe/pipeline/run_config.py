"""<work>/run.json: the configuration a run was started with, so `resume --work W` needs nothing else.

Its content is whatever the caller records (data root, version, backend, checkpoint, overrides,
scene list, ...), as JSON values; paths are stored as strings.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lptpipe import __version__
from lptpipe.errors import ConfigError
from lptpipe.paths import check_folder_target
from lptpipe.pipeline.atomic import atomic_write_text
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.manifest import utc_now

RUN_CONFIG_NAME = "run.json"
RUN_CONFIG_FORMAT = 1


def _json_default(value: Any) -> Any:
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if isinstance(value, tuple | set | frozenset):
        return list(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def save_run_config(work_dir: str | Path, config: Mapping[str, Any]) -> Path:
    """Write <work>/run.json atomically (creating the work dir) and return its path."""
    work_dir = Path(work_dir)
    check_folder_target(work_dir, "--work")
    work_dir.mkdir(parents=True, exist_ok=True)
    data = {"format": RUN_CONFIG_FORMAT, "lptpipe_version": __version__, "saved": utc_now(), "config": dict(config)}
    try:
        text = json.dumps(data, indent=2, sort_keys=True, default=_json_default, allow_nan=False)
    except (TypeError, ValueError) as e:
        raise ConfigError(f"run configuration cannot be recorded in {RUN_CONFIG_NAME}: {e}") from None
    path = work_dir / RUN_CONFIG_NAME
    atomic_write_text(path, text + "\n")
    return path


def load_run_config(work_dir: str | Path) -> dict[str, Any]:
    """The `config` saved by save_run_config; a clear error if W is not an lptpipe work dir."""
    check_folder_target(Path(work_dir), "--work")
    path = Path(work_dir) / RUN_CONFIG_NAME
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise WorkFileError(path, "not found: is this the work dir of an lptpipe run?") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise WorkFileError(path, f"not valid JSON ({e})") from None
    if not isinstance(data, dict) or data.get("format") != RUN_CONFIG_FORMAT or not isinstance(
        data.get("config"), dict
    ):
        raise WorkFileError(path, f"not an lptpipe run configuration of format {RUN_CONFIG_FORMAT}")
    return data["config"]

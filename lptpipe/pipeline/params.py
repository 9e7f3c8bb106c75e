"""Stage parameters: the defaults of manifests/stages.toml (overrides: lptpipe.overrides)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lptpipe.config_files import config_dir, load_toml
from lptpipe.errors import ConfigError

StageParams = dict[str, dict[str, Any]]  # section (usually the stage name) -> parameter -> value

STAGES_MANIFEST = "stages.toml"
METHOD_DEFAULTS_HELP = (
    "Run the method with its own default settings (manifests/stages.toml) instead of the settings the model "
    "checkpoint recommends for its network (the shipped model's: benchmarks/RESULTS.md). Your --set values apply "
    "either way; the oracle backend never uses recommended settings."
)


def load_stage_defaults(path: str | Path | None = None) -> StageParams:
    """The default parameters of every stage; `path` defaults to the installed manifests/stages.toml."""
    path = Path(path) if path is not None else config_dir() / STAGES_MANIFEST
    data = load_toml(path)
    for section, values in data.items():
        if not isinstance(values, dict):
            raise ConfigError(f"{path}: top-level key {section!r} must be a [section] of stage parameters")
    return data

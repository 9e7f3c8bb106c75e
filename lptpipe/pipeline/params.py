"""Stage parameters: the defaults of manifests/stages.toml with the sensor's of manifests/sensors.toml (read by
lptpipe.config_files.load_stage_defaults; overrides: lptpipe.overrides)."""

from __future__ import annotations

from typing import Any

from lptpipe.config_files import load_stage_defaults, sensor_defaults

__all__ = ["METHOD_DEFAULTS_HELP", "StageParams", "load_stage_defaults", "sensor_defaults"]

StageParams = dict[str, dict[str, Any]]  # section (usually the stage name) -> parameter -> value
METHOD_DEFAULTS_HELP = (
    "Run the method with its own default settings (manifests/stages.toml) instead of the settings the model "
    "checkpoint recommends for its network (the shipped model's: benchmarks/RESULTS.md). Your --set values apply "
    "either way; the oracle backend never uses recommended settings."
)

"""Stage parameters: the defaults of manifests/stages.toml (overrides: lptpipe.overrides)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lptpipe.config_files import config_dir, load_toml
from lptpipe.errors import ConfigError

StageParams = dict[str, dict[str, Any]]  # section (usually the stage name) -> parameter -> value

STAGES_MANIFEST = "stages.toml"
SENSORS_MANIFEST = "sensors.toml"
METHOD_DEFAULTS_HELP = (
    "Run the method with its own default settings (manifests/stages.toml) instead of the settings the model "
    "checkpoint recommends for its network (the shipped model's: benchmarks/RESULTS.md). Your --set values apply "
    "either way; the oracle backend never uses recommended settings."
)


def load_stage_defaults(path: str | Path | None = None, sensor: str | None = None) -> StageParams:
    """The default parameters of every stage; `path` defaults to the installed manifests/stages.toml. With a
    sensor (a dataset's: lptpipe.data.dataset.Dataset.sensor), its section of manifests/sensors.toml is laid over
    them."""
    path = Path(path) if path is not None else config_dir() / STAGES_MANIFEST
    data = load_toml(path)
    for section, values in data.items():
        if not isinstance(values, dict):
            raise ConfigError(f"{path}: top-level key {section!r} must be a [section] of stage parameters")
    if sensor is not None:
        for section, values in sensor_defaults(sensor).items():
            unknown = sorted(set(values) - set(data.get(section, {})))
            if section not in data or unknown:
                raise ConfigError(f"{config_dir() / SENSORS_MANIFEST}: [{sensor}.{section}] sets "
                                  f"{', '.join(unknown) or 'a section'} that {path} does not have")
            data[section] = {**data[section], **values}
    return data


def sensor_defaults(sensor: str) -> StageParams:
    """The stage sections manifests/sensors.toml gives a sensor; ConfigError naming the file for an unknown one."""
    path = config_dir() / SENSORS_MANIFEST
    sensors = load_toml(path)
    if sensor not in sensors or not isinstance(sensors[sensor], dict):
        raise ConfigError(f"{path}: no sensor [{sensor}]; it has {', '.join(sorted(sensors))}")
    sections = sensors[sensor]
    for section, values in sections.items():
        if not isinstance(values, dict):
            raise ConfigError(f"{path}: [{sensor}] key {section!r} must be a [{sensor}.stage] section")
    return sections

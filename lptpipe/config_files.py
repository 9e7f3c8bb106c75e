"""Reading the declarative inputs in the `manifests` package (stage defaults, models, taxonomy, splits)."""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any

from lptpipe.errors import ConfigError


def config_dir() -> Path:
    """The folder that holds the installed manifests."""
    return Path(str(resources.files("lptpipe_manifests")))


def load_toml(path: Path) -> dict[str, Any]:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError as e:
        raise ConfigError(f"{path}: manifest not found") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e})") from e


def dotted_items(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested tables flattened to 'section.key' -> leaf value, the names `--set` uses."""
    out: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(dotted_items(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def load_config_file(name: str) -> dict[str, Any]:
    """A TOML manifest by its path relative to the manifests folder, e.g. 'stages.toml'."""
    return load_toml(config_dir() / name)


@lru_cache(maxsize=1)
def official_splits() -> dict[str, tuple[str, ...]]:
    """The devkit's split lists (create_splits_scenes), split name -> scene names in official order."""
    path = config_dir() / "splits.json"
    with open(path) as f:
        data = json.load(f)
    return {name: tuple(scenes) for name, scenes in data["splits"].items()}


def split_scene_names(split: str) -> tuple[str, ...]:
    """The scene names of an official split, in the order the devkit evaluates them."""
    splits = official_splits()
    if split not in splits:
        raise ConfigError(f"unknown split {split!r}; the official splits are {', '.join(sorted(splits))}")
    return splits[split]


STAGES_MANIFEST = "stages.toml"
SENSORS_MANIFEST = "sensors.toml"


def load_stage_defaults(path: str | Path | None = None, sensor: str | None = None) -> dict[str, dict[str, Any]]:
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


def sensor_defaults(sensor: str) -> dict[str, dict[str, Any]]:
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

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

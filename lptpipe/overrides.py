"""Overrides of nested parameter tables from "section.key=value" strings (`--set`), for stages and training alike.

An override takes the type of its default (int, float, bool, str, list), so `--set project.width=1024` stays an
int and `--set infer.autocast=yes` is an error rather than a truthy string.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Mapping, Sequence
from typing import Any

from lptpipe.errors import ConfigError

TRUE_WORDS = ("true",)
FALSE_WORDS = ("false",)


def apply_overrides(
    defaults: Mapping[str, Mapping[str, Any]], overrides: Sequence[str]
) -> dict[str, dict[str, Any]]:
    """A copy of `defaults` with each "stage.param=value" applied in order (a later one wins)."""
    params: dict[str, dict[str, Any]] = copy.deepcopy({k: dict(v) for k, v in defaults.items()})
    for text in overrides:
        section, keys, raw = split_override(text)
        if section not in params:
            raise ConfigError(f"--set {text}: unknown stage {section!r}; stages with parameters: "
                              f"{', '.join(sorted(params))}")
        table: dict[str, Any] = params[section]
        for depth, key in enumerate(keys):
            name = ".".join([section, *keys[: depth + 1]])
            if key not in table:
                known = ", ".join(sorted(table)) or "none"
                raise ConfigError(f"--set {text}: unknown parameter {name!r}; {section} has: {known}")
            if depth < len(keys) - 1:
                if not isinstance(table[key], dict):
                    raise ConfigError(f"--set {text}: {name!r} is a value, not a table")
                table = table[key]
        table[keys[-1]] = parse_value(raw, table[keys[-1]], ".".join([section, *keys]))
    return params


def split_override(text: str) -> tuple[str, list[str], str]:
    """'stage.param=value' -> ('stage', ['param'], 'value'); the value may itself contain '=' or '.'."""
    key, sep, raw = text.partition("=")
    parts = key.strip().split(".")
    if not sep or len(parts) < 2 or not all(parts):
        raise ConfigError(f"--set {text!r}: expected stage.param=value, e.g. infer.seed=3")
    return parts[0], parts[1:], raw.strip()


def parse_value(raw: str, default: Any, name: str) -> Any:
    """`raw` converted to the type of `default`; a ConfigError naming the parameter if it does not fit."""
    # bool before int: bool is a subclass of int.
    if isinstance(default, bool):
        word = raw.lower()
        if word in TRUE_WORDS:
            return True
        if word in FALSE_WORDS:
            return False
        raise ConfigError(f"{name}={raw!r}: expected a bool (true or false)")
    if isinstance(default, int):
        try:
            return int(raw, 10)
        except ValueError:
            raise ConfigError(f"{name}={raw!r}: expected an int (the default is {default})") from None
    if isinstance(default, float):
        try:
            value = float(raw)
        except ValueError:
            raise ConfigError(f"{name}={raw!r}: expected a float (the default is {default})") from None
        if not math.isfinite(value):
            raise ConfigError(f"{name}={raw!r}: expected a finite float")
        return value
    if isinstance(default, str):
        return raw
    if isinstance(default, list | tuple) and all(isinstance(v, int | float) and not isinstance(v, bool)
                                                 for v in default):
        return _parse_number_list(raw, default, name)
    raise ConfigError(f"{name}: a {type(default).__name__} parameter cannot be set from the command line; "
                      "edit stages.toml instead")


def _parse_number_list(raw: str, default: list | tuple, name: str) -> list:
    """'[3840, 5280]' (or '3840,5280', or '[]') -> a list of the default's number type; where the default is
    empty, each item an int if it reads as one and a float otherwise (the stage's check says what it takes)."""
    body = raw.strip()
    if body.startswith("[") and body.endswith("]"):
        body = body[1:-1]
    items = [item.strip() for item in body.split(",")] if body.strip() else []
    kind = float if any(isinstance(v, float) for v in default) else int
    try:
        values = [kind(item) if default or _is_int(item) else float(item) for item in items]
    except ValueError:
        what = f"{kind.__name__}s such as {list(default)}" if default else "numbers such as [0.3] or [64, 1024]"
        raise ConfigError(f"{name}={raw!r}: expected a list of {what}") from None
    if not all(math.isfinite(v) for v in values):
        raise ConfigError(f"{name}={raw!r}: expected finite numbers")
    return values


def _is_int(text: str) -> bool:
    try:
        int(text, 10)
    except ValueError:
        return False
    return True

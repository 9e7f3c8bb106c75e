"""The [infer] parameters of manifests/stages.toml as a checked, typed InferParams."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any

from lptpipe.errors import ConfigError

BACKENDS = ("oracle", "model")

# The fusion constants a run may change without retraining (the fusion has no weights): the two whose values in
# EfficientLPT are not known (docs/method.md, "Panoptic fusion"); the checkpoints carry EfficientLPS's 0.0 and 0.1.
FUSION_OVERRIDES = ("score_thresh", "overlap_thresh")


@dataclass(frozen=True)
class InferParams:
    """The [infer] parameters (stages.toml's comments say what each does); defaults as in stages.toml."""

    backend: str = "model"
    seed: int = 0
    # None where stages.toml holds [] for "not set": the oracle at the native size, the checkpoint's fusion constant.
    oracle_input_size: tuple[int, int] | None = None
    device: str = "cpu"
    batch_size: int = 1
    autocast: bool = False
    fusion_score_thresh: float | None = None
    fusion_overlap_thresh: float | None = None
    range_gate: float = 0.0
    range_gate_fill_width: float = 1.5
    flip_test: bool = False

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> InferParams:
        """From the [infer] section (after --set overrides): each value checked, a ConfigError naming the first
        wrong key; unknown keys are an error, missing ones take the defaults."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"infer: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**{key: read(key, values[key]) for key, read in _READERS.items() if key in values})

    def fusion_overrides(self) -> dict[str, float]:
        """The PanopticFusion constants this run sets (name in FUSION_OVERRIDES -> value); the rest stay the
        checkpoint's."""
        set_values = {name: getattr(self, f"fusion_{name}") for name in FUSION_OVERRIDES}
        return {name: value for name, value in set_values.items() if value is not None}


def _backend(key: str, value: Any) -> str:
    if value not in BACKENDS:
        raise ConfigError(f"infer.{key} must be one of {', '.join(BACKENDS)}, got {value!r}")
    return value


def _positive_int(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"infer.{key} must be at least 1, got {value!r}")
    return value


def _seed(key: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ConfigError(f"infer.{key} must be an integer >= 0, got {value!r}")
    return value


def _input_size(key: str, value: Any) -> tuple[int, int] | None:
    if isinstance(value, list | tuple) and len(value) == 0:
        return None
    if (
        not isinstance(value, list | tuple)
        or len(value) != 2
        or any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in value)
    ):
        raise ConfigError(
            f"infer.{key} must be [] (the native size) or [height, width] of positive ints, got {value!r}"
        )
    return int(value[0]), int(value[1])


def _device(key: str, value: Any) -> str:
    if not isinstance(value, str):
        raise ConfigError(f"infer.{key} must be 'cpu' or 'cuda', got {value!r}")
    return value


def _bool(key: str, value: Any) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"infer.{key} must be true or false, got {value!r}")
    return value


def _fusion_override(key: str, value: Any) -> float | None:
    if isinstance(value, list | tuple) and len(value) == 0:
        return None
    if (
        not isinstance(value, list | tuple)
        or len(value) != 1
        or isinstance(value[0], bool)
        or not isinstance(value[0], int | float)
        or not 0.0 <= value[0] <= 1.0
    ):
        raise ConfigError(f"infer.{key} must be [] (the checkpoint's) or one value in [0, 1], got {value!r}")
    return float(value[0])


def _metres(key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= value < float("inf"):
        raise ConfigError(f"infer.{key} must be a length in metres >= 0, got {value!r}")
    return float(value)


# In the order the keys are checked, which decides the error a section with several wrong values gets.
_READERS: dict[str, Callable[[str, Any], Any]] = {
    "backend": _backend,
    "batch_size": _positive_int,
    "seed": _seed,
    "oracle_input_size": _input_size,
    "fusion_score_thresh": _fusion_override,
    "fusion_overlap_thresh": _fusion_override,
    "range_gate": _metres,
    "range_gate_fill_width": _metres,
    "flip_test": _bool,
    "device": _device,
    "autocast": _bool,
}

"""Names, tokens, timestamps and logs of a synthetic dataset: everything derived from the seed and the
scene names, nothing from the clock, dict order or the process.

Scene selection (the devkit's official split lists, manifests/splits.json):
- v1.0-mini: the ten mini scenes (mini_train + mini_val) in name order, which is the real scene.json
  order: scene-0061, scene-0103, scene-0553, scene-0655, scene-0757, scene-0796, scene-0916,
  scene-1077, scene-1094, scene-1100. `scenes=N` takes the first N (N >= 2 includes scene-0103 of
  mini_val).
- v1.0-trainval: all 850 by default; `scenes=N` takes the first N - n_val names of `train` and the first
  n_val = max(1, N // 5) of `val` (n_val = 0 for N = 1), so about 80 % train and 20 % val.
- v1.0-test: the 150 test scenes (the first N with `scenes=N`).
Scenes are written in name order.

Every scene's world depends only on (seed, scene name), so a scene is the same whichever N selects it.
"""

from __future__ import annotations

import hashlib
from datetime import datetime, timedelta, timezone

import numpy as np

from lptpipe.config_files import official_splits
from lptpipe.errors import ConfigError

VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
# The four nuScenes locations; Singapore drives on the left, Boston on the right.
LOCATIONS = (
    ("boston-seaport", True, "n008", -4),
    ("singapore-onenorth", False, "n015", 8),
    ("singapore-queenstown", False, "n015", 8),
    ("singapore-hollandvillage", False, "n015", 8),
)
TIME_BASE_US = 1_532_400_000_647_951  # 2018-07-24 02:40 UTC: every scene's timestamps start from here
SCENE_TIME_SPACING_US = 100_000_000  # scene number n starts n * 100 s after the base
SCAN_PERIOD_US = 50_000  # 20 Hz
SCANS_PER_KEYFRAME = 10  # keyframes at 2 Hz


def token(seed: int, *parts: object) -> str:
    """A 32-hex-character token, a function of the seed and what the record is."""
    text = "|".join(["lptpipe-synth", str(seed), *(str(p) for p in parts)])
    return hashlib.md5(text.encode()).hexdigest()


def fixed_token(*parts: object) -> str:
    """Tokens of the fixed vocabulary tables (category, attribute, sensor): the same in every dataset."""
    return hashlib.md5("|".join(["lptpipe-synth", *(str(p) for p in parts)]).encode()).hexdigest()


def scene_names(version: str, scenes: int | None) -> list[str]:
    if version not in VERSIONS:
        raise ConfigError(f"unknown version {version!r}; choose one of {', '.join(VERSIONS)}")
    splits = official_splits()
    if version == "v1.0-mini":
        pool = sorted(splits["mini_train"] + splits["mini_val"])
    elif version == "v1.0-trainval":
        pool = list(splits["train"]) + list(splits["val"])
    else:
        pool = list(splits["test"])
    if scenes is None:
        return sorted(pool)
    if not 1 <= scenes <= len(pool):
        raise ConfigError(f"scenes must be between 1 and {len(pool)} for {version}, got {scenes}")
    if version == "v1.0-trainval":
        # A fifth from val, but no more than val has: above 750 scenes the rest comes from train.
        n_val = min(len(splits["val"]), max(1, scenes // 5)) if scenes >= 2 else 0
        chosen = list(splits["train"])[: scenes - n_val] + list(splits["val"])[:n_val]
    else:
        chosen = pool[:scenes]
    return sorted(chosen)


def scene_number(name: str) -> int:
    return int(name.split("-")[1])


def scene_rng(seed: int, name: str, *purpose: int) -> np.random.Generator:
    return np.random.default_rng([seed, scene_number(name), *purpose])


def scene_start_us(name: str) -> int:
    return TIME_BASE_US + scene_number(name) * SCENE_TIME_SPACING_US


def log_name(vehicle: str, utc_offset_h: int, start_us: int) -> str:
    """nuScenes-style log file name: vehicle, local start date and time, UTC offset."""
    tz = timezone(timedelta(hours=utc_offset_h))
    local = datetime.fromtimestamp(start_us // 1_000_000, tz=tz)
    return f"{vehicle}-{local:%Y-%m-%d-%H-%M-%S}{local:%z}"


def date_captured(utc_offset_h: int, start_us: int) -> str:
    tz = timezone(timedelta(hours=utc_offset_h))
    return f"{datetime.fromtimestamp(start_us // 1_000_000, tz=tz):%Y-%m-%d}"

"""Per-channel normalisation statistics of the range image, computed from training data and kept with a checkpoint.

Channels [range, intensity, x, y, z] (lptpipe.geometry.projection.CHANNELS). Statistics are over valid pixels only
(range >= 0; empty pixels hold range -1), never copied from KITTI: nuScenes intensity is 0..255, KITTI's 0..1.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from lptpipe.errors import ConfigError

NUM_CHANNELS = 5


@dataclass(frozen=True)
class Normalisation:
    """mean and std per channel of [range, intensity, x, y, z], over valid (non-empty) pixels."""

    mean: tuple[float, ...]
    std: tuple[float, ...]

    def __post_init__(self) -> None:
        mean = tuple(float(m) for m in self.mean)
        std = tuple(float(s) for s in self.std)
        if len(mean) != NUM_CHANNELS or len(std) != NUM_CHANNELS:
            raise ConfigError(f"normalisation needs {NUM_CHANNELS} means and stds, got {len(mean)} and {len(std)}")
        if not all(math.isfinite(m) for m in mean) or not all(math.isfinite(s) and s > 0 for s in std):
            raise ConfigError(f"normalisation: means must be finite and stds positive, got {mean} / {std}")
        object.__setattr__(self, "mean", mean)
        object.__setattr__(self, "std", std)

    @property
    def range_mean(self) -> float:
        return self.mean[0]

    @property
    def range_std(self) -> float:
        return self.std[0]

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": list(self.mean), "std": list(self.std)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Normalisation:
        if not isinstance(data, Mapping) or set(data) != {"mean", "std"}:
            keys = sorted(data) if isinstance(data, Mapping) else data
            raise ConfigError(f"normalisation must have exactly the fields mean and std, got {keys!r}")
        try:
            return cls(tuple(data["mean"]), tuple(data["std"]))
        except (TypeError, ValueError) as e:
            raise ConfigError(f"normalisation: means and stds must be lists of numbers ({e})") from None


class NormalisationStatistics:
    """Accumulates per-channel sums over the valid pixels of range images: add(image) ..., then compute().

    Sums are float64, so the result does not depend on how the images are grouped into calls.
    """

    def __init__(self) -> None:
        self.count = 0
        self.sum = np.zeros(NUM_CHANNELS, dtype=np.float64)
        self.sum_squares = np.zeros(NUM_CHANNELS, dtype=np.float64)

    def add(self, image: np.ndarray) -> None:
        """image: (5, H, W) [range, intensity, x, y, z], range -1 on empty pixels."""
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[0] != NUM_CHANNELS:
            raise ValueError(f"expected a ({NUM_CHANNELS}, H, W) range image, got shape {image.shape}")
        values = image[:, image[0] >= 0].astype(np.float64)
        self.count += values.shape[1]
        self.sum += values.sum(axis=1)
        self.sum_squares += np.square(values).sum(axis=1)

    def compute(self) -> Normalisation:
        if self.count < 2:
            raise ValueError(f"normalisation statistics need at least 2 valid pixels, got {self.count}")
        mean = self.sum / self.count
        variance = np.maximum(self.sum_squares / self.count - mean**2, 0.0)
        # A constant channel (e.g. intensity of a dataset without it) keeps unit scale instead of dividing by 0.
        std = np.where(variance > 0, np.sqrt(variance), 1.0)
        return Normalisation(tuple(mean.tolist()), tuple(std.tolist()))


def normalisation_from_images(images: Sequence[np.ndarray]) -> Normalisation:
    """Normalisation of a set of (5, H, W) range images (valid pixels pooled over all of them)."""
    stats = NormalisationStatistics()
    for image in images:
        stats.add(image)
    return stats.compute()

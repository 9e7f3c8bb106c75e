"""Input normalisation statistics from the training data: mean and std per channel over valid pixels.

Computed on the native range images (the projection's own size, before any resize), over the pixels a
point was written to, from a seeded sample of the split's triplets, with the model's own accumulator
(lptpipe.model.normalisation.NormalisationStatistics). Never copied from KITTI: nuScenes' 32-beam
clouds have other ranges and intensities.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from lptpipe.errors import ConfigError


def statistics_sample(num_items: int, count: int, seed: int) -> list[int]:
    """The item indices whose images the statistics are computed from: `count` of them (all if fewer),
    drawn without replacement by a seeded generator, in ascending order."""
    if count < 1:
        raise ConfigError(f"training.normalisation_samples must be at least 1, got {count}")
    if num_items <= count:
        return list(range(num_items))
    rng = np.random.default_rng([seed, 0x5747])
    return sorted(int(i) for i in rng.choice(num_items, size=count, replace=False))


def normalisation_of(images: Iterable[np.ndarray]):
    """(Normalisation, {"triplets": n, "pixels": valid pixels}) pooled over the valid pixels of the images."""
    from lptpipe.model.normalisation import NormalisationStatistics

    stats = NormalisationStatistics()
    count = 0
    for image in images:
        stats.add(image)
        count += 1
    try:
        normalisation = stats.compute()
    except ValueError as e:
        raise ConfigError(f"normalisation statistics over {count} range images: {e}") from None
    return normalisation, {"triplets": count, "pixels": stats.count}

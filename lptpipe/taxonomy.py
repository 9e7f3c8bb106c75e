"""The Panoptic nuScenes class taxonomy: 32 general classes, 16 challenge classes (0 ignored)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from lptpipe.config_files import load_config_file
from lptpipe.errors import ConfigError

# The panoptic label encoding shared by ground truth and submissions: class * 1000 + instance.
LABEL_DIVISOR = 1000
MAX_INSTANCE_ID = 999
NUM_CHALLENGE_CLASSES = 17  # 0 (ignore) and 1..16
IGNORE_CLASS = 0
THING_CLASSES = tuple(range(1, 11))
STUFF_CLASSES = tuple(range(11, 17))


@dataclass(frozen=True)
class Taxonomy:
    general_names: tuple[str, ...]  # by general index 0..31
    challenge_names: tuple[str, ...]  # by challenge id 0..16
    general_to_challenge: np.ndarray  # (32,) uint8
    stuff_start_general_index: int
    min_stuff_challenge_id: int

    def general_index(self, name: str) -> int:
        return self.general_names.index(name)

    def challenge_id(self, name: str) -> int:
        return self.challenge_names.index(name)

    def is_thing(self, challenge_id: int) -> bool:
        return 1 <= challenge_id < self.min_stuff_challenge_id

    def to_challenge(self, general_label: np.ndarray) -> np.ndarray:
        """Panoptic ground-truth labels (general * 1000 + inst) -> challenge semantic ids (uint8)."""
        return self.general_to_challenge[np.asarray(general_label) // LABEL_DIVISOR]

    def general_label_to_challenge_label(self, general_label: np.ndarray) -> np.ndarray:
        """Ground-truth labels re-encoded with challenge classes (challenge * 1000 + inst), as uint16.

        Ignored classes get label 0, stuff keeps instance 0, as a submission would encode them.
        """
        general_label = np.asarray(general_label).astype(np.int64)
        sem = self.general_to_challenge[general_label // LABEL_DIVISOR].astype(np.int64)
        inst = general_label % LABEL_DIVISOR
        inst = np.where((sem == 0) | (sem >= self.min_stuff_challenge_id), 0, inst)
        return (sem * LABEL_DIVISOR + inst).astype(np.uint16)


@lru_cache(maxsize=1)
def load_taxonomy() -> Taxonomy:
    data = load_config_file("taxonomy.toml")
    general = sorted(data["general"], key=lambda g: g["index"])
    if [g["index"] for g in general] != list(range(32)):
        raise ConfigError("taxonomy.toml: general indices must be exactly 0..31")
    challenge = tuple(data["challenge"])
    if len(challenge) != NUM_CHALLENGE_CLASSES:
        raise ConfigError(f"taxonomy.toml: expected {NUM_CHALLENGE_CLASSES} challenge classes, got {len(challenge)}")
    mapping = np.array([g["challenge"] for g in general], dtype=np.uint8)
    if mapping.max() >= NUM_CHALLENGE_CLASSES:
        raise ConfigError("taxonomy.toml: a general class maps to a challenge id over 16")
    return Taxonomy(
        general_names=tuple(g["name"] for g in general),
        challenge_names=challenge,
        general_to_challenge=mapping,
        stuff_start_general_index=int(data["stuff_start_general_index"]),
        min_stuff_challenge_id=int(data["min_stuff_challenge_id"]),
    )

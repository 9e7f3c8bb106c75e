"""The interface between the infer stage and whatever labels range images (the oracle or the network)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from lptpipe.panoptic_image import PanopticImage


@dataclass(frozen=True)
class TripletInput:
    """One triplet as a backend sees it."""

    scene: str
    triplet: int  # keyframe index of the current scan
    image: np.ndarray  # (5, H, W) float32 [range, intensity, x, y, z], range -1 on empty pixels
    pixel_point: np.ndarray  # (H, W) int32 accumulated point kept at each pixel, -1 where empty
    # (P,) uint32 class << 16 | instance of the accumulated points in the dataset's label space (oracle only;
    # lptpipe.label_space.ground_truth_labels)
    ground_truth: np.ndarray | None


class InferenceBackend(Protocol):
    """Labels a batch of triplets. Deterministic: the same inputs give the same panoptic images."""

    name: str

    def infer(self, batch: Sequence[TripletInput]) -> list[PanopticImage]: ...

    def needs_ground_truth(self) -> bool: ...

    def raw_inputs(self) -> list[Path]:
        """Files whose content decides the output (the checkpoint): they enter the stage fingerprint."""
        ...

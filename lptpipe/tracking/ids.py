"""Scene-wide track ids, per class, in the range the submission format can encode (1..999).

A class's ids are handed out in order 1, 2, 3, ... . Once a class has used all of them, the id of
that class's track that has gone unseen for longest is given again (ties: the smaller id), and the
reuse is returned as an `IdReused` event so that the run can say so. An id in use in the current
triplet is never given again in that triplet.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lptpipe.errors import LptpipeError
from lptpipe.taxonomy import MAX_INSTANCE_ID, NUM_CHALLENGE_CLASSES


class StitchError(LptpipeError):
    """The triplet labels given to the stitcher break its contract, or a class cannot be encoded."""


@dataclass(frozen=True)
class IdReused:
    """A class ran out of ids, so a new track took the id of the track unseen for longest."""

    scan_index: int        # the keyframe (current scan) of the triplet where the id was given again
    semantic_class: int    # challenge class
    track_id: int          # the id given again
    unseen_since: int      # current scan index of the last triplet in which the old track had points

    @property
    def message(self) -> str:
        return (
            f"keyframe {self.scan_index}: class {self.semantic_class} has used all {MAX_INSTANCE_ID} track ids; "
            f"id {self.track_id} given again (its previous track was last seen at keyframe {self.unseen_since})"
        )


class TrackIdAllocator:
    """Hands out track ids per class and remembers when each (class, id) was last seen.

    State is two fixed-size tables (classes x ids), whatever the scene's length.
    """

    def __init__(self, num_classes: int = NUM_CHALLENGE_CLASSES, max_id: int = MAX_INSTANCE_ID) -> None:
        if max_id < 1:
            raise ValueError(f"max_id must be at least 1, got {max_id}")
        self.num_classes = num_classes
        self.max_id = max_id
        self._next_fresh = np.ones(num_classes, dtype=np.int64)
        # last_seen[c, i]: the step at which (c, i) last had points; -1 never. Column 0 (no id) is unused.
        self._last_seen = np.full((num_classes, max_id + 1), -1, dtype=np.int64)

    @property
    def nbytes(self) -> int:
        return int(self._next_fresh.nbytes + self._last_seen.nbytes)

    def ids_used(self, semantic_class: int) -> int:
        """How many distinct ids of the class have been given so far (at most max_id)."""
        return int(self._next_fresh[semantic_class] - 1)

    def new_busy_mask(self) -> np.ndarray:
        """A (classes, max_id + 1) bool table of the ids in use in one triplet, all free."""
        return np.zeros((self.num_classes, self.max_id + 1), dtype=bool)

    def allocate(self, semantic_class: int, busy: np.ndarray, step: int) -> tuple[int, IdReused | None]:
        """A free id of the class for a new track; `busy` is that class's row of the in-use mask.

        The caller marks the id busy. Returns the id and, when an old id is given again, the event.
        """
        fresh = int(self._next_fresh[semantic_class])
        if fresh <= self.max_id:
            self._next_fresh[semantic_class] = fresh + 1
            return fresh, None
        # Exhausted: the longest-unseen id that is not in use in this triplet; argmin takes the smallest id on ties.
        last_seen = self._last_seen[semantic_class, 1:].copy()
        free = ~busy[1:]
        if not free.any():
            raise StitchError(
                f"keyframe {step}: one triplet holds more than {self.max_id} instances of class {semantic_class}; "
                f"the submission format cannot encode them"
            )
        last_seen[~free] = np.iinfo(np.int64).max
        track_id = int(np.argmin(last_seen)) + 1
        return track_id, IdReused(step, semantic_class, track_id, int(last_seen[track_id - 1]))

    def mark_seen(self, semantic_classes: np.ndarray, track_ids: np.ndarray, step: int) -> None:
        self._last_seen[np.asarray(semantic_classes, dtype=np.int64), np.asarray(track_ids, dtype=np.int64)] = step

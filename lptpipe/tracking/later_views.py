"""Later-view vote: a scan's final labels from all the triplets that hold it, not only its own.

Scan k is labelled three times: by triplet k, where it is the current scan, and by triplets k+1 and k+2,
which hold it as an older member. The method writes triplet k's labelling only. An offline run has the
later ones too, and after stitching they carry scene-wide track ids, so the three labellings of a point
can be compared:

- where triplets k+1 and k+2 give a point the same track and triplet k did not call it stuff, it takes
  that track (two views against one: a class the network confused once, an id it broke once);
- where triplet k left a point void, it takes the first later track on it (an object missed once).

Stuff that triplet k labelled is never changed: the semantic head learns stuff well, and a later
triplet's masks bleed onto the ground and walls behind an object more often than they find one.

    vote = LaterViewVote(num_later=2)
    for members in triplets:
        stitched = stitcher.push(members)
        for scan_index, label in vote.push(stitched.scan_index, stitched.members):
            write(scan_index, label)
    for scan_index, label in vote.finish():
        write(scan_index, label)

Scans come out in order, each num_later triplets after its own; the last ones of a scene, which fewer
triplets hold, come out of finish() with the views they have. Memory is bounded by num_later + 1 scans'
labellings. Not in the paper's method (measured: experiments/LOG.md, "Later-view vote").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from lptpipe.errors import ConfigError
from lptpipe.label_space import LabelSpace, nuscenes_label_space
from lptpipe.taxonomy import LABEL_DIVISOR
from lptpipe.tracking.stitch import has_track


def vote_labels(own: np.ndarray, later: Sequence[np.ndarray], last_thing: int) -> np.ndarray:
    """A scan's final labelling from its own triplet's and the later triplets' (nearest first), all (n,);
    last_thing: the label space's (things are the classes 1..last_thing)."""
    for view in later:
        if view.shape != own.shape:
            raise ValueError(f"a later view holds {view.shape[0]} points where the scan has {own.shape[0]}")
    out = np.asarray(own).copy()
    not_stuff = out.astype(np.int64) // LABEL_DIVISOR <= last_thing
    if len(later) >= 2:
        agree = (later[0] == later[1]) & has_track(later[0], last_thing) & not_stuff
        out[agree] = later[0][agree]
    for view in later:
        void = out.astype(np.int64) // LABEL_DIVISOR == 0
        take = void & has_track(view, last_thing)
        out[take] = view[take]
    return out


class LaterViewVote:
    """Streaming reducer after the stitcher: holds each scan until num_later later triplets labelled it.

    num_later: 0 passes every scan through unchanged; the triplet size minus one uses every triplet that
    holds a scan (2 for triplets).
    """

    def __init__(self, num_later: int, label_space: LabelSpace | None = None) -> None:
        if isinstance(num_later, bool) or not isinstance(num_later, int) or num_later < 0:
            raise ConfigError(f"the later views of a scan must be an integer >= 0, got {num_later!r}")
        self.num_later = num_later
        self.last_thing = (label_space if label_space is not None else nuscenes_label_space()).last_thing
        self._own: dict[int, np.ndarray] = {}           # scan index -> its own triplet's labelling
        self._later: dict[int, list[np.ndarray]] = {}   # scan index -> later triplets' labellings, nearest first

    def push(self, current: int, members: Sequence[tuple[int, np.ndarray]]) -> list[tuple[int, np.ndarray]]:
        """One stitched triplet: `current` is its scan index, `members` (scan index, global label) of every
        member scan, oldest first, the current one last. Returns, in order, the scans num_later triplets old."""
        for scan, label in members:
            if scan == current:
                if scan in self._own:
                    raise ValueError(f"scan {scan} pushed twice as a current scan")
                self._own[scan] = np.asarray(label).copy()
                self._later[scan] = []
            elif scan in self._own and len(self._later[scan]) < self.num_later:
                self._later[scan].append(np.asarray(label).copy())
        ready = sorted(s for s in self._own if s <= current - self.num_later)
        return [(s, self._emit(s)) for s in ready]

    def finish(self) -> list[tuple[int, np.ndarray]]:
        """The scans still waiting at the end of the scene, in order, with the views they have."""
        return [(s, self._emit(s)) for s in sorted(self._own)]

    def _emit(self, scan: int) -> np.ndarray:
        return vote_labels(self._own.pop(scan), self._later.pop(scan), self.last_thing)

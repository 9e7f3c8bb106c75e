"""The sequence-level track-ID propagator: local triplet ids -> scene-wide track ids.

The network labels every triplet of scans (t-2, t-1, t) on its own, with "local" instance ids that
mean nothing outside that triplet. Consecutive triplets share scans (triplet k holds k-2 and k-1,
which triplet k-1 also labelled), and it is through those shared points that identity travels:

    stitcher = TrackStitcher(StitchParams.from_mapping(stage_params["stitch"]))
    for members in triplets_of_the_scene:          # [(scan index, semantic, local instance), ...]
        out = stitcher.push(members)                # labels of the current scan, scene-wide ids
        write(out.scan_index, out.panoptic); report(out.events)

For each thing instance of the new triplet, the points it shares with the previous triplet vote for a
global track (see lptpipe/tracking/matching.py for the rule and the tie-breaks); an instance that
matches nothing starts a new track with a new id (lptpipe/tracking/ids.py: per class, 1..999, the
longest-unseen id is given again once a class runs out). The labels of scan k come from triplet k,
where it is the current scan.

With bridge_missed_triplet, a track that no instance of triplet k continues is kept on the points of
scan k-1 that triplet k gave no track, in the stored copy only: triplet k+1 still holds scan k-1, so a
track whose object the network missed in one whole triplet can continue (its id is not given to a new
track meanwhile). Two missed triplets in a row share no scan with both sides and end the track.

Thing points are those of classes 1..10 with a local id > 0. A thing point without a local id keeps
its class with id 0; a local id on a stuff or void point is dropped. The stitcher keeps only the
global labelling of the scans the next triplet will share with this one, so memory is bounded by one
overlap whatever the scene's length. Use one stitcher per scene: ids are per scene.
The result depends only on which points each triplet groups together, not on the local numbers.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from lptpipe.errors import ConfigError
from lptpipe.label_space import LabelSpace, nuscenes_label_space
from lptpipe.taxonomy import LABEL_DIVISOR, MAX_INSTANCE_ID
from lptpipe.tracking.ids import IdReused, StitchError, TrackIdAllocator
from lptpipe.tracking.matching import count_overlaps, match_one_to_one

# Things are the classes 1..last_thing in every label space (lptpipe/label_space.py).
_FIRST_THING = 1


@dataclass(frozen=True)
class StitchParams:
    """The [stitch] parameters of manifests/stages.toml."""

    iou_threshold: float = 0.3
    min_overlap_points: int = 1
    bridge_missed_triplet: bool = False
    later_view_vote: bool = False   # lptpipe/tracking/later_views.py; applied by the stitch stage

    def __post_init__(self) -> None:
        if not isinstance(self.later_view_vote, bool):
            raise ConfigError(f"stitch.later_view_vote must be true or false, got {self.later_view_vote!r}")
        if not isinstance(self.bridge_missed_triplet, bool):
            raise ConfigError(f"stitch.bridge_missed_triplet must be true or false, got {self.bridge_missed_triplet!r}")
        if isinstance(self.iou_threshold, bool) or not isinstance(self.iou_threshold, int | float):
            raise ConfigError(f"stitch.iou_threshold must be a number, got {self.iou_threshold!r}")
        if not 0.0 <= float(self.iou_threshold) < 1.0:
            raise ConfigError(f"stitch.iou_threshold must lie in [0, 1), got {self.iou_threshold}")
        if isinstance(self.min_overlap_points, bool) or not isinstance(self.min_overlap_points, int):
            raise ConfigError(f"stitch.min_overlap_points must be an integer, got {self.min_overlap_points!r}")
        if self.min_overlap_points < 1:
            raise ConfigError(f"stitch.min_overlap_points must be at least 1, got {self.min_overlap_points}")

    @classmethod
    def from_mapping(cls, values: Mapping[str, Any]) -> StitchParams:
        """From a stage's parameter table; unknown keys are an error, missing ones take the defaults."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"stitch: unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**dict(values))


@dataclass(frozen=True)
class StitchedScan:
    """The current scan of one triplet, with scene-wide track ids."""

    scan_index: int
    semantic: np.ndarray     # (n,) uint8 challenge class
    instance: np.ndarray     # (n,) uint16 global track id, 0 for stuff, void and thing points without one
    panoptic: np.ndarray     # (n,) uint16 class * 1000 + id, as the submission encodes it
    matched: int             # instances of the triplet that continued a track
    new_tracks: int          # instances that started one
    events: tuple[IdReused, ...]
    # Every member scan, oldest first, as this triplet labels it with scene-wide ids (scan index, (n,) uint16
    # panoptic), the current scan last: what lptpipe/tracking/later_views.py votes with.
    members: tuple[tuple[int, np.ndarray], ...] = ()


@dataclass(frozen=True)
class StitchSummary:
    triplets: int                    # triplets pushed so far
    stored_scans: tuple[int, ...]    # scan indices whose global labelling is kept for the next triplet
    stored_points: int
    state_nbytes: int                # stored labels + the id tables
    ids_reused: int                  # IdReused events so far
    ids_used: dict[int, int]         # class -> distinct ids given so far (classes with any)


class TrackStitcher:
    """Streaming reducer over the triplets of one scene, oldest first.

    num_scans: the triplet size (accumulate.num_scans); the newest num_scans - 1 member scans of each
    triplet are kept, as the next triplet shares them. label_space: the dataset's classes (default nuScenes').
    """

    def __init__(
        self,
        params: StitchParams | None = None,
        *,
        num_scans: int = 3,
        max_id: int = MAX_INSTANCE_ID,
        label_space: LabelSpace | None = None,
    ) -> None:
        if num_scans < 1:
            raise ConfigError(f"num_scans must be at least 1, got {num_scans}")
        self.params = params if params is not None else StitchParams()
        self.num_scans = num_scans
        self.label_space = label_space if label_space is not None else nuscenes_label_space()
        self._ids = TrackIdAllocator(self.label_space.num_classes, max_id)
        self._stored: dict[int, np.ndarray] = {}   # scan index -> (n,) uint16 global panoptic label
        self._last_scan = -1
        self._triplets = 0
        self._ids_reused = 0

    # ------------------------------------------------------------------------------------------

    def push(self, members: Sequence[tuple[int, np.ndarray, np.ndarray]]) -> StitchedScan:
        """Stitch one triplet: members oldest first as (scan index, semantic (n,), local instance (n,))."""
        scan_indices, semantics, instances = self._check_members(members)
        current = scan_indices[-1]
        sizes = [s.shape[0] for s in semantics]
        starts = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
        semantic = np.concatenate(semantics).astype(np.int64)
        instance = np.concatenate(instances).astype(np.int64)

        local, local_class = _index_local_instances(semantic, instance, current, self.label_space.last_thing)
        num_local = local_class.shape[0]

        # Votes from the points this triplet shares with the previous one.
        shared_local, shared_global = [], []
        previous_tracks: dict[int, np.ndarray] = {}  # per shared scan, its thing track labels
        for m, scan in enumerate(scan_indices):
            previous = self._stored.get(scan)
            if previous is None:
                continue
            if previous.shape[0] != sizes[m]:
                raise StitchError(
                    f"keyframe {current}: scan {scan} has {sizes[m]} points here but {previous.shape[0]} "
                    f"in the previous triplet; shared scans must hold the same points in the same order"
                )
            previous_tracks[scan] = _thing_track_labels(previous, self.label_space.last_thing)
            shared_local.append(local[starts[m]:starts[m + 1]])
            shared_global.append(previous_tracks[scan])
        if shared_local:
            overlaps = count_overlaps(np.concatenate(shared_local), np.concatenate(shared_global), num_local)
            matched = match_one_to_one(
                overlaps, local_class, num_local,
                iou_threshold=float(self.params.iou_threshold),
                min_overlap_points=self.params.min_overlap_points,
            )
        else:
            matched = np.zeros(num_local, dtype=np.int64)

        lost = _lost_tracks(matched, previous_tracks) if self.params.bridge_missed_triplet else {}
        track_id = matched % LABEL_DIVISOR
        busy = self._ids.new_busy_mask()
        busy[local_class[matched > 0], track_id[matched > 0]] = True
        for lost_labels in lost.values():
            # A lost track may still continue in the next triplet: its id is not given to a new one here.
            busy[lost_labels // LABEL_DIVISOR, lost_labels % LABEL_DIVISOR] = True
        events: list[IdReused] = []
        # Local indices follow first appearance in the triplet, so new ids do too.
        for a in np.flatnonzero(matched == 0).tolist():
            cls = int(local_class[a])
            new_id, event = self._ids.allocate(cls, busy[cls], current)
            busy[cls, new_id] = True
            track_id[a] = new_id
            if event is not None:
                events.append(event)
        self._ids.mark_seen(local_class, track_id, current)
        self._ids_reused += len(events)

        label = semantic * LABEL_DIVISOR
        is_instance = local >= 0
        label[is_instance] += track_id[local[is_instance]]
        label = label.astype(np.uint16)

        keep_from = max(0, len(scan_indices) - (self.num_scans - 1))
        stored = {scan_indices[m]: label[starts[m]:starts[m + 1]].copy() for m in range(keep_from, len(scan_indices))}
        for scan, lost_labels in lost.items():
            if scan in stored:
                _carry_lost_tracks(stored[scan], self._stored[scan], previous_tracks[scan], lost_labels,
                                   self.label_space.last_thing)
        self._stored = stored
        self._last_scan = current
        self._triplets += 1

        out = label[starts[-2]:starts[-1]]
        return StitchedScan(
            scan_index=current,
            semantic=semantics[-1].astype(np.uint8),
            instance=(out % LABEL_DIVISOR).astype(np.uint16),
            panoptic=out.copy(),
            matched=int(np.count_nonzero(matched)),
            new_tracks=int(num_local - np.count_nonzero(matched)),
            events=tuple(events),
            members=tuple((scan_indices[m], label[starts[m]:starts[m + 1]]) for m in range(len(scan_indices))),
        )

    # ------------------------------------------------------------------------------------------

    @property
    def state_nbytes(self) -> int:
        return int(sum(a.nbytes for a in self._stored.values()) + self._ids.nbytes)

    def summary(self) -> StitchSummary:
        used = {c: self._ids.ids_used(c) for c in self.label_space.thing_classes if self._ids.ids_used(c) > 0}
        return StitchSummary(
            triplets=self._triplets,
            stored_scans=tuple(sorted(self._stored)),
            stored_points=int(sum(a.shape[0] for a in self._stored.values())),
            state_nbytes=self.state_nbytes,
            ids_reused=self._ids_reused,
            ids_used=used,
        )

    def _check_members(
        self, members: Sequence[tuple[int, np.ndarray, np.ndarray]]
    ) -> tuple[list[int], list[np.ndarray], list[np.ndarray]]:
        if len(members) == 0:
            raise StitchError(f"triplet after keyframe {self._last_scan}: no member scans")
        scan_indices: list[int] = []
        semantics: list[np.ndarray] = []
        instances: list[np.ndarray] = []
        for scan, sem, inst in members:
            scan = int(scan)
            sem = np.asarray(sem)
            inst = np.asarray(inst)
            if sem.ndim != 1 or inst.shape != sem.shape:
                raise StitchError(
                    f"scan {scan}: semantic {sem.shape} and instance {inst.shape} must be 1-D of one length"
                )
            if not (np.issubdtype(sem.dtype, np.integer) and np.issubdtype(inst.dtype, np.integer)):
                raise StitchError(f"scan {scan}: labels must be integers, got {sem.dtype} and {inst.dtype}")
            if sem.size and (int(sem.min()) < 0 or int(sem.max()) >= self.label_space.num_classes):
                raise StitchError(
                    f"scan {scan}: semantic classes must lie in 0..{self.label_space.num_classes - 1}, "
                    f"got {int(sem.min())}..{int(sem.max())}"
                )
            if inst.size and int(inst.min()) < 0:
                raise StitchError(f"scan {scan}: negative local instance id {int(inst.min())}")
            if scan_indices and scan <= scan_indices[-1]:
                raise StitchError(f"scan {scan} follows scan {scan_indices[-1]}: members must be oldest first")
            scan_indices.append(scan)
            semantics.append(sem)
            instances.append(inst)
        if scan_indices[-1] <= self._last_scan:
            raise StitchError(
                f"triplet of keyframe {scan_indices[-1]} after that of keyframe {self._last_scan}: "
                f"triplets must come in scene order"
            )
        return scan_indices, semantics, instances


def _index_local_instances(semantic: np.ndarray, instance: np.ndarray, current: int,
                           last_thing: int) -> tuple[np.ndarray, np.ndarray]:
    """Local thing instances renumbered 0..M-1 by first appearance: (per point index or -1, (M,) class)."""
    is_thing = (semantic >= _FIRST_THING) & (semantic <= last_thing) & (instance > 0)
    where = np.flatnonzero(is_thing)
    ids, first, inverse = np.unique(instance[where], return_index=True, return_inverse=True)
    rank = np.empty(ids.shape[0], dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(ids.shape[0], dtype=np.int64)
    local = np.full(semantic.shape[0], -1, dtype=np.int64)
    local[where] = rank[inverse]
    local_class = np.empty(ids.shape[0], dtype=np.int64)
    local_class[rank] = semantic[where[first]]
    disagree = semantic[where] != local_class[local[where]]
    if disagree.any():
        p = where[np.flatnonzero(disagree)[0]]
        raise StitchError(
            f"keyframe {current}: local instance {int(instance[p])} has points of class "
            f"{int(local_class[local[p]])} and of class {int(semantic[p])}; one local id must have one class"
        )
    return local, local_class


def _lost_tracks(matched: np.ndarray, previous_tracks: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
    """Per stored scan that this triplet holds (its thing track labels): the global labels of the tracks on it
    that no instance of this triplet continued (ascending int64)."""
    continued = matched[matched > 0]
    lost: dict[int, np.ndarray] = {}
    for scan, track_labels in previous_tracks.items():
        tracks = np.unique(track_labels)
        lost[scan] = tracks[(tracks > 0) & ~np.isin(tracks, continued)]
    return lost


def _carry_lost_tracks(stored: np.ndarray, previous: np.ndarray, previous_tracks: np.ndarray,
                       lost_labels: np.ndarray, last_thing: int) -> None:
    """Puts the lost tracks' labels of `previous` (whose thing track labels are `previous_tracks`) back into
    `stored` (the same scan's labelling by the newer triplet) where the newer triplet gave the point no track,
    so that the next triplet, which still holds this scan, can continue them. Only the stored copy changes:
    the scan's output was written before."""
    carry = np.isin(previous_tracks, lost_labels) & (_thing_track_labels(stored, last_thing) == 0)
    stored[carry] = previous[carry]


def has_track(label: np.ndarray, last_thing: int) -> np.ndarray:
    """Per point of a global panoptic labelling (class * 1000 + id): does it belong to a thing track? (Not
    stuff, void or a thing class without id.) last_thing: the label space's (things are 1..last_thing)."""
    label = label.astype(np.int64)
    cls = label // LABEL_DIVISOR
    return (cls >= _FIRST_THING) & (cls <= last_thing) & (label % LABEL_DIVISOR > 0)


def _thing_track_labels(label: np.ndarray, last_thing: int) -> np.ndarray:
    """Global labels as int64, 0 where a point belongs to no thing track."""
    return np.where(has_track(label, last_thing), label.astype(np.int64), 0)

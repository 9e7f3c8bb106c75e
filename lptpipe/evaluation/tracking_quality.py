"""TQ and PAT (Panoptic nuScenes, Fong et al.), as the devkit's get_pat computes them.

A ground-truth track is a thing instance of one scene, over the keyframes where it has more than
min_points points (L of them, in frame order). In each of those frames it is matched to the
class-agnostic predicted label (any predicted class, stuff included) with IoU > 0.5, or to nothing;
a match with the void label 0 counts as nothing. Then, per track:

- AQ = (1 / L) * sum over matched labels p of TPA_p^2 / (L + FPA_p), TPA_p = frames matched to p,
  FPA_p = F_p - TPA_p, F_p = frames of the scene where p has > min_points points (0 if none,
  then FPA_p = 0; FPA_p can be negative when p was matched while small, as in the devkit).
- IS = 1 if L = 1, else 1 - n_sw / (L - 1), where a switch is a frame whose match differs from the
  previous frame's, or whose previous frame had no match (losing and regaining a match is 2).
- TQ = mean over all tracks of sqrt(AQ * IS); PAT = 2 PQ TQ / (PQ + TQ).

TQ is a mean over tracks, not over classes, so the frequent classes weigh most. `breakdown` splits it
(the track-weighted mean of the classes' TQ is TQ) and says, per class, which of its two causes costs
more: frames where no prediction matched (detection) or matches that carry different labels or
labels found elsewhere (association). Its `tq_perfect_association` keeps every match and counts a
track's matched frames as one label of its own: AQ = (M / L)^2 for M matched frames, and a switch
only where a match is lost or regained. With the same matches no tracker does better, but for one
quirk of the devkit: a label also matched in frames where it has at most min_points points gets a
negative FPA, which raises its AQ above (TPA / L)^2.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from lptpipe.evaluation.frame import MATCH_IOU, MIN_STUFF_CLASS, FrameSegments

VOID = 0
_KEY = 1 << 15  # labels are below 2**15


@dataclass(frozen=True)
class ClassTrackingQuality:
    """TQ of one thing class's tracks, and how much of it detection and association cost."""

    tracks: int                     # ground-truth tracks (instances with a frame of > min_points points)
    frames: int                     # (track, keyframe) pairs where the track has > min_points points
    matched: int                    # of those, frames matched (IoU > 0.5) to a prediction
    tq: float                       # mean of sqrt(AQ * IS) over the class's tracks
    tq_perfect_association: float   # the same with the matches kept and perfectly associated

    @property
    def recall(self) -> float:
        """The share of track frames matched: what detection leaves to the tracker."""
        return self.matched / self.frames if self.frames else float("nan")


@dataclass(frozen=True)
class _Tracks:
    """One row per ground-truth track."""

    cls: np.ndarray        # challenge class
    length: np.ndarray     # L, frames with > min_points points
    matched: np.ndarray    # M, of those matched
    score: np.ndarray      # sqrt(AQ * IS)
    score_perfect_association: np.ndarray
    devkit_order: np.ndarray  # the order in which the devkit adds the tracks' scores


def _summary(tracks: _Tracks, of: np.ndarray) -> ClassTrackingQuality:
    """The tracks selected by the bool mask `of`, summed and averaged."""
    return ClassTrackingQuality(
        tracks=int(of.sum()), frames=int(tracks.length[of].sum()), matched=int(tracks.matched[of].sum()),
        tq=float(np.mean(tracks.score[of])),
        tq_perfect_association=float(np.mean(tracks.score_perfect_association[of])),
    )


def _identity(track: np.ndarray, length: np.ndarray, switch: np.ndarray) -> np.ndarray:
    """IS per track from the switch flags of consecutive frame pairs (switch[i]: frames i and i + 1)."""
    same_track = track[1:] == track[:-1]
    switches = np.bincount(track[1:][same_track & switch], minlength=length.shape[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(length > 1, 1.0 - switches / (length - 1.0), 1.0)


class TrackingQuality:
    def __init__(self, min_points: int) -> None:
        self.min_points = min_points
        self._scene_index: dict[str, int] = {}
        self._track_key: list[np.ndarray] = []     # scene * 2**15 + gt label, one per (track, frame)
        self._track_class: list[np.ndarray] = []   # its challenge class
        self._match: list[np.ndarray] = []         # matched pred label, or VOID
        self._pred_key: list[np.ndarray] = []      # scene * 2**15 + pred label, one per frame where it is big
        self._frame: list[np.ndarray] = []         # the position of the frame among those added, per (track, frame)
        self._hit: list[np.ndarray] = []           # per (track, frame): matched with IoU > 0.5, to void too
        self._table: _Tracks | None = None          # the track table of the frames added so far, once built

    def add(self, scene: str, frame: FrameSegments) -> None:
        s = self._scene_index.setdefault(scene, len(self._scene_index))
        big_gt = (frame.gt_class < MIN_STUFF_CLASS) & (frame.gt_area > self.min_points)
        match = np.full(frame.gt_label.shape[0], VOID, dtype=np.int64)
        hit = big_gt[frame.pair_gt] & (frame.pair_iou32 > MATCH_IOU)
        # IoU > 0.5 leaves at most one matching prediction per ground truth.
        match[frame.pair_gt[hit]] = frame.pred_label[frame.pair_pred[hit]]
        any_hit = np.zeros(frame.gt_label.shape[0], dtype=bool)
        any_hit[frame.pair_gt[hit]] = True
        self._track_key.append(s * _KEY + frame.gt_label[big_gt])
        self._track_class.append(frame.gt_class[big_gt])
        self._match.append(match[big_gt])
        self._pred_key.append(s * _KEY + frame.pred_label[frame.pred_area > self.min_points])
        self._frame.append(np.full(int(big_gt.sum()), len(self._frame), dtype=np.int64))
        self._hit.append(any_hit[big_gt])
        self._table = None

    def compute(self) -> float:
        """TQ; NaN when there is no track at all (the devkit raises ZeroDivisionError there)."""
        tracks = self._tracks()
        if tracks is None:
            return float("nan")
        # The devkit adds the scores one by one in its order (np.mean's pairwise sum differs in the last bits).
        return float(np.cumsum(tracks.score[tracks.devkit_order])[-1] / tracks.score.shape[0])

    def breakdown(self) -> tuple[ClassTrackingQuality | None, dict[int, ClassTrackingQuality]]:
        """All tracks together (None without any; its TQ is compute()'s), and challenge thing class -> its
        tracks' TQ, recall and perfect-association TQ (classes with tracks)."""
        tracks = self._tracks()
        if tracks is None:
            return None, {}
        every = np.ones(tracks.cls.shape[0], dtype=bool)
        classes = {int(c): _summary(tracks, tracks.cls == c) for c in np.unique(tracks.cls)}
        # All tracks' TQ to the last bit as compute() gives it (the metrics file's), not np.mean's.
        return dataclasses.replace(_summary(tracks, every), tq=self.compute()), classes

    def _tracks(self) -> _Tracks | None:
        """The track table, built once per set of frames (compute and breakdown both read it)."""
        if self._table is None:
            self._table = self._build_tracks()
        return self._table

    def _build_tracks(self) -> _Tracks | None:
        if not self._track_key:
            return None
        keys = np.concatenate(self._track_key)
        if keys.shape[0] == 0:
            return None
        order = np.argsort(keys, kind="stable")  # by track, frames in order within a track
        keys, match = keys[order], np.concatenate(self._match)[order]
        tracks, first, track, length = np.unique(keys, return_index=True, return_inverse=True, return_counts=True)
        cls = np.concatenate(self._track_class)[order][first]
        first_frame = np.concatenate(self._frame)[order][first]
        hit_first = np.concatenate(self._hit)[order][first]

        matched = match != VOID
        identity = _identity(track, length, (match[1:] != match[:-1]) | ~matched[:-1])
        # One label per track: a switch only where a match is lost (label -> nothing) or after no match.
        identity_perfect = _identity(track, length, ~matched[:-1] | ~matched[1:])
        matched_frames = np.bincount(track[matched], minlength=tracks.shape[0])

        # TPA per (track, matched label), labels ascending within a track.
        pair = track[matched].astype(np.int64) * _KEY + match[matched]
        pair, tpa = np.unique(pair, return_counts=True)
        pair_track, pair_label = pair // _KEY, pair % _KEY
        scene = tracks[pair_track] // _KEY
        pred_keys, frames_big = np.unique(np.concatenate(self._pred_key), return_counts=True)
        wanted = scene * _KEY + pair_label
        if pred_keys.shape[0]:
            i = np.minimum(np.searchsorted(pred_keys, wanted), pred_keys.shape[0] - 1)
            fpa = np.where(pred_keys[i] == wanted, frames_big[i] - tpa, 0)
        else:
            fpa = np.zeros_like(tpa)
        l_pair = length[pair_track]
        aq_terms = tpa.astype(np.float64) ** 2 / (l_pair + fpa).astype(np.float64)
        # pair_track is sorted, so each track's terms are one slice; the devkit adds them with np.sum.
        bounds = np.searchsorted(pair_track, np.arange(tracks.shape[0] + 1))
        aq_sum = numpy_slice_sums(aq_terms, bounds)
        association = aq_sum / length
        association_perfect = (matched_frames / length) ** 2
        # The devkit's order: scene, class, then the order the tracks entered its per-class dict, the frame where
        # each is first large enough and, within a frame, those matched there (ascending label; a match to void
        # counts, as the devkit files it in its matched loop) before the others.
        devkit_order = np.lexsort((tracks % _KEY, ~hit_first, first_frame, cls, tracks // _KEY))
        return _Tracks(cls=cls, length=length, matched=matched_frames,
                       score=np.sqrt(association * identity),
                       score_perfect_association=np.sqrt(association_perfect * identity_perfect),
                       devkit_order=devkit_order)


# numpy's float64 add.reduce: a plain loop below 8 terms; 8 interleaved partial sums up to its block of 128 terms,
# combined pairwise; halves (each a multiple of 8 long) above that.
_UNROLL, _BLOCK = 8, 128


def numpy_slice_sums(values: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """np.sum(values[bounds[i]:bounds[i + 1]]) for every i, to the last bit, without a Python loop over slices
    (a tracker that never associates gives every track a label per frame: tens of thousands of slices)."""
    starts, lengths = bounds[:-1], np.diff(bounds)
    out = np.zeros(lengths.shape[0])
    short = lengths < _UNROLL
    for k in range(_UNROLL - 1):  # 0 + a0 + a1 + ...: the loop numpy runs below 8 terms (0 + a0 is exact)
        take = short & (lengths > k)
        out[take] += values[starts[take] + k]
    blocked = np.flatnonzero((lengths >= _UNROLL) & (lengths <= _BLOCK))
    if blocked.shape[0]:
        first, n = starts[blocked], lengths[blocked]
        partial = values[first[:, None] + np.arange(_UNROLL)]       # r[j] = a[j]
        rounds = n // _UNROLL
        for k in range(1, int(rounds.max())):                      # r[j] += a[8k + j], round after round
            more = rounds > k
            partial[more] += values[first[more, None] + _UNROLL * k + np.arange(_UNROLL)]
        r = partial
        total = ((r[:, 0] + r[:, 1]) + (r[:, 2] + r[:, 3])) + ((r[:, 4] + r[:, 5]) + (r[:, 6] + r[:, 7]))
        done = rounds * _UNROLL
        for k in range(_UNROLL - 1):                               # the remainder, one by one
            take = n > done + k
            total[take] += values[first[take] + done[take] + k]
        out[blocked] = total
    for i in np.flatnonzero(lengths > _BLOCK):  # more than 128 matched labels for one track: rare
        out[i] = np.sum(values[bounds[i]:bounds[i + 1]])
    return out


def pat(pq: float, tq: float) -> float:
    """The harmonic mean of PQ and TQ; NaN when both are 0, like the devkit."""
    total = pq + tq
    return 2 * pq * tq / total if total != 0 else float("nan")

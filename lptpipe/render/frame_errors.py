"""The errors of one frame against the ground truth, point by point, and their counts.

- wrong class: a point whose predicted class is not its ground-truth class (ground-truth void is not scored);
- identity switch: a match (lptpipe.render.matching) whose ground-truth instance was matched last to another
  track, or whose track was matched last to another instance: a track that jumps to another object, or an object
  whose track id changes. Counted once per such match, at the frame where it happens, for instances of
  MIN_POINTS points or more (lptpipe.render.matching), as the evaluator scores them;
- missed: a ground-truth instance that no predicted track matches;
- false positive: a predicted track that matches no ground-truth instance.

A point shows its gravest error only, in this order: identity switch, missed, false positive, wrong class.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lptpipe.render.labels import label_classes
from lptpipe.render.matching import InstanceMatches

# Point kinds of FrameErrors.kind, graver ones higher.
CORRECT, NOT_SCORED, WRONG_CLASS, FALSE_POSITIVE, MISSED, ID_SWITCH = range(6)
KIND_NAMES = ("correct", "ground truth void", "wrong class", "false positive", "missed", "identity switch")


@dataclass(frozen=True)
class FrameErrors:
    """Per point, the gravest error it shows (one of the kinds above), and the frame's counts."""

    kind: np.ndarray  # (N,) uint8
    switches: int
    missed: int
    false_positives: int
    wrong_class_points: int
    scored_points: int
    switched_tracks: tuple[int, ...] = ()  # predicted labels of the switched matches

    def summary(self) -> str:
        share = 100.0 * self.wrong_class_points / max(self.scored_points, 1)
        return (f"{self.switches} ID switch{'es' if self.switches != 1 else ''} · {self.missed} missed · "
                f"{self.false_positives} false positive{'s' if self.false_positives != 1 else ''} · "
                f"{share:.1f}% points of a wrong class")


@dataclass
class MatchHistory:
    """Each instance's and each track's last partner in the frames seen so far, for identity switches."""

    partner_of_gt: dict[int, int] = field(default_factory=dict)
    partner_of_pred: dict[int, int] = field(default_factory=dict)

    def step(self, matches: InstanceMatches) -> np.ndarray:
        """(M,) bool: which of this frame's matches are identity switches; then remembers them. Matches of an
        instance too small to be scored (InstanceMatches.counted) are neither."""
        switched = np.zeros(len(matches.matched_gt), dtype=bool)
        pairs = zip(matches.matched_pred.tolist(), matches.matched_gt.tolist(), matches.counted.tolist(), strict=True)
        for i, (p, g, counted) in enumerate(pairs):
            if not counted:
                continue
            switched[i] = self.partner_of_gt.get(g, p) != p or self.partner_of_pred.get(p, g) != g
            self.partner_of_gt[g] = p
            self.partner_of_pred[p] = g
        return switched


def frame_errors(pred: np.ndarray, gt: np.ndarray, matches: InstanceMatches, switched: np.ndarray) -> FrameErrors:
    """The errors of one frame: pred, gt (N,) challenge labels, their matches and MatchHistory.step's answer."""
    pred = np.asarray(pred).astype(np.int64)
    gt = np.asarray(gt).astype(np.int64)
    gt_class = label_classes(gt)
    scored = gt_class != 0
    wrong = scored & (label_classes(pred) != gt_class)
    kind = np.where(scored, CORRECT, NOT_SCORED).astype(np.uint8)
    kind[wrong] = WRONG_CLASS
    false_positives = matches.false_positives
    missed = matches.missed
    switched_tracks = matches.matched_pred[switched]
    kind[scored & np.isin(pred, false_positives)] = FALSE_POSITIVE
    kind[np.isin(gt, missed)] = MISSED
    kind[scored & np.isin(pred, switched_tracks)] = ID_SWITCH
    return FrameErrors(
        kind=kind, switches=int(switched.sum()), missed=len(missed), false_positives=len(false_positives),
        wrong_class_points=int(wrong.sum()), scored_points=int(scored.sum()),
        switched_tracks=tuple(switched_tracks.tolist()),
    )

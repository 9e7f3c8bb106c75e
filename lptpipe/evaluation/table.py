"""A readable rendering of an evaluation result (the dict `evaluate` returns), in percent."""

from __future__ import annotations

import math
from typing import Any

from lptpipe.taxonomy import STUFF_CLASSES, THING_CLASSES, load_taxonomy

_SEG_CLASS = ("PQ", "SQ", "RQ", "IoU")
_TRACK_CLASS = ("PTQ", "sPTQ")
_SEG_ALL = (("PQ", "PQ"), ("SQ", "SQ"), ("RQ", "RQ"), ("mIoU", "mIoU"), ("PQ_dagger", "PQ†"))
_TRACK_ALL = (("PAT", "PAT"), ("PQ", "PQ"), ("TQ", "TQ"), ("PTQ", "PTQ"), ("sPTQ", "sPTQ"), ("LSTQ", "LSTQ"),
              ("S_assoc", "S_assoc"), ("mIoU", "mIoU"), ("MOTSA", "MOTSA"), ("sMOTSA", "sMOTSA"),
              ("MOTSP", "MOTSP"), ("PTQ_dagger", "PTQ†"))


def _pct(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{100.0 * value:.2f}"


def render_table(result: dict[str, Any], title: str = "") -> str:
    """Per-class rows (things, then stuff), then the split-level numbers; "n/a" where a metric is NaN."""
    names = load_taxonomy().challenge_names
    seg = result["segmentation"]
    track = result.get("tracking")
    columns = list(_SEG_CLASS) + (list(_TRACK_CLASS) if track else [])
    width = max(len(n) for n in names) + 2
    lines = [title] if title else []
    header = "class".ljust(width) + "".join(c.rjust(8) for c in columns)
    lines += [header, "-" * len(header)]
    for group, classes in (("things", THING_CLASSES), ("stuff", STUFF_CLASSES)):
        for c in classes:
            name = names[c]
            row = [seg[name][k] for k in _SEG_CLASS] + ([track[name][k] for k in _TRACK_CLASS] if track else [])
            lines.append(name.ljust(width) + "".join(_pct(v).rjust(8) for v in row))
        if group == "things":
            lines.append("")
    lines.append("-" * len(header))
    lines.append("segmentation  " + "  ".join(f"{label} {_pct(seg['all'][k])}" for k, label in _SEG_ALL))
    if track:
        metrics = [f"{label} {_pct(track['all'][k])}" for k, label in _TRACK_ALL]
        lines.append("tracking      " + "  ".join(metrics[:6]))
        lines.append("              " + "  ".join(metrics[6:]))
    lines.append("(percent; means over all 16 classes for PQ/SQ/RQ/mIoU, over classes with ground truth for PTQ)")
    return "\n".join(lines)


def render_tq_table(by_class: dict[str, dict[str, float]]) -> str:
    """The TQ breakdown (PanopticEvaluator.tq_by_class): where each class's tracks lose TQ, in percent."""
    if not by_class:
        return "TQ by class: no ground-truth track"
    names = [n for n in load_taxonomy().challenge_names if n in by_class]
    width = max(len(n) for n in [*names, "all"]) + 2
    header = ("class".ljust(width) + "tracks".rjust(8) + "share".rjust(8) + "recall".rjust(8) + "TQ".rjust(8)
              + "TQ*".rjust(8))
    total = by_class["all"]["tracks"]
    lines = ["TQ by class (TQ* = with these matches perfectly associated; the gap to it is the tracker's, "
             "the rest detection's)", header, "-" * len(header)]
    for name in [*names, "all"]:
        q = by_class[name]
        row = [q["tracks"] / total, q["recall"], q["TQ"], q["TQ_perfect_association"]]
        lines.append(name.ljust(width) + f"{q['tracks']:8d}" + "".join(_pct(v).rjust(8) for v in row))
    lines.append("(share: of all tracks, the weight of the class in TQ; recall: of the track frames, matched)")
    return "\n".join(lines)

"""`lptpipe eval` for SemanticKITTI: the 4D panoptic metrics (panoptic4d.Panoptic4D) over sequences, as JSON and a
table.

The labels come frame by frame from a source (a work dir's stitched labels, or a submission folder's .label files),
as (scan index, learning class per point, instance id per point), the instance ids unique over the sequence whatever
the class, as the benchmark associates them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from lptpipe.data.kitti import read_labels
from lptpipe.data.kitti_dataset import KittiDataset
from lptpipe.evaluation.panoptic4d import Panoptic4D, Panoptic4DResult
from lptpipe.label_space import split_ground_truth
from lptpipe.submission.kitti import prediction_path

# (scan index, learning class (N,), instance (N,)) of every scan of a sequence, in order
SequenceLabels = Callable[[str], Iterable[tuple[int, np.ndarray, np.ndarray]]]


def submission_labels(root: Path, dataset: KittiDataset) -> SequenceLabels:
    """The labels of a (validated) submission folder: its raw ids through the label map, its instance ids as they
    are (unique over a sequence, as the benchmark requires)."""

    def frames(name: str) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        for index, scan in enumerate(dataset.scene(name).keyframes):
            raw, instance = read_labels(prediction_path(root, name, index), scan.num_points)
            yield index, dataset.label_map.to_learning(raw), instance.astype(np.uint32)

    return frames


def score_sequences(dataset: KittiDataset, sequences: Sequence[str], predictions: SequenceLabels, *,
                    min_points: int = 50, progress: Callable[[Iterable], Iterable] | None = None) -> Panoptic4DResult:
    """The 4D panoptic metrics of `predictions` against the sequences' ground truth."""
    evaluator = Panoptic4D(dataset.label_map, min_points=min_points)
    for name in sequences:
        scans = dataset.scene(name).keyframes
        frames = predictions(name)
        for index, semantic, instance in progress(frames) if progress is not None else frames:
            gt_semantic, gt_instance = split_ground_truth(scans[index].load_ground_truth())
            evaluator.add_frame(name, gt_semantic, gt_instance, semantic, instance)
    return evaluator.compute()


def _number(value: float) -> float | None:
    return None if math.isnan(value) else float(value)


def metrics_json(result: Panoptic4DResult, dataset: KittiDataset, sequences: Sequence[str],
                 min_points: int) -> dict[str, Any]:
    """The metrics as the benchmark reports them (LSTQ, S_assoc, S_cls, IoU and association per class), NaN as
    null, with what was scored."""
    names = dataset.label_space.class_names
    return {
        "LSTQ": _number(result.lstq),
        "S_assoc": _number(result.s_assoc),
        "S_cls": _number(result.s_cls),
        # null for a class with neither ground truth nor prediction (not averaged) and a thing class without tubes
        "iou": {names[c]: _number(v) if present else None
                for c, (v, present) in enumerate(zip(result.iou, result.present, strict=True), start=1)},
        "assoc": {names[c]: _number(v) if n else None
                  for c, v, n in zip(result.thing_classes, result.assoc, result.tubes, strict=True)},
        "tubes_kept": result.tubes_kept,
        "tubes_dropped": result.tubes_dropped,
        "meta": {"sequences": list(sequences), "min_inst_points": min_points,
                 "label_map": str(dataset.label_map.source)},
    }


def render_kitti_table(metrics: dict[str, Any], title: str) -> str:
    """The metrics in percent: the three scores, then IoU (and association for things) per class."""

    def pct(value: float | None) -> str:
        return "    -" if value is None else f"{100 * value:5.1f}"

    lines = [title, f"LSTQ {pct(metrics['LSTQ'])}   S_assoc {pct(metrics['S_assoc'])}   S_cls {pct(metrics['S_cls'])}"
                    f"   ({metrics['tubes_kept']} tubes scored, {metrics['tubes_dropped']} below the point filter)",
             f"{'class':<16}{'IoU':>6}{'assoc':>7}"]
    for name, iou in metrics["iou"].items():
        assoc = pct(metrics["assoc"][name]) if name in metrics["assoc"] else ""
        lines.append(f"{name:<16}{pct(iou):>6}{assoc:>7}")
    return "\n".join(lines)

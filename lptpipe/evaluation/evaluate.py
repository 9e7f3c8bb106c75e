"""Scoring a split the way the official devkit does (nuscenes.eval.panoptic.evaluate).

`evaluate` walks the split's scenes in the devkit's order (create_splits_scenes) and each scene's
keyframes in order, reads the ground truth through NuScenesReader and the predictions through any
PredictionSource, reduces every keyframe once to its segment tables (frame.py) and feeds them to
the metric classes. Its result has the structure and keys of the devkit's <task>-result.json.
`fed_evaluator` does the same and returns the fed evaluator, for what the devkit does not report
(PanopticEvaluator.tq_by_class).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from tqdm import tqdm

from lptpipe.data.nuscenes import NuScenesReader, read_panoptic
from lptpipe.errors import ConfigError, DatasetError
from lptpipe.evaluation.frame import FrameSegments, segment_frame
from lptpipe.evaluation.lstq import LSTQ
from lptpipe.evaluation.panoptic_quality import PanopticQuality
from lptpipe.evaluation.panoptic_tracking import PanopticTrackingQuality
from lptpipe.evaluation.semantic import SemanticIoU
from lptpipe.evaluation.sources import PredictionSource, check_prediction
from lptpipe.evaluation.tracking_quality import TrackingQuality, pat
from lptpipe.taxonomy import LABEL_DIVISOR, STUFF_CLASSES, THING_CLASSES, load_taxonomy

TASKS = ("segmentation", "tracking")
DEFAULT_MIN_INST_POINTS = 15


class PanopticEvaluator:
    """All metrics of one task, fed frame by frame, in scene and keyframe order.

    task "segmentation": mIoU and PQ / SQ / RQ / PQ-dagger. task "tracking": those, and PAT, TQ,
    PTQ, sPTQ, LSTQ, S_assoc, MOTSA, sMOTSA, MOTSP, PTQ-dagger.
    """

    def __init__(self, task: str = "tracking", min_points: int = DEFAULT_MIN_INST_POINTS) -> None:
        if task not in TASKS:
            raise ConfigError(f"task must be one of {', '.join(TASKS)}, got {task!r}")
        self.task = task
        self.class_names = load_taxonomy().challenge_names
        self.semantic = SemanticIoU()
        self.panoptic = PanopticQuality(min_points)
        if task == "tracking":
            self.panoptic_tracking = PanopticTrackingQuality(min_points)
            self.lstq = LSTQ(min_points)
            self.tracking_quality = TrackingQuality(min_points)

    def add(self, scene: str, frame: FrameSegments) -> None:
        self.semantic.add(frame)
        self.panoptic.add(frame)
        if self.task == "tracking":
            self.panoptic_tracking.add(scene, frame)
            self.lstq.add(scene, frame)
            self.tracking_quality.add(scene, frame)

    def result(self) -> dict[str, Any]:
        """{"segmentation": {...}} (and "tracking" for task tracking), keyed like the devkit's JSON."""
        out = {"segmentation": self._segmentation()}
        if self.task == "tracking":
            out["tracking"] = self._tracking()
        return out

    def tq_by_class(self) -> dict[str, dict[str, float]]:
        """TQ split by thing class ("all" and each class with tracks): tracks, frames, matched, recall, TQ and
        TQ_perfect_association (TrackingQuality.breakdown). Task tracking only; not part of the devkit's result."""
        if self.task != "tracking":
            raise ConfigError("the TQ breakdown is a tracking metric: score with task tracking")
        overall, classes = self.tracking_quality.breakdown()
        if overall is None:
            return {}
        rows = {"all": overall, **{self.class_names[c]: q for c, q in classes.items()}}
        return {name: {"tracks": q.tracks, "frames": q.frames, "matched": q.matched, "recall": q.recall,
                       "TQ": q.tq, "TQ_perfect_association": q.tq_perfect_association} for name, q in rows.items()}

    def _segmentation(self) -> dict[str, Any]:
        sem = self.semantic.compute()
        pq = self.panoptic.compute()
        res: dict[str, Any] = {"all": {"PQ": pq.pq, "SQ": pq.sq, "RQ": pq.rq, "mIoU": sem.miou}}
        for c, name in enumerate(self.class_names):
            res[name] = {
                "PQ": float(pq.pq_per_class[c]), "SQ": float(pq.sq_per_class[c]),
                "RQ": float(pq.rq_per_class[c]), "IoU": float(sem.iou[c]),
            }
        res["all"]["PQ_dagger"] = _dagger(pq.pq_per_class, sem.iou)
        return res

    def _tracking(self) -> dict[str, Any]:
        sem = self.semantic.compute()
        pq = self.panoptic_tracking.quality.compute().pq  # the float32 PQ of the devkit's tracking evaluator
        tq = self.tracking_quality.compute()
        ptq = self.panoptic_tracking.compute()
        lstq = self.lstq.compute(sem.miou)
        res: dict[str, Any] = {"all": {
            "PAT": pat(pq, tq), "PQ": pq, "TQ": tq, "PTQ": ptq.ptq, "sPTQ": ptq.sptq, "LSTQ": lstq.lstq,
            "mIoU": sem.miou, "S_assoc": lstq.s_assoc, "MOTSA": ptq.motsa, "sMOTSA": ptq.smotsa, "MOTSP": ptq.motsp,
        }}
        for c, name in enumerate(self.class_names):
            res[name] = {
                "PTQ": float(ptq.ptq_per_class[c]), "sPTQ": float(ptq.sptq_per_class[c]), "IoU": float(sem.iou[c]),
            }
        res["all"]["PTQ_dagger"] = _dagger(ptq.ptq_per_class, sem.iou)
        return res


def _dagger(thing_scores: np.ndarray, iou: np.ndarray) -> float:
    """Mean of the thing classes' score and the stuff classes' IoU (PQ-dagger, PTQ-dagger)."""
    return float(np.mean([float(thing_scores[c]) for c in THING_CLASSES] + [float(iou[c]) for c in STUFF_CLASSES]))


def _describe(predictions: PredictionSource, lidar_token: str) -> str:
    """Where a keyframe's prediction came from, for error messages (a file, if the source says)."""
    describe = getattr(predictions, "describe", None)
    return describe(lidar_token) if callable(describe) else f"prediction for keyframe {lidar_token}"


def split_scenes(reader: NuScenesReader, split: str) -> list[str]:
    """The split's scenes in the devkit's order; every one must be in the dataset, as the devkit needs."""
    names = reader.whole_split_scene_names(split)
    if not reader.has_panoptic:
        raise DatasetError(reader.dataroot / reader.version / "panoptic.json",
                           "no panoptic ground truth in this version (the test split cannot be scored locally)")
    return names


def evaluate(reader: NuScenesReader, split: str, predictions: PredictionSource, *, task: str = "tracking",
             min_inst_points: int = DEFAULT_MIN_INST_POINTS, progress: bool = False) -> dict[str, Any]:
    """Score `predictions` on `split` exactly as NuScenesPanopticEval(...).evaluate() would.

    predictions: lidar_token -> labels (challenge class * 1000 + id) of that keyframe's points.
    Returns the devkit's <task>-result.json content: {"segmentation": ...} and, for task tracking,
    "tracking" as well. Metrics with nothing to average are NaN, as in the devkit; the one case
    where the devkit raises instead (TQ / PAT with no ground-truth track at all) gives NaN too.
    """
    evaluator = fed_evaluator(reader, split, predictions, task=task, min_inst_points=min_inst_points, progress=progress)
    return evaluator.result()


def fed_evaluator(reader: NuScenesReader, split: str, predictions: PredictionSource, *, task: str = "tracking",
                  min_inst_points: int = DEFAULT_MIN_INST_POINTS, progress: bool = False) -> PanopticEvaluator:
    """A PanopticEvaluator fed every keyframe of the split: its result() is what `evaluate` returns."""
    evaluator = PanopticEvaluator(task, min_inst_points)
    general_to_challenge = load_taxonomy().general_to_challenge.astype(np.int64)
    scenes = [(name, reader.scene(name).keyframes) for name in split_scenes(reader, split)]
    total = sum(len(k) for _, k in scenes)
    with tqdm(total=total, unit="keyframe", desc=f"eval {split}", disable=not progress) as bar:
        for name, keyframes in scenes:
            for scan in keyframes:
                # The devkit reads labels only: without the scan file the ground truth's length goes unchecked.
                if scan.path.is_file() or scan.panoptic_path is None:
                    gt = scan.load_panoptic()
                else:
                    gt = read_panoptic(scan.panoptic_path, None)
                top = int(gt.max()) if gt.shape[0] else 0
                if top // LABEL_DIVISOR >= general_to_challenge.shape[0]:
                    raise DatasetError(scan.panoptic_path,
                                       f"label {top} has general class {top // LABEL_DIVISOR}; there are 32")
                pred = check_prediction(predictions(scan.token), gt.shape[0], _describe(predictions, scan.token))
                evaluator.add(name, segment_frame(pred, gt, general_to_challenge))
                bar.update()
    return evaluator

"""A pipeline work dir as the commands see it: the stages run over it, and the labels its runs produced.

The settings it was made with are <work>/run.json (lptpipe.pipeline.run_config.RunSettings); the labels are its
final stage's output, read here for eval and submit.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np

from lptpipe.data.dataset import Dataset, DatasetFormat
from lptpipe.data.nuscenes import NuScenesReader, share_index
from lptpipe.errors import LptpipeError
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.executors import RAY
from lptpipe.pipeline.fingerprint import DigestCache
from lptpipe.pipeline.manifest import STATUS_DONE, SceneManifest
from lptpipe.pipeline.parquet_io import RowGroupReader, column_numpy
from lptpipe.pipeline.result import RunResult
from lptpipe.pipeline.run_config import RunSettings, load_settings
from lptpipe.pipeline.runner import run_pipeline
from lptpipe.pipeline.status import CELL_DONE, record_found_damage, work_status
from lptpipe.submission.install import install_submission
from lptpipe.submission.validator import Problem
from lptpipe.submission.writer import WrittenSubmission
from lptpipe.taxonomy import LABEL_DIVISOR
from lptpipe_stages import STAGES
from lptpipe_stages.resources import PipelineResources
from lptpipe_stages.stitch import SCHEMA

FINAL_STAGE = "stitch"


class IncompleteRunError(LptpipeError):
    """The work dir does not hold finished labels for every scene asked for."""


def unfinished_scenes(work_dir: Path, scenes: Sequence[str], settings: RunSettings | None = None) -> dict[str, str]:
    """Scenes whose labels are not those a run with the recorded settings would give now, each with why.

    A scene's labels count only where its final stage is done and current: `lptpipe status`'s check of that
    stage, whose fingerprint chains those of every stage before it with the recorded settings, the code and the
    raw inputs' content. stitch's file can be done and still hold labels of an earlier parameter (after `--only
    backproject`, say) or of changed scans. The intermediates themselves are not needed (a user may have deleted
    them to free disk); the raw inputs are, to be hashed. The final stage's files are hashed too, as they are about
    to be read: one whose bytes are not those recorded is damaged, and recorded so, for `lptpipe resume` to redo.
    """
    settings = settings if settings is not None else load_settings(work_dir)
    table = work_status(work_dir, scenes, STAGES, settings.params(), pipeline_resources(settings),
                        verify=(FINAL_STAGE,))
    record_found_damage(table)
    out = {}
    for scene in scenes:
        cell = table.cell(scene, FINAL_STAGE)
        if cell.state != CELL_DONE:
            out[scene] = f"{FINAL_STAGE} {cell.describe()}"
    return out


def describe_unfinished(work_dir: Path, unfinished: Mapping[str, str], of: str) -> str:
    """One message for unfinished_scenes' answer: how many, which and why, and what to run."""
    shown = "; ".join(f"{scene}: {why}" for scene, why in list(unfinished.items())[:5])
    more = f"; and {len(unfinished) - 5} more" if len(unfinished) > 5 else ""
    return (
        f"{work_dir}: {len(unfinished)} scene(s) of {of} have not finished with the recorded settings: "
        f"{shown}{more}; "
        f"run `lptpipe resume --work {work_dir}` (it reruns what is stale, failed, missing or damaged) or see "
        f"`lptpipe status --work {work_dir}`"
    )


# Stage parameters whose labels of scan k also read later scans: the challenge forbids future data in both of
# its lidar tracks (docs/formats.md, "Submission"), so a submission made with them is not admissible.
FUTURE_DATA_PARAMS = (("stitch", "later_view_vote"),)


def future_data_problem(work_dir: Path, scenes: Sequence[str]) -> str | None:
    """None if no finished stage of these scenes ran with a setting of FUTURE_DATA_PARAMS (as its manifest
    records it); otherwise what is wrong with submitting their labels, in one message."""
    found: dict[str, list[str]] = {}
    for scene in scenes:
        manifest = SceneManifest.load(Path(work_dir) / scene, scene)
        for stage, param in FUTURE_DATA_PARAMS:
            record = manifest.get(stage)
            if record is not None and record.status == STATUS_DONE and record.params.get(param) is True:
                found.setdefault(scene, []).append(f"{stage}.{param}")
    if not found:
        return None
    settings = sorted({s for names in found.values() for s in names})
    named = sorted(found)
    shown = ", ".join(named[:5]) + (", ..." if len(named) > 5 else "")
    overrides = " ".join(f"--set {s}=false" for s in settings)
    return (
        f"{work_dir}: {len(named)} scene(s) ({shown}) were labelled with {', '.join(settings)}, which reads "
        f"later scans; the challenge forbids future data, so a submission of these labels would not be "
        f"admissible. Rerun with `lptpipe run --work {work_dir} ... {overrides}` (only the stages after the "
        f"change rerun)"
    )


def iter_scene_labels(work_dir: Path, reader: Dataset, scene: str) -> Iterator[tuple[str, np.ndarray]]:
    """(lidar token, uint16 labels) of every keyframe of a finished scene, in keyframe order."""
    path = Path(work_dir) / scene / f"{FINAL_STAGE}.parquet"
    keyframes = reader.scene(scene).keyframes
    with RowGroupReader(path, SCHEMA) as src:
        if src.num_row_groups != len(keyframes):
            raise WorkFileError(path, f"{src.num_row_groups} keyframes of labels for a scene of {len(keyframes)}")
        for i, scan in enumerate(keyframes):
            labels = column_numpy(src.read_row_group(i), "label")
            expected = scan.num_points
            if labels.shape[0] != expected:
                raise WorkFileError(path, f"keyframe {i}: {labels.shape[0]} labels for a scan of {expected} points")
            yield scan.token, labels


def kitti_labels(work_dir: Path, reader: Dataset) -> Callable[[str], Iterator[tuple[int, np.ndarray, np.ndarray]]]:
    """The finished labels of a work dir's sequences as the SemanticKITTI evaluator and submission take them:
    sequence -> (scan index, learning class, instance id) per scan, the ids unique over the sequence whatever the
    class (class * 1000 + track id itself; 0 where a point has no track)."""

    def frames(scene: str) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
        for index, (_, labels) in enumerate(iter_scene_labels(work_dir, reader, scene)):
            labels = labels.astype(np.uint32)
            yield index, (labels // LABEL_DIVISOR).astype(np.uint8), np.where(labels % LABEL_DIVISOR > 0, labels, 0)

    return frames


class WorkDirPredictions:
    """Predictions of a work dir as the evaluator takes them: a callable lidar token -> uint16 labels.

    Reads one scene's stitch output at a time, in the order the evaluator asks for keyframes.
    """

    def __init__(self, work_dir: Path, reader: Dataset, scenes: Sequence[str]) -> None:
        unfinished = unfinished_scenes(work_dir, scenes)
        if unfinished:
            raise IncompleteRunError(describe_unfinished(work_dir, unfinished, f"the {len(scenes)} scored"))
        self.work_dir = Path(work_dir)
        self.reader = reader
        self._scene_of = {scan.token: name for name in scenes for scan in reader.scene(name).keyframes}
        self._scene: str | None = None
        self._labels: dict[str, np.ndarray] = {}

    def __call__(self, lidar_token: str) -> np.ndarray:
        scene = self._scene_of.get(lidar_token)
        if scene is None:
            raise KeyError(f"keyframe {lidar_token} belongs to no scene of this evaluation")
        if scene != self._scene:
            self._labels = dict(iter_scene_labels(self.work_dir, self.reader, scene))
            self._scene = scene
        return self._labels[lidar_token]


# Where a run on Ray keeps the dataset's index for its workers: in the work dir, which every node sees.
SHARED_INDEX_DIR = ".lptpipe-index"


def pipeline_resources(settings: RunSettings, index_cache: Path | None = None) -> PipelineResources:
    return PipelineResources(dataroot=settings.dataroot, version=settings.version, checkpoint=settings.checkpoint,
                             allow_symlinks_outside=settings.allow_symlinks_outside,
                             index_cache=str(index_cache) if index_cache is not None else None,
                             dataset_format=settings.dataset_format)


def execute(
    work_dir: Path,
    settings: RunSettings,
    *,
    jobs: int | None = None,
    threads: int | None = None,
    from_stage: str | None = None,
    only_stage: str | None = None,
    scenes: Sequence[str] | None = None,
    show_progress: bool = True,
    digests: DigestCache | None = None,
    executor: str | None = None,
    ray_address: str | None = None,
    retries: int = 1,
    verbose: bool = False,
) -> RunResult:
    """Run the pipeline of `lptpipe_stages.STAGES` with the recorded settings; returns the runner's RunResult.
    jobs, threads: override the recorded ones (None: as recorded; threads recorded as None: automatic).
    digests: a DigestCache that already holds the raw inputs' digests (None: a new one).
    executor, ray_address, retries: where the scenes run (lptpipe.pipeline.runner.run_pipeline); with Ray every node
    must see the work dir and the dataset root. executor None: as recorded, and so is the address when the executor
    is the recorded one and none is given. verbose: a line per scene as it finishes."""
    if executor is None:
        executor = settings.executor
    if ray_address is None and executor == settings.executor:
        ray_address = settings.ray_address
    index_cache = None
    if executor == RAY and settings.dataset_format == DatasetFormat.nuscenes:  # a KITTI root has no index to share
        index_cache = Path(work_dir).resolve() / SHARED_INDEX_DIR
        share_index(settings.dataroot, settings.version, index_cache,
                    allow_symlinks_outside=settings.allow_symlinks_outside)
    return run_pipeline(
        STAGES,
        list(scenes if scenes is not None else settings.scenes),
        work_dir,
        settings.params(),
        resources=pipeline_resources(settings, index_cache),
        jobs=jobs if jobs is not None else settings.jobs,
        threads=threads if threads is not None else settings.threads,
        from_stage=from_stage,
        only_stage=only_stage,
        show_progress=show_progress,
        digests=digests,
        executor=executor,
        ray_address=ray_address,
        retries=retries,
        shared_paths=(Path(settings.dataroot),),
        verbose=verbose,
    )


def write_submission(
    work_dir: Path,
    reader: NuScenesReader,
    scenes: Sequence[str],
    results_dir: Path,
    split: str,
    task: str,
    flags: Mapping[str, bool] | None = None,
    progress: Callable[[Iterator[tuple[str, np.ndarray]]], Iterable[tuple[str, np.ndarray]]] | None = None,
) -> tuple[WrittenSubmission, list[Problem]]:
    """The challenge submission of `split` from the finished scenes of a work dir (install_submission).
    progress: wraps the keyframes' labels as they are written (a bar), or None."""
    labels = (pair for name in scenes for pair in iter_scene_labels(work_dir, reader, name))
    return install_submission(progress(labels) if progress is not None else labels, reader, results_dir, split,
                              task, flags)

"""A pipeline work dir as the commands see it: its recorded settings, and the labels its runs produced.

<work>/run.json records what `lptpipe run` was asked (dataset, scenes, overrides, backend, checkpoint),
so that `resume`, `status`, `submit` and `eval --work` need nothing but the work dir.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lptpipe.data.nuscenes import NuScenesReader, scan_point_count
from lptpipe.errors import ConfigError, LptpipeError
from lptpipe.paths import check_folder_target
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.manifest import STATUS_DONE, SceneManifest
from lptpipe.pipeline.params import StageParams, apply_overrides, load_stage_defaults
from lptpipe.pipeline.run_config import RUN_CONFIG_NAME, load_run_config, save_run_config

FINAL_STAGE = "stitch"


class IncompleteRunError(LptpipeError):
    """The work dir does not hold finished labels for every scene asked for."""


@dataclass(frozen=True)
class RunSettings:
    """What a run was asked: recorded in run.json, read back by resume, status, submit and eval."""

    dataroot: str
    version: str
    scenes: tuple[str, ...]
    overrides: tuple[str, ...] = ()
    checkpoint: str | None = None
    jobs: int = 1
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "dataroot": self.dataroot,
            "version": self.version,
            "scenes": list(self.scenes),
            "overrides": list(self.overrides),
            "checkpoint": self.checkpoint,
            "jobs": self.jobs,
        }

    @classmethod
    def from_json(cls, data: Mapping[str, Any], path: Path) -> RunSettings:
        try:
            settings = cls(
                dataroot=str(data["dataroot"]),
                version=str(data["version"]),
                scenes=tuple(data["scenes"]),
                overrides=tuple(data.get("overrides", ())),
                checkpoint=data.get("checkpoint"),
                jobs=int(data.get("jobs", 1)),
            )
        except (KeyError, TypeError, ValueError) as e:
            raise WorkFileError(path, f"run settings are incomplete or malformed ({e})") from None
        # A hand edit must not turn "scene-0061" into ten one-letter scenes.
        for name, value in (("scenes", data["scenes"]), ("overrides", data.get("overrides", []))):
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise WorkFileError(path, f"run settings: {name!r} must be a list of strings, got {value!r}")
        if settings.checkpoint is not None and not isinstance(settings.checkpoint, str):
            raise WorkFileError(path, f"run settings: 'checkpoint' must be a path or null, got {settings.checkpoint!r}")
        return settings

    def params(self) -> StageParams:
        return apply_overrides(load_stage_defaults(), list(self.overrides))

    def checked_params(self) -> StageParams:
        """params(), each section checked by its stage of stages.STAGES (ConfigError): what a new run must
        pass before it is recorded. status and submit read params() unchecked: a work dir made with
        infer.device = cuda is still listed and submitted on a machine without a GPU."""
        from lptpipe.pipeline.plan import check_stage_params
        from stages import STAGES

        params = self.params()
        check_stage_params(STAGES, params)
        return params


def load_settings(work_dir: Path) -> RunSettings:
    return RunSettings.from_json(load_run_config(work_dir), Path(work_dir) / RUN_CONFIG_NAME)


def record_settings(work_dir: Path, settings: RunSettings, notes: list[str] | None = None) -> RunSettings:
    """Save the settings of a new run, merged with those of earlier runs in the same work dir.

    A work dir holds one dataset version and one configuration. Scenes accumulate (earlier ones first), so
    `resume` and `status` cover every scene the work dir holds; the stage parameters and the checkpoint are
    the new run's, for every scene (what this changes for the scenes the run does not cover goes to `notes`).
    Another data root is taken where it holds every scene of the work dir (a moved dataset: fingerprints hash
    contents, not paths, so only what differs reruns); another version is refused.
    """
    work_dir = Path(work_dir)
    if (work_dir / RUN_CONFIG_NAME).exists():
        old = load_settings(work_dir)
        if old.version != settings.version:
            raise ConfigError(
                f"{work_dir} holds a run of {old.dataroot} ({old.version}); it cannot also hold "
                f"{settings.dataroot} ({settings.version}): use another --work"
            )
        if Path(old.dataroot).resolve() != Path(settings.dataroot).resolve():
            reader = NuScenesReader(settings.dataroot, settings.version)
            absent = [s for s in old.scenes if s not in set(reader.scene_names)]
            if absent:
                raise ConfigError(
                    f"{work_dir} holds a run of {old.dataroot} ({old.version}); {settings.dataroot} lacks "
                    f"{len(absent)} of its scenes ({', '.join(absent[:5])}), so it is another dataset: use another "
                    f"--work"
                )
            if notes is not None:
                notes.append(f"{work_dir} now reads {settings.dataroot} instead of {old.dataroot}; stages rerun "
                             f"only where the files' content differs")
        others = [s for s in old.scenes if s not in set(settings.scenes)]
        if notes is not None and others:
            changed = settings_change(old, settings)
            if changed:
                shown = ", ".join(others[:5]) + (", ..." if len(others) > 5 else "")
                notes.append(
                    f"the settings of {work_dir} change for all its scenes ({changed}): the {len(others)} scene(s) "
                    f"this run does not cover ({shown}) keep their labels, now stale, until `lptpipe resume --work "
                    f"{work_dir}` reruns them with these settings (a work dir holds one configuration; use another "
                    f"--work to keep both)"
                )
        scenes = tuple(dict.fromkeys([*old.scenes, *settings.scenes]))
        settings = RunSettings(
            settings.dataroot, settings.version, scenes, settings.overrides, settings.checkpoint, settings.jobs
        )
    save_run_config(work_dir, settings.to_json())
    return settings


def settings_change(old: RunSettings, new: RunSettings) -> str:
    """What differs between two settings' effective stage parameters and checkpoints, in one line ('' if nothing)."""
    before, after = old.params(), new.params()
    changes = [
        f"{section}.{key}: {before.get(section, {}).get(key)!r} -> {after.get(section, {}).get(key)!r}"
        for section in sorted(set(before) | set(after))
        for key in sorted(set(before.get(section, {})) | set(after.get(section, {})))
        if before.get(section, {}).get(key) != after.get(section, {}).get(key)
    ]
    if old.checkpoint != new.checkpoint and "model" in (before["infer"]["backend"], after["infer"]["backend"]):
        shipped = "the shipped model"
        changes.append(f"checkpoint: {old.checkpoint or shipped} -> {new.checkpoint or shipped}")
    return ", ".join(changes)


def check_scene_names(reader: NuScenesReader, scenes: Sequence[str]) -> None:
    unknown = [s for s in scenes if s not in set(reader.scene_names)]
    if unknown:
        raise ConfigError(
            f"{reader.dataroot / reader.version}: no scene named {', '.join(map(repr, unknown))}; "
            f"it holds {len(reader.scene_names)} scenes ({', '.join(reader.scene_names[:5])}"
            f"{', ...' if len(reader.scene_names) > 5 else ''})"
        )


def unfinished_scenes(work_dir: Path, scenes: Sequence[str], settings: RunSettings | None = None) -> dict[str, str]:
    """Scenes whose labels are not those a run with the recorded settings would give now, each with why.

    A scene's labels count only where its final stage is done and current: `lptpipe status`'s check of that
    stage, whose fingerprint chains those of every stage before it with the recorded settings, the code and the
    raw inputs' content. stitch's file can be done and still hold labels of an earlier parameter (after `--only
    backproject`, say) or of changed scans. The intermediates themselves are not needed (a user may have deleted
    them to free disk); the raw inputs are, to be hashed.
    """
    from lptpipe.pipeline.status import CELL_DONE, work_status
    from stages import STAGES

    settings = settings if settings is not None else load_settings(work_dir)
    table = work_status(work_dir, scenes, STAGES, settings.params(), pipeline_resources(settings))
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
        f"run `lptpipe resume --work {work_dir}` (it reruns what is stale, failed or missing) or see "
        f"`lptpipe status --work {work_dir}`"
    )


# Stage parameters whose labels of scan k also read later scans: the challenge forbids future data in both of
# its lidar tracks (docs/nuscenes.md), so a submission made with them is not admissible.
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


def iter_scene_labels(work_dir: Path, reader: NuScenesReader, scene: str) -> Iterator[tuple[str, np.ndarray]]:
    """(lidar token, uint16 labels) of every keyframe of a finished scene, in keyframe order."""
    from lptpipe.pipeline.parquet_io import RowGroupReader, column_numpy
    from stages.stitch import SCHEMA

    path = Path(work_dir) / scene / f"{FINAL_STAGE}.parquet"
    keyframes = reader.scene(scene).keyframes
    with RowGroupReader(path, SCHEMA) as src:
        if src.num_row_groups != len(keyframes):
            raise WorkFileError(path, f"{src.num_row_groups} keyframes of labels for a scene of {len(keyframes)}")
        for i, scan in enumerate(keyframes):
            labels = column_numpy(src.read_row_group(i), "label")
            expected = scan_point_count(scan.path)
            if labels.shape[0] != expected:
                raise WorkFileError(path, f"keyframe {i}: {labels.shape[0]} labels for a scan of {expected} points")
            yield scan.token, labels


class WorkDirPredictions:
    """Predictions of a work dir as the evaluator takes them: a callable lidar token -> uint16 labels.

    Reads one scene's stitch output at a time, in the order the evaluator asks for keyframes.
    """

    def __init__(self, work_dir: Path, reader: NuScenesReader, scenes: Sequence[str]) -> None:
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


def pipeline_resources(settings: RunSettings) -> Any:
    from stages.common import PipelineResources

    return PipelineResources(dataroot=settings.dataroot, version=settings.version, checkpoint=settings.checkpoint)


def execute(
    work_dir: Path,
    settings: RunSettings,
    *,
    jobs: int | None = None,
    from_stage: str | None = None,
    only_stage: str | None = None,
    scenes: Sequence[str] | None = None,
    show_progress: bool = True,
    digests: Any = None,
) -> Any:
    """Run the pipeline of `stages.STAGES` with the recorded settings; returns the runner's RunResult.
    digests: a DigestCache that already holds the raw inputs' digests (None: a new one)."""
    from lptpipe.pipeline.runner import run_pipeline
    from stages import STAGES

    return run_pipeline(
        STAGES,
        list(scenes if scenes is not None else settings.scenes),
        work_dir,
        settings.params(),
        resources=pipeline_resources(settings),
        jobs=jobs if jobs is not None else settings.jobs,
        from_stage=from_stage,
        only_stage=only_stage,
        show_progress=show_progress,
        digests=digests,
    )


_STAGING_PREFIX = ".lptpipe-submit-"


def write_submission(
    work_dir: Path,
    reader: NuScenesReader,
    scenes: Sequence[str],
    results_dir: Path,
    split: str,
    task: str,
    flags: Mapping[str, bool] | None = None,
) -> Any:
    """Write the challenge submission of `split` from the finished scenes of a work dir, validated.

    Everything is written and validated in a staging folder inside results_dir first, and only a valid
    submission replaces the split's earlier one (its keyframe files the new one lacks go with it): a failure
    on the way (a corrupt label file, a full disk, Ctrl-C) or an invalid result leaves results_dir as it was.
    Returns (the writer's WrittenSubmission, its `stale` the earlier files removed; the validator's problems,
    with results_dir's paths: empty when the submission was installed).
    A second submit into the same results_dir while one runs is refused before it writes anything.
    """
    from lptpipe.pipeline.lock import FolderItselfLock

    results_dir = Path(results_dir)
    check_folder_target(results_dir, "--out")
    made = not results_dir.exists()
    results_dir.mkdir(parents=True, exist_ok=True)
    # Two submits into one folder would move each other's folders out from under them.
    lock = FolderItselfLock(results_dir, "another `lptpipe submit`")
    try:
        lock.acquire()
    except LptpipeError:
        if made:
            with contextlib.suppress(OSError):
                results_dir.rmdir()
        raise
    try:
        return _write_submission_locked(work_dir, reader, scenes, results_dir, made, split, task, flags)
    finally:
        lock.release()


def _write_submission_locked(
    work_dir: Path,
    reader: NuScenesReader,
    scenes: Sequence[str],
    results_dir: Path,
    made: bool,
    split: str,
    task: str,
    flags: Mapping[str, bool] | None,
) -> Any:
    import dataclasses
    import os
    import shutil
    import socket

    from lptpipe.pipeline.lock import pid_alive
    from lptpipe.submission.layout import npz_dir, submission_json_path
    from lptpipe.submission.validator import validate_submission
    from lptpipe.submission.writer import SubmissionWriter, foreign_entries, install_split, roll_back_install

    host = socket.gethostname().replace("/", "_")
    prefix = f"{_STAGING_PREFIX}{split}-{host}-"
    for leftover in sorted(results_dir.glob(f"{prefix}*")):
        pid = leftover.name[len(prefix):]
        if pid.isdigit() and not pid_alive(int(pid)):  # a submit on this host that was killed
            roll_back_install(leftover, results_dir, split)
            shutil.rmtree(leftover, ignore_errors=True)
    foreign = foreign_entries(results_dir, split)
    if foreign:
        shown = ", ".join(str(p) for p in foreign[:5]) + (", ..." if len(foreign) > 5 else "")
        raise ConfigError(
            f"{results_dir}: a submission of {split} replaces {npz_dir(results_dir, split)} and "
            f"{submission_json_path(results_dir, split).parent} whole, and they hold what no submission writes: "
            f"{shown}; move it away or give another --out"
        )
    staging = results_dir / f"{prefix}{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    installed = False
    try:
        writer = SubmissionWriter(staging, split, task, flags)
        for name in scenes:
            for token, labels in iter_scene_labels(work_dir, reader, name):
                writer.add(token, labels)
        written = dataclasses.replace(writer.finish(), npz_dir=npz_dir(results_dir, split),
                                      submission_json=submission_json_path(results_dir, split))
        problems = validate_submission(staging, reader, split, task=task)
        if problems:
            moved = [dataclasses.replace(p, path=results_dir / p.path.relative_to(staging))
                     if p.path.is_relative_to(staging) else p for p in problems]
            return written, moved
        stale = install_split(staging, results_dir, split)
        installed = True
    finally:
        if not installed:
            roll_back_install(staging, results_dir, split)  # interrupted while moving in: the earlier one back
        shutil.rmtree(staging, ignore_errors=True)
        if made and not installed:  # made for this submission, which is not there: "as it was" is no folder
            for folder in (npz_dir(results_dir, split).parent, results_dir):
                with contextlib.suppress(OSError):
                    folder.rmdir()
    return dataclasses.replace(written, stale=stale), []

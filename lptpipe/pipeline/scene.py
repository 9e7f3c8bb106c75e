"""Running the planned stages of one scene in the current process, under the scene's lock.

The order of writes makes every kill point safe:
  1. manifest entry -> running (fingerprint of this attempt); the old output, if any, stays;
  2. the stage writes <stage>.parquet.tmp;
  3. the runner hashes it (sha256), fsyncs it and renames it to <stage>.parquet;
  4. manifest entry -> done (rows, duration, output_sha256).
Killed before 4, the entry says running, so the next run reruns the stage whatever the output
file holds; killed during 2, the next run deletes the stray .tmp first. Downstream outputs stay
valid or not by their own fingerprints, which chain their upstream ones. A done entry counts only
while its output's Parquet footer reads and holds the rows the entry recorded, so an output truncated
or replaced since is rebuilt like a deleted one. Before a stage runs, the upstream outputs it will read and that
this run does not rebuild are hashed and compared with their recorded sha256 (each once per scene and run): one
whose bytes changed is marked damaged and rebuilt, with every stage after it, before anything reads it.
"""

from __future__ import annotations

import os
import time
import traceback
from collections.abc import Iterable
from dataclasses import replace
from pathlib import Path
from typing import Any

from lptpipe.atomic import commit_file, describe_os_error, is_write_refused
from lptpipe.errors import ConfigError, LptpipeError
from lptpipe.pipeline.errors import SceneLockedError, StageOutputError, WorkFileError, describe_error
from lptpipe.pipeline.executors import LOCAL
from lptpipe.pipeline.graph import Selection, StageGraph
from lptpipe.pipeline.lock import SceneLock
from lptpipe.pipeline.manifest import (
    MANIFEST_TEMP_NAME,
    STATUS_DAMAGED,
    STATUS_DONE,
    STATUS_FAILED,
    STATUS_RUNNING,
    Placement,
    SceneManifest,
    StageRecord,
)
from lptpipe.pipeline.parquet_io import content_problem, file_sha256, footer_problem, parquet_row_count
from lptpipe.pipeline.plan import ScenePlan, StagePlan
from lptpipe.pipeline.progress import quiet_progress
from lptpipe.pipeline.result import BLOCKED, FAILED, RAN, SKIPPED, SceneResult, StageOutcome
from lptpipe.pipeline.stage import ProgressFn, Stage, StageContext, output_file_name
from lptpipe.timestamps import utc_now

TEMP_SUFFIXES = (".parquet.tmp",)


def check_scene_name(scene: str) -> None:
    if not isinstance(scene, str) or not scene or scene in (".", "..") or "/" in scene or "\\" in scene or \
            scene.startswith("."):
        raise ConfigError(f"scene name {scene!r} cannot name a work directory")


def remove_stray_temps(scene_dir: Path) -> list[Path]:
    """Temporary files of runs that were killed (only called while holding the scene's lock)."""
    removed = []
    for path in scene_dir.iterdir():
        if path.name == MANIFEST_TEMP_NAME or path.name.endswith(TEMP_SUFFIXES):
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def output_intact(record: StageRecord, scene_dir: Path) -> bool:
    """The entry's output file is there with a readable footer of the rows the entry recorded (reads no data):
    a truncated or replaced file must not count as the stage's work."""
    path = scene_dir / record.output
    return path.is_file() and footer_problem(path, record.rows) is None


def is_up_to_date(record: StageRecord | None, plan: StagePlan, scene_dir: Path, stage: Stage) -> bool:
    return (
        record is not None
        and record.status == STATUS_DONE
        and record.fingerprint == plan.fingerprint
        and record.output == stage.output_name
        and output_intact(record, scene_dir)
    )


def upstream_not_ready(stage: Stage, plan: ScenePlan, manifest: SceneManifest) -> str | None:
    """For only_stage: why the stage cannot run on what is on disk, or None if its upstream is ready."""
    for up in stage.upstream:
        up_plan = plan[up]
        record = manifest.get(up)
        if up_plan.fingerprint is None:
            return f"upstream stage {up!r} cannot be planned: {up_plan.error or 'its own upstream failed'}"
        if record is None:
            state = "never ran"
        elif record.status == STATUS_DAMAGED:
            state = f"has a damaged output file ({record.error})"
        elif record.status != STATUS_DONE:
            state = f"is {record.status}"
        elif not (path := manifest.path.parent / output_file_name(up)).is_file():
            state = "has lost its output file"
        elif (problem := footer_problem(path, record.rows)) is not None:
            state = f"has a damaged output file {path.name} ({problem})"
        elif record.fingerprint != up_plan.fingerprint:
            state = "is stale (its parameters, code or inputs changed)"
        else:
            continue
        return f"cannot run only {stage.name!r}: upstream stage {up!r} {state}; run it first (or use --from)"
    return None


def _record(stage: Stage, plan: StagePlan, status: str, placement: Placement) -> StageRecord:
    return StageRecord(
        status=status,
        fingerprint=plan.fingerprint,
        version=stage.version,
        params=plan.params,
        upstream=plan.upstream,
        inputs_digest=plan.inputs_digest,
        started=utc_now(),
        output=stage.output_name,
        pid=os.getpid(),
        executor=placement.executor,
        host=placement.host,
        node=placement.node,
    )


def run_stage(
    stage: Stage,
    plan: StagePlan,
    manifest: SceneManifest,
    scene: str,
    resources: Any,
    progress: ProgressFn,
    placement: Placement,
) -> StageOutcome:
    """Run one stage and move its output into place; a stage that raises is recorded as failed."""
    scene_dir = manifest.path.parent
    record = _record(stage, plan, STATUS_RUNNING, placement)
    manifest.stages[stage.name] = record
    manifest.save()
    tmp = scene_dir / stage.temp_name
    final = scene_dir / stage.output_name
    tmp.unlink(missing_ok=True)
    upstream = {up: scene_dir / output_file_name(up) for up in stage.upstream}
    ctx = StageContext(scene, scene_dir, dict(plan.params), upstream, plan.raw_inputs, tmp, resources, progress)
    start = time.monotonic()
    try:
        stage.run(ctx)
        if not tmp.is_file():
            raise StageOutputError(f"stage {stage.name!r} returned without writing its output {tmp.name}")
        rows = parquet_row_count(tmp)
        # Hashed before the rename, under the scene's lock: the digest is of the bytes the stage wrote. One read
        # of a file just written (from the page cache); commit_file's fsync reads nothing.
        sha256 = file_sha256(tmp)
        commit_file(tmp, final)
    except Exception as e:
        tmp.unlink(missing_ok=True)
        record.status = STATUS_FAILED
        record.duration_s = round(time.monotonic() - start, 6)
        record.error = describe_os_error(e, final) if isinstance(e, OSError) else describe_error(e)
        record.traceback = traceback.format_exc()
        record.notes = list(ctx.notes)
        manifest.save()
        # lptpipe's own errors and a full or read-only disk say all in their message; else point at the traceback.
        return StageOutcome(stage.name, FAILED, record.error, duration_s=record.duration_s, notes=tuple(ctx.notes),
                            has_traceback=not (isinstance(e, LptpipeError) or is_write_refused(e)))
    except BaseException:
        # KeyboardInterrupt, SystemExit: the entry stays "running", so the next run redoes the stage.
        tmp.unlink(missing_ok=True)
        raise
    record.status = STATUS_DONE
    record.duration_s = round(time.monotonic() - start, 6)
    record.rows = rows
    record.output_sha256 = sha256
    record.notes = list(ctx.notes)
    manifest.save()
    return StageOutcome(stage.name, RAN, rows=rows, duration_s=record.duration_s, notes=tuple(ctx.notes))


def damage_description(path: Path, problem: str) -> str:
    """The `error` of a damaged entry: the file and what is wrong with its bytes, in one line."""
    return f"{path}: {problem}"


def stages_to_redo(graph: StageGraph, plan: ScenePlan, manifest: SceneManifest, selection: Selection) -> set[str]:
    """The stages this run reruns even if up to date: those the selection forces, those recorded damaged with every
    stage after them, and the same for each upstream output that a stage about to run would read without this run
    rebuilding it, and whose bytes are not those recorded (hashed here, once each, and marked damaged in the
    manifest at once, so that a run killed from now on still redoes it). An entry without a recorded sha256 (an
    older lptpipe wrote it) is trusted: the page CRCs are checked as the stage reads it."""
    scene_dir = manifest.path.parent
    redo = set(selection.forced)
    for name, record in manifest.stages.items():
        if record.status == STATUS_DAMAGED and name in graph:
            redo |= graph.downstream_of(name)
    plannable = {s.name for s in graph.stages if s.name in selection.considered and plan[s.name].error is None
                 and plan[s.name].fingerprint is not None}
    current = {name: is_up_to_date(manifest.get(name), plan[name], scene_dir, graph[name]) for name in plannable}
    checked: set[str] = set()
    found = True
    while found:  # a damaged upstream reruns, so its own upstream is read in turn
        found = False
        running = [s for s in graph.stages if s.name in plannable and (s.name in redo or not current[s.name])]
        for stage in running:
            for up in stage.upstream:
                if up in checked or (up in plannable and (up in redo or not current[up])):
                    continue
                checked.add(up)
                record = manifest.get(up)
                if not is_up_to_date(record, plan[up], scene_dir, graph[up]):
                    continue  # for --only: blocked as not done, lost, stale or with a damaged footer, unread
                path = scene_dir / record.output
                problem = content_problem(path, record.output_sha256)
                if problem is not None:
                    manifest.mark_damaged(up, damage_description(path, problem))
                    redo |= graph.downstream_of(up)
                    found = True
    return redo


def record_damage(scene_dir: Path, scene: str, stages: Iterable[str]) -> dict[str, str] | None:
    """Hash, under the scene's lock, the outputs of these stages that are done and mark damaged in the manifest
    those whose bytes are not those recorded, so that the next run redoes them (for `lptpipe status --verify`,
    submit and eval, which found them without the lock). Returns stage -> the damaged entry's error for each one
    marked, or None when another run holds the scene (left as it is: that run checks what it reads) or the scene's
    folder cannot be written (a read-only copy of a work dir: what was found is still reported)."""
    try:
        with SceneLock(scene_dir, scene):
            manifest = SceneManifest.load(scene_dir, scene)
            marked = {}
            for stage in stages:
                record = manifest.get(stage)
                if record is None or record.status != STATUS_DONE:
                    continue
                path = scene_dir / record.output
                problem = content_problem(path, record.output_sha256)
                if problem is not None:
                    manifest.mark_damaged(stage, damage_description(path, problem))
                    marked[stage] = manifest.stages[stage].error
            return marked
    except (SceneLockedError, OSError):
        return None


def _planning_failure(stage: Stage, plan: StagePlan, manifest: SceneManifest, placement: Placement) -> StageOutcome:
    """A stage whose inputs cannot be listed or read fails this run. Its entry records the failure, but for a
    done entry whose output is intact: that output and its fingerprint are still good, and replacing the entry
    would rerun the stage once the inputs are back (a dataset moved away and back) although nothing changed. A damaged
    entry is kept too: replaced by a failed one, the stages after it would no longer be redone with it."""
    old = manifest.get(stage.name)
    intact = old is not None and old.status == STATUS_DONE and old.output == stage.output_name and \
        output_intact(old, manifest.path.parent)
    if intact or (old is not None and old.status == STATUS_DAMAGED):
        return StageOutcome(stage.name, FAILED, plan.error)
    record = _record(stage, plan, STATUS_FAILED, placement)
    record.error = plan.error
    record.traceback = plan.traceback
    record.duration_s = 0.0
    manifest.stages[stage.name] = record
    manifest.save()
    return StageOutcome(stage.name, FAILED, plan.error, has_traceback=plan.traceback is not None)


def _run_stages(
    graph: StageGraph,
    plan: ScenePlan,
    manifest: SceneManifest,
    selection: Selection,
    resources: Any,
    progress: ProgressFn,
    outcomes: list[StageOutcome],
    tracebacks: list[str],
    placement: Placement,
) -> None:
    """Appends each considered stage's outcome to `outcomes`, and to `tracebacks` those the manifest does not keep."""
    scene_dir = manifest.path.parent
    recorded_damage = {name: r.error for name, r in manifest.stages.items() if r.status == STATUS_DAMAGED}
    redo = stages_to_redo(graph, plan, manifest, selection)
    root_cause: dict[str, str] = {}  # stage that did not succeed in this run -> the failed stage behind it
    for stage in graph.stages:
        if stage.name not in selection.considered:
            continue
        stage_plan = plan[stage.name]
        failed_up = [up for up in stage.upstream if up in root_cause]
        if failed_up:
            cause = root_cause[failed_up[0]]
            root_cause[stage.name] = cause
            outcomes.append(StageOutcome(stage.name, BLOCKED, f"upstream stage {cause!r} failed", cause=cause))
            continue
        if stage_plan.error is not None:
            root_cause[stage.name] = stage.name
            outcome = _planning_failure(stage, stage_plan, manifest, placement)
            if stage_plan.traceback is not None and not outcome.has_traceback:
                # Its done entry was kept, so the summary is the only place left for the traceback.
                tracebacks.append(f"planning stage {stage.name!r}:\n{stage_plan.traceback}")
            outcomes.append(outcome)
            continue
        if selection.only is not None:
            reason = upstream_not_ready(stage, plan, manifest)
            if reason is not None:
                outcomes.append(StageOutcome(stage.name, BLOCKED, reason))
                continue
        if stage_plan.fingerprint is None:
            # Its upstream could not be planned, but is outside the selection (cannot happen in a normal run).
            outcomes.append(StageOutcome(stage.name, BLOCKED, f"upstream stage {stage_plan.blocked_by!r} failed"))
            continue
        if stage.name not in redo and is_up_to_date(manifest.get(stage.name), stage_plan, scene_dir, stage):
            outcomes.append(StageOutcome(stage.name, SKIPPED, rows=manifest.stages[stage.name].rows))
            continue
        previous = manifest.get(stage.name)
        damage = previous.error if previous is not None and previous.status == STATUS_DAMAGED else None
        outcome = run_stage(stage, stage_plan, manifest, plan.scene, resources, progress, placement)
        if damage is not None:
            found = "recorded" if recorded_damage.get(stage.name) == damage else "found before it was read"
            note = f"rebuilt, with the stages after it: its output was damaged ({found}: {damage})"
            outcome = replace(outcome, notes=(note, *outcome.notes))
        if outcome.status == FAILED:
            root_cause[stage.name] = stage.name
        outcomes.append(outcome)


def run_scene(
    graph: StageGraph,
    plan: ScenePlan,
    work_dir: Path,
    selection: Selection,
    resources: Any,
    progress: ProgressFn = quiet_progress,
    placement: Placement | None = None,
) -> SceneResult:
    """Run the selected stages of one planned scene; never raises for a failure of the scene itself.
    placement: where it runs, for the manifest (default: this host, the local executor)."""
    placement = placement if placement is not None else Placement(LOCAL)
    outcomes: list[StageOutcome] = []
    tracebacks: list[str] = []
    try:
        scene_dir = Path(work_dir) / plan.scene
        try:
            scene_dir.mkdir(parents=True, exist_ok=True)
        except FileExistsError:
            raise WorkFileError(scene_dir, "is not a directory; move it away to run the scene") from None
        with SceneLock(scene_dir, plan.scene):
            remove_stray_temps(scene_dir)
            manifest = SceneManifest.load(scene_dir, plan.scene)
            _run_stages(graph, plan, manifest, selection, resources, progress, outcomes, tracebacks, placement)
    except SceneLockedError as e:
        return SceneResult(plan.scene, tuple(outcomes), error=str(e))
    except OSError as e:  # the scene's folder, lock or manifest: a read-only or full disk; its path says where
        return SceneResult(plan.scene, tuple(outcomes), error=describe_os_error(e), traceback=_joined(tracebacks))
    except Exception as e:
        if not isinstance(e, LptpipeError):
            tracebacks.append(traceback.format_exc())
        return SceneResult(plan.scene, tuple(outcomes), error=describe_error(e), traceback=_joined(tracebacks))
    return SceneResult(plan.scene, tuple(outcomes), traceback=_joined(tracebacks))


def _joined(tracebacks: list[str]) -> str | None:
    return "\n".join(tracebacks) if tracebacks else None


"""The state of a work dir: scenes x stages, each done, stale, failed, missing, damaged, running, interrupted or
unreadable.

    done         output present, entry done, and (if the stages and parameters are given) the
                 fingerprint is the one the current stages, parameters and raw inputs give
    stale        done, but for another fingerprint; `detail` says what changed
    failed       the last attempt raised; `detail` is the error
    missing      never ran, or its output file is gone or damaged (no readable footer, or not the rows
                 the entry recorded)
    damaged      its output's bytes are not those its stage wrote (their sha256 is not the one recorded), as a
                 run, submit, eval or `status --verify` found and recorded in the manifest, or as this call
                 found by hashing the outputs it was asked to verify; resume redoes it and every stage after it
    running      the entry says running and the scene's lock holder is alive: another run is on it
    interrupted  the entry says running but nobody holds the scene: a run was killed there
    unreadable   the scene's manifest (or its dir) is not as lptpipe wrote it: every stage of that
                 scene, with the problem as the detail; the other scenes are shown as usual. Also one
                 stage whose output this process may not open (permissions): not called missing, since
                 its bytes may be good and a resume must not rebuild it
Without stages and parameters, staleness cannot be computed and done means "done when it ran". Without `verify`
no output is hashed (the footers alone are read), so a changed byte inside the pages still shows as done.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lptpipe.locks import live_lock_holder
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.fingerprint import DigestCache
from lptpipe.pipeline.graph import StageGraph
from lptpipe.pipeline.manifest import (
    MANIFEST_NAME,
    STATUS_DAMAGED,
    STATUS_DONE,
    STATUS_FAILED,
    STATUS_RUNNING,
    SceneManifest,
    StageRecord,
)
from lptpipe.pipeline.parquet_io import content_problem, footer_problem
from lptpipe.pipeline.plan import StagePlan, plan_scene
from lptpipe.pipeline.scene import damage_description, record_damage
from lptpipe.pipeline.stage import Stage

CELL_DONE = "done"
CELL_STALE = "stale"
CELL_FAILED = "failed"
CELL_MISSING = "missing"
CELL_DAMAGED = "damaged"
CELL_RUNNING = "running"
CELL_INTERRUPTED = "interrupted"
CELL_UNREADABLE = "unreadable"
CELL_STATES = (CELL_DONE, CELL_STALE, CELL_FAILED, CELL_MISSING, CELL_DAMAGED, CELL_RUNNING, CELL_INTERRUPTED,
               CELL_UNREADABLE)

NEVER_RAN = "never ran"  # the detail of a missing stage that has no entry: not worth a line of its own


@dataclass(frozen=True)
class StatusCell:
    state: str
    detail: str | None = None
    scene_wide: bool = False  # the scene's problem (its manifest or dir), the same in each of its cells
    unverified: bool = False  # asked to verify a done output that has no recorded sha256 (an older lptpipe's)
    damage_found: bool = False  # damaged by this call's hashing: not yet recorded in the manifest

    def describe(self) -> str:
        """'state (detail)', or the state alone: for messages that quote one cell."""
        return f"{self.state} ({self.detail})" if self.detail else self.state


@dataclass(frozen=True)
class StatusTable:
    work_dir: str
    stages: tuple[str, ...]
    scenes: tuple[str, ...]
    cells: Mapping[tuple[str, str], StatusCell]  # (scene, stage) -> cell
    checked_staleness: bool
    verified: tuple[str, ...] = ()  # the stages whose outputs were hashed

    def cell(self, scene: str, stage: str) -> StatusCell:
        return self.cells[(scene, stage)]

    def counts(self) -> dict[str, int]:
        counts = dict.fromkeys(CELL_STATES, 0)
        for cell in self.cells.values():
            counts[cell.state] += 1
        return counts

    @property
    def complete(self) -> bool:
        """Every scene done in every stage (and current, if staleness was checked)."""
        return all(c.state == CELL_DONE for c in self.cells.values())

    def render(self) -> str:
        return render_status(self)


def stale_reason(record: StageRecord, stage: Stage, plan: StagePlan) -> str:
    reasons = []
    if record.version != stage.version:
        reasons.append(f"code version {record.version} -> {stage.version}")
    changed = sorted(k for k in set(record.params) | set(plan.params) if record.params.get(k) != plan.params.get(k))
    if changed:
        reasons.append("parameters " + ", ".join(
            f"{k}: {record.params.get(k, '(none)')!r} -> {plan.params.get(k, '(none)')!r}" for k in changed))
    upstream = [up for up in plan.upstream if record.upstream.get(up) != plan.upstream[up]]
    if upstream:
        reasons.append("upstream " + ", ".join(upstream) + " changed")
    if record.inputs_digest != plan.inputs_digest:
        reasons.append("raw inputs changed")
    return "; ".join(reasons) or "fingerprint changed"


def stage_cell(
    record: StageRecord | None,
    scene_dir: Path,
    holder: dict[str, Any] | None,
    stage: Stage | None,
    plan: StagePlan | None,
    verify: bool = False,
) -> StatusCell:
    """The state of one stage of one scene; `stage` and `plan` (both or neither) enable the staleness check,
    `verify` the hashing of a done output against its recorded sha256."""
    if record is None:
        return StatusCell(CELL_MISSING, NEVER_RAN)
    if record.status == STATUS_RUNNING:
        if holder is not None:
            return StatusCell(CELL_RUNNING, f"pid {holder.get('pid')}, since {holder.get('started')}")
        return StatusCell(CELL_INTERRUPTED, f"started {record.started} by pid {record.pid}, never finished")
    if record.status == STATUS_FAILED:
        return StatusCell(CELL_FAILED, record.error)
    if record.status == STATUS_DAMAGED:
        return StatusCell(CELL_DAMAGED, record.error)
    if record.status != STATUS_DONE:
        raise ValueError(f"unknown status {record.status!r}")
    output = scene_dir / record.output
    if not output.is_file():
        return StatusCell(CELL_MISSING, f"output {record.output} was deleted")
    try:
        problem = footer_problem(output, record.rows)
    except WorkFileError as e:
        return StatusCell(CELL_UNREADABLE, str(e))
    if problem is not None:
        return StatusCell(CELL_MISSING, f"output {record.output} is damaged ({problem})")
    if verify:
        try:
            problem = content_problem(output, record.output_sha256)
        except WorkFileError as e:
            return StatusCell(CELL_UNREADABLE, str(e))
        if problem is not None:
            return StatusCell(CELL_DAMAGED, damage_description(output, problem), damage_found=True)
    unverified = verify and record.output_sha256 is None
    if plan is not None and stage is not None:
        if plan.fingerprint is None:
            return StatusCell(CELL_STALE, f"cannot be fingerprinted now: {plan.error or 'upstream cannot'}",
                              unverified=unverified)
        if record.fingerprint != plan.fingerprint:
            return StatusCell(CELL_STALE, stale_reason(record, stage, plan), unverified=unverified)
    return StatusCell(CELL_DONE, f"{record.rows} rows", unverified=unverified)


def _scenes_in(work_dir: Path) -> list[str]:
    if not work_dir.is_dir():
        return []
    return sorted(p.name for p in work_dir.iterdir() if (p / MANIFEST_NAME).is_file())


def _load_manifest(work_dir: Path, scene: str) -> SceneManifest | WorkFileError:
    """The scene's manifest, or why it cannot be read: one broken scene must not hide the others."""
    try:
        return SceneManifest.load(work_dir / scene, scene)
    except WorkFileError as e:
        return e


def work_status(
    work_dir: str | Path,
    scenes: Sequence[str] | None = None,
    stages: Sequence[Stage] | None = None,
    params: Mapping[str, Mapping[str, Any]] | None = None,
    resources: Any = None,
    digests: DigestCache | None = None,
    verify: Collection[str] = (),
) -> StatusTable:
    """The status of every scene (default: the scene dirs that have a manifest) and stage.

    With `stages` and `params` (and the `resources` their inputs functions need), done entries are
    checked against the current fingerprints, which reads and hashes every raw input once. The done outputs
    of the stages named in `verify` are read whole and hashed; nothing is written (record_found_damage does)."""
    work_dir = Path(work_dir)
    scene_names = list(scenes) if scenes is not None else _scenes_in(work_dir)
    graph = StageGraph(stages) if stages is not None else None
    check = graph is not None and params is not None
    digests = digests if digests is not None else DigestCache()
    manifests = {s: _load_manifest(work_dir, s) for s in scene_names}
    readable = [m for m in manifests.values() if isinstance(m, SceneManifest)]
    if graph is not None:
        stage_names = graph.names
    else:
        stage_names = tuple(dict.fromkeys(name for m in readable for name in m.stages))
    cells: dict[tuple[str, str], StatusCell] = {}
    for scene in scene_names:
        scene_dir = work_dir / scene
        manifest = manifests[scene]
        if isinstance(manifest, WorkFileError):
            for name in stage_names:
                cells[(scene, name)] = StatusCell(CELL_UNREADABLE, str(manifest), scene_wide=True)
            continue
        holder = live_lock_holder(scene_dir) if scene_dir.is_dir() else None
        plan = plan_scene(graph, params, scene, resources, digests) if check else None
        for name in stage_names:
            stage = graph[name] if graph is not None else None
            cells[(scene, name)] = stage_cell(manifest.get(name), scene_dir, holder, stage,
                                              plan[name] if plan is not None else None, verify=name in verify)
    verified = tuple(name for name in stage_names if name in verify)
    return StatusTable(str(work_dir), stage_names, tuple(scene_names), cells, check, verified)


def record_found_damage(table: StatusTable) -> list[str]:
    """Mark in their manifests the outputs that `table`'s hashing found damaged (each hashed again under its
    scene's lock), so that `lptpipe resume` redoes them. Returns the scenes left as they are: another run holds them,
    or they cannot be written."""
    found: dict[str, list[str]] = {}
    for (scene, stage), cell in table.cells.items():
        if cell.damage_found:
            found.setdefault(scene, []).append(stage)
    return [scene for scene, stages in found.items()
            if record_damage(Path(table.work_dir) / scene, scene, stages) is None]


def render_status(table: StatusTable) -> str:
    """A fixed-width grid of states, a count per state, then the details of what is not done."""
    if not table.scenes:
        return f"{table.work_dir}: no scenes"
    header = ("scene", *table.stages)
    rows = [(scene, *(table.cell(scene, stage).state for stage in table.stages)) for scene in table.scenes]
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip() for r in [header, *rows]]
    counts = table.counts()
    lines.append("")
    lines.append(f"{len(table.scenes)} scene(s) x {len(table.stages)} stage(s): "
                 + ", ".join(f"{counts[s]} {s}" for s in CELL_STATES if counts[s]))
    if not table.checked_staleness:
        lines.append("(staleness not checked: the manifests alone were read, as `lptpipe status --fast` does)")
    if table.verified:
        unverified = sorted({stage for (_, stage), cell in table.cells.items() if cell.unverified})
        unverified_count = sum(cell.unverified for cell in table.cells.values())
        lines.append("(verified: every done output read whole and its sha256 compared with the one recorded"
                     + (f"; {unverified_count} output(s) of {', '.join(unverified)} have none recorded (an older "
                        "lptpipe wrote them) and were not verified: `lptpipe resume --from STAGE` rebuilds them"
                        if unverified_count else "") + ")")
    else:
        lines.append("(outputs not hashed: `lptpipe status --verify` reads them whole and checks their sha256)")
    details = []
    for scene in table.scenes:
        cells = [(stage, table.cell(scene, stage)) for stage in table.stages]
        scene_wide = [cell for _, cell in cells if cell.scene_wide]
        if scene_wide:
            # The same problem for every stage of the scene: said once.
            details.append(f"  {scene}  (scene): {CELL_UNREADABLE}: {scene_wide[0].detail}")
        details.extend(
            f"  {scene}  {stage}: {cell.state}: {cell.detail}"
            for stage, cell in cells
            if cell.state != CELL_DONE and not cell.scene_wide and cell.detail and cell.detail != NEVER_RAN
        )
    if details:
        lines.append("not done:")
        lines.extend(details)
    return "\n".join(lines)

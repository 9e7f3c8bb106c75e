"""What a run did, per scene and per stage, and a printable summary of what went wrong."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

RAN = "ran"
SKIPPED = "skipped"  # output present, done, same fingerprint
FAILED = "failed"  # the stage raised or could not be planned; the manifest has the error
BLOCKED = "blocked"  # not run: an upstream stage failed, or (only_stage) is not done and current
OUTCOMES = (RAN, SKIPPED, FAILED, BLOCKED)


@dataclass(frozen=True)
class StageOutcome:
    stage: str
    status: str  # one of OUTCOMES
    message: str | None = None  # why it failed or was blocked
    rows: int | None = None
    duration_s: float | None = None
    notes: tuple[str, ...] = ()
    has_traceback: bool = False  # a traceback is in the scene's manifest
    cause: str | None = None  # for BLOCKED: the failed stage of this run it waits on, if any


@dataclass(frozen=True)
class SceneResult:
    scene: str
    stages: tuple[StageOutcome, ...] = ()
    error: str | None = None  # the scene could not be processed at all (e.g. locked by another run)
    traceback: str | None = None
    node: str | None = None  # where a Ray worker ran it ("host (pid N)"); None for the local executor

    @property
    def ok(self) -> bool:
        return self.error is None and all(o.status in (RAN, SKIPPED) for o in self.stages)

    def outcome(self, stage: str) -> StageOutcome | None:
        return next((o for o in self.stages if o.stage == stage), None)

    def statuses(self) -> dict[str, str]:
        return {o.stage: o.status for o in self.stages}

    def line(self) -> str:
        """One line as the scene finishes (run --verbose): what its stages did, the time they took, where."""
        counts = Counter(o.status for o in self.stages)
        told = ", ".join(f"{counts[status]} {status}" for status in OUTCOMES if counts[status])
        seconds = sum(o.duration_s or 0.0 for o in self.stages)
        text = f"{self.scene}: {told or 'no stage'} in {seconds:.1f} s"
        if self.node is not None:
            text += f" on {self.node}"
        if self.error is not None:
            text += f"; {self.error}"
        return text


@dataclass(frozen=True)
class Failure:
    scene: str
    stage: str | None  # None: the whole scene
    message: str
    blocked: tuple[str, ...] = field(default=())  # downstream stages that did not run because of it
    has_traceback: bool = False


@dataclass(frozen=True)
class RunResult:
    work_dir: str
    scenes: tuple[SceneResult, ...]
    workers: int = 1  # 1: in-process
    threads: int | None = None  # torch, numba and BLAS threads of each worker (None: not recorded)
    cpus: int | None = None  # the CPUs the run could use (lptpipe.pipeline.threads.available_cpus)

    @property
    def ok(self) -> bool:
        """False if any scene failed anywhere: callers exit non-zero."""
        return all(s.ok for s in self.scenes)

    def scene(self, name: str) -> SceneResult:
        return next(s for s in self.scenes if s.scene == name)

    def counts(self) -> dict[str, int]:
        counts = dict.fromkeys(OUTCOMES, 0)
        for scene in self.scenes:
            for outcome in scene.stages:
                counts[outcome.status] += 1
        return counts

    def failures(self) -> list[Failure]:
        """Root causes, one per failed stage or scene; stages blocked by a failure are listed with it."""
        found = []
        for scene in self.scenes:
            if scene.error is not None:
                found.append(Failure(scene.scene, None, scene.error))
            for outcome in scene.stages:
                if outcome.status == FAILED:
                    blocked = tuple(o.stage for o in scene.stages if o.status == BLOCKED and o.cause == outcome.stage)
                    found.append(Failure(scene.scene, outcome.stage, outcome.message or "failed", blocked,
                                         outcome.has_traceback))
                elif outcome.status == BLOCKED and outcome.cause is None:
                    found.append(Failure(scene.scene, outcome.stage, outcome.message or "blocked"))
        return found

    def parallelism(self) -> str | None:
        """'2 worker(s) x 1 thread(s) on 2 CPU(s)': what the run chose; None if it did not record it."""
        if self.threads is None:
            return None
        text = f"{self.workers} worker(s) x {self.threads} thread(s)"
        if self.cpus is not None:
            text += f" on {self.cpus} CPU(s)"
            if self.workers * self.threads > self.cpus:
                text += " (more threads than CPUs)"  # only an explicit thread count gets here
        return text

    def summary(self) -> str:
        """Counts, the workers and threads, then one line per failure (scene, stage, why), then the stages' notes."""
        counts = self.counts()
        bad = [s.scene for s in self.scenes if not s.ok]
        lines = [
            f"{len(self.scenes)} scene(s): {counts[RAN]} stage run(s), {counts[SKIPPED]} up to date, "
            f"{counts[FAILED]} failed, {counts[BLOCKED]} blocked; {len(bad)} scene(s) with failures"
        ]
        parallelism = self.parallelism()
        if parallelism is not None:
            lines.append(parallelism)
        nodes = Counter(s.node for s in self.scenes if s.node is not None)
        if nodes:
            lines.append("on Ray: " + "; ".join(f"{node}: {n} scene(s)" for node, n in sorted(nodes.items())))
        failures = self.failures()
        if failures:
            lines.append("failures:")
            width = max(len(f.scene) for f in failures)
            for f in failures:
                where = f.stage if f.stage is not None else "(scene)"
                line = f"  {f.scene:<{width}}  {where}: {f.message}"
                if f.blocked:
                    line += f" [not run: {', '.join(f.blocked)}]"
                if f.has_traceback:
                    line += f" (traceback in {self.work_dir}/{f.scene}/manifest.json)"
                lines.append(line)
        for scene in self.scenes:
            if scene.traceback:
                lines.append(f"traceback of {scene.scene}:")
                lines.extend("  " + t for t in scene.traceback.rstrip().splitlines())
        notes = [(s.scene, o.stage, n) for s in self.scenes for o in s.stages for n in o.notes]
        if notes:
            lines.append("notes:")
            lines.extend(f"  {scene}  {stage}: {note}" for scene, stage, note in notes)
        return "\n".join(lines)

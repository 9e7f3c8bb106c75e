"""Scenes in parallel: N worker processes, one scene at a time each, fed by the parent.

Not concurrent.futures: when one of its workers dies (out-of-memory killer, segfault in a native
library) it breaks every pending future. Here the parent knows which scene each worker holds, so a
dead worker fails only that scene, and a fresh worker takes the next one. Workers are started with
"spawn" (no inherited threads or CUDA state), with the threads the runner chose for each (threads.py), and die
with the parent (PR_SET_PDEATHSIG on Linux).
The parent plans each scene just before handing it out, so planning overlaps the workers' work.
"""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import pickle
import signal
import sys
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from pathlib import Path
from typing import Any

from lptpipe.errors import ConfigError
from lptpipe.pipeline.graph import Selection, StageGraph
from lptpipe.pipeline.plan import ScenePlan
from lptpipe.pipeline.progress import quiet_progress
from lptpipe.pipeline.result import SceneResult
from lptpipe.pipeline.scene import run_scene
from lptpipe.pipeline.stage import Stage
from lptpipe.pipeline.threads import apply_threads, environment, thread_env

PR_SET_PDEATHSIG = 1


def _die_with_parent(parent_pid: int) -> None:
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def _worker_main(
    conn: Connection, parent_pid: int, stages: Sequence[Stage], work_dir: Path, selection: Selection, resources: Any,
    threads: int,
) -> None:
    apply_threads(threads)  # before any stage: torch and numba size their pools on first use
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it stops us
    _die_with_parent(parent_pid)
    graph = StageGraph(stages)
    while True:
        try:
            plan = conn.recv()
        except EOFError:
            return
        if plan is None:
            return
        conn.send(run_scene(graph, plan, work_dir, selection, resources, quiet_progress))


@dataclass
class _Worker:
    process: BaseProcess
    conn: Connection
    scene: str | None = None


def _death_message(scene: str | None, exitcode: int | None) -> str:
    if exitcode is not None and exitcode < 0:
        try:
            how = f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            how = f"killed by signal {-exitcode}"
        if exitcode == -signal.SIGKILL:
            how += ", often the out-of-memory killer"
    else:
        how = f"exit code {exitcode}"
    return (f"the worker process running scene {scene} died ({how}); the scene's manifest marks the "
            "interrupted stage as running, so the next run redoes it")


def check_picklable(graph: StageGraph, resources: Any) -> None:
    """Workers receive the stages and resources by pickle: say so plainly when they cannot be."""
    try:
        pickle.dumps((graph.stages, resources))
    except Exception as e:
        raise ConfigError(f"with jobs > 1 the stage functions and the resources go to worker processes and must "
                          f"be picklable (module-level functions, plain data): {e}") from None


def run_in_workers(
    jobs: int,
    graph: StageGraph,
    work_dir: Path,
    selection: Selection,
    resources: Any,
    plans: Iterator[ScenePlan],
    on_result: Callable[[SceneResult], None],
    *,
    threads: int,
) -> None:
    """Run every plan from `plans` on `jobs` workers of `threads` threads each (lptpipe.pipeline.threads);
    `on_result` gets each SceneResult as it comes."""
    check_picklable(graph, resources)
    ctx = mp.get_context("spawn")
    workers: list[_Worker] = []

    def start() -> _Worker:
        parent_end, child_end = ctx.Pipe()
        # Not a daemon: a stage may start processes of its own (e.g. a DataLoader's workers).
        process = ctx.Process(
            target=_worker_main,
            args=(child_end, os.getpid(), graph.stages, work_dir, selection, resources, threads),
            name="lptpipe-scene-worker",
        )
        # A spawned child starts with the parent's environment: the variables must be there at start() only, since
        # its libraries read them at import (before _worker_main runs, while the stages are unpickled).
        with environment(thread_env(threads)):
            process.start()
        child_end.close()
        worker = _Worker(process, parent_end)
        workers.append(worker)
        return worker

    def retire(worker: _Worker) -> None:
        worker.scene = None
        try:
            worker.conn.send(None)
        except OSError:
            pass  # already gone

    def discard(worker: _Worker) -> None:
        worker.scene = None
        worker.process.join(timeout=5)
        worker.conn.close()
        workers.remove(worker)

    def give(plan: ScenePlan, worker: _Worker | None) -> None:
        """Hand `plan` to `worker` (or a new one); a worker found dead is replaced before the scene starts."""
        for _ in range(2):
            target = worker if worker is not None else start()
            try:
                target.conn.send(plan)
            except OSError:
                discard(target)
                worker = None
                continue
            target.scene = plan.scene
            return
        on_result(SceneResult(plan.scene, error="could not start a worker process for the scene"))

    try:
        for _ in range(jobs):
            plan = next(plans, None)
            if plan is None:
                break
            give(plan, None)
        while True:
            busy = [w for w in workers if w.scene is not None]
            if not busy:
                break
            ready = set(wait([w.conn for w in busy] + [w.process.sentinel for w in busy]))
            for worker in busy:
                if worker.conn not in ready and worker.process.sentinel not in ready:
                    continue
                try:
                    result = worker.conn.recv() if worker.conn.poll() else None
                except (EOFError, OSError):
                    result = None
                free: _Worker | None = worker
                if result is None:
                    # The worker died holding a scene: fail that scene only; a new worker takes the next.
                    scene = worker.scene
                    discard(worker)
                    on_result(SceneResult(scene or "?", error=_death_message(scene, worker.process.exitcode)))
                    free = None
                else:
                    on_result(result)
                plan = next(plans, None)
                if plan is not None:
                    give(plan, free)
                elif free is not None:
                    retire(free)
    finally:
        # Normal end: every worker was sent None and is exiting. Interrupted: stop the busy ones now;
        # an idle one sees its pipe close. Their manifests say "running" for what they were doing.
        for worker in workers:
            if worker.scene is not None and worker.process.is_alive():
                worker.process.terminate()
            worker.conn.close()
        for worker in workers:
            worker.process.join(timeout=10)
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join()

"""Scenes on a Ray cluster: the local pool's contract (pool.py) with Ray actors for workers.

One scene is one unit of work, as in the pool: the driver plans it, a long-lived actor runs its stages and returns
the SceneResult, the driver records it. An actor holds the stage graph and the resources for the whole run, so what
a stage loads once per process (the network of the infer stage) is loaded once per actor, not once per scene.
Actors write only their scene's files, atomically, as pool workers do; the work dir's lock stays with the driver.

Before any scene starts, every actor checks that it sees the work dir (a marker file the driver wrote there) and the
other shared paths (the dataset root): a node that does not stops the run with its name and the path. An actor that
dies mid-scene (a killed process, a lost node) fails that scene only, or hands it to a fresh actor up to `retries`
times; a scene whose stages fail (bad input) is not retried. Without an address Ray is started here, sized by the
number of workers, and stopped at the end.
"""

from __future__ import annotations

import dataclasses
import os
import socket
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from lptpipe.errors import ConfigError
from lptpipe.pipeline.graph import Selection, StageGraph
from lptpipe.pipeline.plan import ScenePlan
from lptpipe.pipeline.progress import quiet_progress
from lptpipe.pipeline.result import SceneResult
from lptpipe.pipeline.scene import run_scene
from lptpipe.pipeline.stage import Stage
from lptpipe.pipeline.threads import apply_threads, thread_env

RAY_EXTRA_HINT = "pip install -e '.[ray]' (Ray 2.60)"
MARKER_PREFIX = ".lptpipe-ray-check-"
# The object store of a local instance: the stages exchange files, not objects, so it only carries plans and results.
LOCAL_OBJECT_STORE_BYTES = 100 * 1024 * 1024


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(f"--executor ray needs Ray, which is not installed: {RAY_EXTRA_HINT}") from None
    return ray


class SceneActor:
    """A Ray worker: the stage graph and the resources, for as many scenes as it is given."""

    def __init__(self, stages: Sequence[Stage], work_dir: str, selection: Selection, resources: Any,
                 threads: int) -> None:
        apply_threads(threads)  # torch and numba size their pools on first use: before any stage
        self.graph = StageGraph(stages)
        self.work_dir = Path(work_dir)
        self.selection = selection
        self.resources = resources

    def where(self) -> str:
        return f"{socket.gethostname()} (pid {os.getpid()})"

    def check_storage(self, marker: str, token: str, shared: Sequence[str]) -> str | None:
        """None where this node sees the work dir's marker and every shared path; else what it does not see."""
        try:
            seen = Path(marker).read_text(encoding="utf-8").strip()
        except OSError as e:
            return f"node {self.where()} cannot read {marker} ({e.strerror or e})"
        if seen != token:
            return f"node {self.where()} sees another {marker} than the driver wrote (not the same file system)"
        for path in shared:
            if not Path(path).exists():
                return f"node {self.where()} does not see {path}"
        return None

    def run(self, plan: ScenePlan) -> tuple[SceneResult, str]:
        return run_scene(self.graph, plan, self.work_dir, self.selection, self.resources, quiet_progress), self.where()


def _death_message(scene: str, where: str, cause: BaseException, attempts: int) -> str:
    detail = str(cause).strip().splitlines()[0] if str(cause).strip() else type(cause).__name__
    tried = f" (tried {attempts} times)" if attempts > 1 else ""
    return (f"the Ray worker running scene {scene} on {where} died{tried}: {detail}; the scene's manifest marks "
            "the interrupted stage as running, so the next run redoes it")


def run_on_ray(
    jobs: int,
    graph: StageGraph,
    work_dir: Path,
    selection: Selection,
    resources: Any,
    plans: Iterator[ScenePlan],
    on_result: Callable[[SceneResult], None],
    *,
    threads: int,
    address: str | None = None,
    retries: int = 1,
    shared_paths: Sequence[Path] = (),
    num_gpus: float = 0.0,
) -> None:
    """Run every plan from `plans` on `jobs` Ray actors of `threads` threads each; `on_result` gets each SceneResult
    as it comes, with the node that ran it. address: a running cluster ("auto", "ray://H:10001", "H:6379"); None
    starts Ray here with `jobs` CPUs."""
    ray = import_ray()
    started_here = False
    if not ray.is_initialized():
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address is None:  # a Ray of this machine alone, on the loopback: nothing is exposed to the network
            options.update(num_cpus=jobs, object_store_memory=LOCAL_OBJECT_STORE_BYTES, _node_ip_address="127.0.0.1")
        try:
            ray.init(address=address, **options)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise ConfigError(f"--ray-address {address}: cannot join the Ray cluster ({e})") from None
        started_here = True
    # The thread variables in the actor's environment from its start, as a pool worker has them: torch and the BLAS
    # libraries read them at import, and their thread count decides the scores' last bits.
    remote = ray.remote(num_cpus=1, num_gpus=num_gpus, max_restarts=0,
                        runtime_env={"env_vars": thread_env(threads)})(SceneActor)
    token = uuid.uuid4().hex
    marker = Path(work_dir) / f"{MARKER_PREFIX}{token}"
    actors: list[Any] = []
    running: dict[Any, tuple[ScenePlan, Any, int]] = {}  # future -> (plan, actor, attempt)

    def start() -> Any:
        actor = remote.remote(graph.stages, str(work_dir), selection, resources, threads)
        actors.append(actor)
        return actor

    try:
        marker.write_text(token + "\n", encoding="utf-8")
        for _ in range(jobs):
            start()
        problems = ray.get([a.check_storage.remote(str(marker), token, [str(p) for p in shared_paths])
                            for a in actors])
        refused = [p for p in problems if p is not None]
        if refused:
            raise ConfigError(f"the work dir and the dataset must be on storage every Ray node sees: {refused[0]}")
        idle = list(actors)

        def give(plan: ScenePlan, attempt: int) -> None:
            actor = idle.pop() if idle else start()
            running[actor.run.remote(plan)] = (plan, actor, attempt)

        for _ in range(jobs):
            plan = next(plans, None)
            if plan is None:
                break
            give(plan, 1)
        while running:
            done, _ = ray.wait(list(running), num_returns=1)
            future = done[0]
            plan, actor, attempt = running.pop(future)
            try:
                result, where = ray.get(future)
            except ray.exceptions.RayActorError as e:  # the actor's process or node died holding the scene
                actors.remove(actor)
                if attempt <= retries:
                    give(plan, attempt + 1)
                    continue
                on_result(SceneResult(plan.scene, error=_death_message(plan.scene, "a Ray node", e, attempt)))
            else:
                on_result(dataclasses.replace(result, node=where))
                idle.append(actor)
            following = next(plans, None)
            if following is not None:
                give(following, 1)
    finally:
        # Interrupted or done: killing the actors stops what they run (Ray cannot force-cancel an actor's task); the
        # manifests of scenes they held say "running", so the next run redoes them.
        for actor in actors:
            ray.kill(actor)
        marker.unlink(missing_ok=True)
        if started_here:
            ray.shutdown()

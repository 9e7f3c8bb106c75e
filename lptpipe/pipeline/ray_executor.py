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
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from lptpipe.errors import ConfigError
from lptpipe.pipeline.executors import RAY
from lptpipe.pipeline.graph import Selection, StageGraph
from lptpipe.pipeline.manifest import Placement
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
# A worker that has not answered by then waits for resources or failed to start (its runtime environment, say).
WORKER_START_TIMEOUT_S = 300.0


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ConfigError(f"--executor ray needs Ray, which is not installed: {RAY_EXTRA_HINT}") from None
    return ray


def cluster_threads(jobs: int, node_cpus: Sequence[float]) -> int:
    """Threads per worker on a cluster whose nodes have `node_cpus` CPUs: the most with which `jobs` workers fit at
    once (a worker's threads are on one node), and 1 where the cluster has fewer CPUs than `jobs`."""
    whole = [int(c) for c in node_cpus]
    for threads in range(max(whole, default=1), 1, -1):
        if sum(c // threads for c in whole) >= jobs:
            return threads
    return 1


class SceneActor:
    """A Ray worker: the stage graph and the resources, for as many scenes as it is given."""

    def __init__(self, stages: Sequence[Stage], work_dir: str, selection: Selection, resources: Any,
                 threads: int) -> None:
        apply_threads(threads)  # torch and numba size their pools on first use: before any stage
        self.graph = StageGraph(stages)
        self.work_dir = Path(work_dir)
        self.selection = selection
        self.resources = resources
        import ray

        self.placement = Placement(RAY, node=ray.get_runtime_context().get_node_id())

    def where(self) -> str:
        return self.placement.describe(os.getpid())

    def check_storage(self, marker: str, token: str, shared: Sequence[str]) -> tuple[str, str | None]:
        """(where this worker is, None) where its node sees the work dir's marker and every shared path; else what
        it does not see in place of None."""
        where = self.where()
        try:
            seen = Path(marker).read_text(encoding="utf-8").strip()
        except OSError as e:
            return where, f"node {where} cannot read {marker} ({e.strerror or e})"
        if seen != token:
            return where, f"node {where} sees another {marker} than the driver wrote (not the same file system)"
        for path in shared:
            if not Path(path).exists():
                return where, f"node {where} does not see {path}"
        return where, None

    def run(self, plan: ScenePlan) -> tuple[SceneResult, str]:
        result = run_scene(self.graph, plan, self.work_dir, self.selection, self.resources, quiet_progress,
                           self.placement)
        return result, self.where()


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
    threads: int | None,
    address: str | None = None,
    retries: int = 1,
    shared_paths: Sequence[Path] = (),
    num_gpus: float = 0.0,
) -> tuple[int, int, int]:
    """Run every plan from `plans` on `jobs` Ray actors of `threads` threads each; `on_result` gets each SceneResult
    as it comes, with the node that ran it. address: a running cluster ("auto", "ray://H:10001", "H:6379"); None
    starts Ray here with `jobs` x `threads` CPUs. Each actor reserves `threads` CPUs (and `num_gpus` GPUs), so Ray
    places no more workers on a node than its CPUs hold; threads None (a cluster only): cluster_threads.
    Returns the workers (no more than the cluster holds at once), the threads of each and the cluster's CPUs."""
    ray = import_ray()
    started_here = False
    if not ray.is_initialized():
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
        if address is None:  # a Ray of this machine alone, on the loopback: nothing is exposed to the network
            if threads is None:
                raise ConfigError("a Ray started here needs the threads per worker")
            options.update(num_cpus=jobs * threads, object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                           _node_ip_address="127.0.0.1")
        try:
            # "local": a new instance even where `ray start` left one on this machine, which None would join.
            ray.init(address=address if address is not None else "local", **options)
        except (ConnectionError, RuntimeError, ValueError) as e:
            raise ConfigError(f"--ray-address {address}: cannot join the Ray cluster ({e})") from None
        started_here = True
    try:
        return _run_actors(ray, jobs, graph, work_dir, selection, resources, plans, on_result, threads, retries,
                           shared_paths, num_gpus)
    finally:
        if started_here:
            ray.shutdown()


def worker_capacity(threads: int, num_gpus: float, nodes: Sequence[dict[str, float]]) -> int:
    """How many workers of `threads` CPUs and `num_gpus` GPUs the nodes (their resources: "CPU", "GPU") hold at once."""
    total = 0
    for resources in nodes:
        fit = int(resources.get("CPU", 0.0) // threads)
        if num_gpus > 0:
            fit = min(fit, int(resources.get("GPU", 0.0) // num_gpus))
        total += fit
    return total


def _alive_nodes(ray: Any) -> list[dict[str, float]]:
    return [dict(node.get("Resources", {})) for node in ray.nodes() if node.get("Alive")]


def _describe(resources: dict[str, float]) -> str:
    gpus = resources.get("GPU", 0.0)
    return f"{resources.get('CPU', 0.0):g} CPU(s)" + (f", {gpus:g} GPU(s)" if gpus else "")


def _run_actors(ray: Any, jobs: int, graph: StageGraph, work_dir: Path, selection: Selection, resources: Any,
                plans: Iterator[ScenePlan], on_result: Callable[[SceneResult], None], threads: int | None,
                retries: int, shared_paths: Sequence[Path], num_gpus: float) -> tuple[int, int, int]:
    nodes = _alive_nodes(ray)
    node_cpus = [n.get("CPU", 0.0) for n in nodes]
    threads = threads if threads is not None else cluster_threads(jobs, node_cpus)
    capacity = worker_capacity(threads, num_gpus, nodes)
    if capacity < 1:
        gpu = f" and {num_gpus:g} GPU(s) (infer.device is cuda)" if num_gpus else ""
        raise ConfigError(f"a Ray worker reserves {threads} CPU(s){gpu}, and no node of the cluster has that much "
                          f"free (nodes: {', '.join(_describe(n) for n in nodes) or 'none alive'}); lower --threads")
    # More workers than the cluster holds would wait for resources that never come: the rest queue as scenes.
    jobs = min(jobs, capacity)
    # The thread variables in the actor's environment from its start, as a pool worker has them: torch and the BLAS
    # libraries read them at import, and their thread count decides the scores' last bits.
    remote = ray.remote(num_cpus=threads, num_gpus=num_gpus, max_restarts=0,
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
        checks = [a.check_storage.remote(str(marker), token, [str(p) for p in shared_paths]) for a in actors]
        try:
            answers = ray.get(checks, timeout=WORKER_START_TIMEOUT_S)
        except ray.exceptions.GetTimeoutError:
            raise ConfigError(f"the Ray workers did not start within {WORKER_START_TIMEOUT_S:.0f} s (each reserves "
                              f"{threads} CPU(s); see `ray status`)") from None
        where = {actor: place for actor, (place, _) in zip(actors, answers, strict=True)}
        refused = [problem for _, problem in answers if problem is not None]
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
                on_result(SceneResult(plan.scene, error=_death_message(plan.scene, where.get(actor, "a Ray node"), e,
                                                                       attempt)))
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
    return jobs, threads, int(sum(node_cpus))

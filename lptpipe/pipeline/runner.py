"""run_pipeline: the whole graph over a list of scenes, in-process (jobs=1) or on worker processes.

    result = run_pipeline(stages, scenes, work_dir, params, resources=reader, jobs=4)
    print(result.summary(), file=sys.stderr)
    raise SystemExit(0 if result.ok else 1)

Resume is the same call with the configuration recorded in run.json: stages that are done with an
unchanged fingerprint are skipped, so only what failed, was interrupted or is stale runs again.
"""

from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

from tqdm import tqdm

from lptpipe.errors import ConfigError
from lptpipe.pipeline.executors import EXECUTORS, LOCAL, RAY
from lptpipe.pipeline.fingerprint import DigestCache
from lptpipe.pipeline.graph import StageGraph
from lptpipe.pipeline.plan import ScenePlan, check_param_sections, check_stage_params, plan_scene
from lptpipe.pipeline.pool import check_picklable, run_in_workers
from lptpipe.pipeline.progress import quiet_progress, tqdm_progress
from lptpipe.pipeline.result import RunResult, SceneResult
from lptpipe.pipeline.scene import check_scene_name, run_scene
from lptpipe.pipeline.stage import Stage
from lptpipe.pipeline.threads import available_cpus, threads_applied, threads_per_worker


def run_pipeline(
    stages: Sequence[Stage],
    scenes: Sequence[str],
    work_dir: str | Path,
    params: Mapping[str, Mapping[str, Any]],
    *,
    resources: Any = None,
    jobs: int = 1,
    from_stage: str | None = None,
    only_stage: str | None = None,
    show_progress: bool = True,
    digests: DigestCache | None = None,
    threads: int | None = None,
    executor: str = LOCAL,
    ray_address: str | None = None,
    retries: int = 1,
    shared_paths: Sequence[Path] = (),
    verbose: bool = False,
) -> RunResult:
    """Run `stages` (in order) for every scene; outputs go to <work_dir>/<scene>/<stage>.parquet.

    params: effective parameters, section -> name -> value (load_stage_defaults + apply_overrides).
    resources: handed to every stage's inputs() and run() as is; with jobs > 1 it is pickled to each
      worker once, so it must be picklable (so must the stage functions: module-level functions).
    jobs: 1 runs scenes one after the other in this process; N runs N worker processes.
    threads: torch, numba and BLAS threads per worker (in-process: for the run only); None: the CPUs this process
      may use divided by the workers, so that they do not oversubscribe them. The result records the choice.
    from_stage: rerun that stage and everything downstream of it even if up to date.
    only_stage: run only that stage (rerun), if its upstream outputs are done and current.
    verbose: a line per scene on stderr as it finishes (SceneResult.line: its stages, time and node), above the bar.
    digests: the raw-input digest memo; pass one to share it between calls (e.g. run then status).
    executor: "local" (this process, or a pool of `jobs` worker processes) or "ray" (`jobs` Ray actors, on the cluster
      at ray_address or on a Ray started here; lptpipe.pipeline.ray_executor); with Ray, a worker that dies mid-scene
      gives its scene to another up to `retries` times, and every node must see the work dir and `shared_paths`.
    Raises ConfigError for a bad call (unknown stage, missing parameter section, a parameter a stage's
    check refuses, bad scene name), before any scene runs;
    failures of scenes are reported in the result, never raised.
    """
    graph = StageGraph(stages)
    selection = graph.select(from_stage, only_stage)
    check_param_sections(graph, params)
    check_stage_params(graph.stages, params)
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be a positive integer, got {jobs!r}")
    if isinstance(scenes, str):
        raise ConfigError("scenes must be a list of scene names, not one string")
    for scene in scenes:
        check_scene_name(scene)
    duplicates = sorted(name for name, n in Counter(scenes).items() if n > 1)
    if duplicates:
        raise ConfigError(f"scenes listed more than once: {', '.join(duplicates)}")
    if executor not in EXECUTORS:
        raise ConfigError(f"unknown executor {executor!r}; known: {', '.join(EXECUTORS)}")
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise ConfigError(f"retries must be a non-negative integer, got {retries!r}")
    on_ray = executor == RAY
    workers = min(jobs, len(scenes)) if (jobs > 1 or on_ray) and len(scenes) > 1 else 1
    cpus = available_cpus()
    # On a Ray cluster the threads follow its nodes' CPUs, which the cluster tells once joined (ray_executor).
    if not (on_ray and ray_address is not None and threads is None):
        threads = threads_per_worker(workers, threads, cpus)
    if workers > 1 or on_ray:
        check_picklable(graph, resources)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    digests = digests if digests is not None else DigestCache()

    def plans() -> Iterator[ScenePlan]:
        for scene in scenes:
            yield plan_scene(graph, params, scene, resources, digests)

    results: dict[str, SceneResult] = {}
    failed = 0
    bar = tqdm(total=len(scenes), desc="scenes", unit="scene", file=sys.stderr, disable=not show_progress,
               dynamic_ncols=True)

    def collect(result: SceneResult) -> None:
        nonlocal failed
        results[result.scene] = result
        if verbose:
            bar.write(result.line(), file=sys.stderr)
        bar.update(1)
        if not result.ok:
            failed += 1
            bar.set_postfix(failed=failed)

    try:
        if on_ray:
            from lptpipe.pipeline.ray_executor import run_on_ray

            gpus = 1.0 if str(params.get("infer", {}).get("device", "cpu")).startswith("cuda") else 0.0
            workers, threads, cpus = run_on_ray(workers, graph, work_dir, selection, resources, plans(), collect,
                                       threads=threads, address=ray_address, retries=retries,
                                       shared_paths=shared_paths, num_gpus=gpus)
        elif workers == 1:
            progress = tqdm_progress if show_progress else quiet_progress
            with threads_applied(threads):
                for plan in plans():
                    collect(run_scene(graph, plan, work_dir, selection, resources, progress))
        else:
            run_in_workers(workers, graph, work_dir, selection, resources, plans(), collect, threads=threads)
    finally:
        bar.close()
    return RunResult(str(work_dir), tuple(results[s] for s in scenes), workers=workers, threads=threads, cpus=cpus)

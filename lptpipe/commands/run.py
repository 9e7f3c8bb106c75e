"""`lptpipe run`: the pipeline over a scene, a list of scenes, or a split."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from lptpipe.data.dataset import FORMAT_HELP, DatasetFormat
from lptpipe.data.tables import ALLOW_SYMLINKS_HELP
from lptpipe.errors import ConfigError
from lptpipe.paths import check_not_precious
from lptpipe.pipeline.executors import EXECUTOR_HELP, RAY_ADDRESS_HELP, RETRIES_HELP, Executor
from lptpipe.pipeline.params import METHOD_DEFAULTS_HELP
from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, VERBOSE_HELP, show_bars
from lptpipe.pipeline.threads import THREADS_HELP

if TYPE_CHECKING:
    from lptpipe.pipeline.fingerprint import DigestCache
    from lptpipe.pipeline.run_config import RunSettings


def run(
    data: Annotated[Path, typer.Option("--data", help="Dataset root: nuScenes (holds samples/, panoptic/, v1.0-*/) "
                                       "or SemanticKITTI (holds sequences/).")],
    work: Annotated[Path, typer.Option("--work", help="Work dir: per-scene Parquet intermediates and manifests.")],
    version: Annotated[str | None, typer.Option("--version", help="nuScenes table version: v1.0-mini, v1.0-trainval "
                                                "or v1.0-test (a SemanticKITTI root has none).")] = None,
    dataset_format: Annotated[DatasetFormat | None, typer.Option("--format", help=FORMAT_HELP)] = None,
    scene: Annotated[
        list[str] | None, typer.Option("--scene", help="A scene name, or a KITTI sequence (08); repeat for several. "
                                       "Excludes --split.")
    ] = None,
    split: Annotated[
        str | None, typer.Option("--split", help="An official split (nuScenes: mini_val, val, test, ...; "
                                 "SemanticKITTI: train, valid, test): all its scenes.")
    ] = None,
    backend: Annotated[
        str | None,
        typer.Option(
            "--backend",
            help="Inference backend: 'oracle' (ground truth, for ceilings) or 'model'. "
            "Default: manifests/stages.toml infer.backend.",
        ),
    ] = None,
    checkpoint: Annotated[
        Path | None,
        typer.Option(
            "--checkpoint",
            help="Model checkpoint (.safetensors) for --backend model. Default: the shipped efficientlpt-lite model.",
        ),
    ] = None,
    jobs: Annotated[int, typer.Option("--jobs", min=1, help="Scenes processed in parallel (worker processes).")] = 1,
    threads: Annotated[int | None, typer.Option("--threads", min=1, help=THREADS_HELP)] = None,
    executor: Annotated[Executor, typer.Option("--executor", help=EXECUTOR_HELP)] = Executor.local,
    ray_address: Annotated[str | None, typer.Option("--ray-address", help=RAY_ADDRESS_HELP)] = None,
    retries: Annotated[int, typer.Option("--retries", min=0, help=RETRIES_HELP)] = 1,
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a stage parameter, e.g. --set backproject.k=7 (repeatable)."),
    ] = None,
    method_defaults: Annotated[bool, typer.Option("--method-defaults", help=METHOD_DEFAULTS_HELP)] = False,
    from_stage: Annotated[
        str | None, typer.Option("--from", help="Rerun this stage and all after it, even if up to date.")
    ] = None,
    only_stage: Annotated[
        str | None, typer.Option("--only", help="Rerun only this stage (its inputs must be done and current).")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help=QUIET_HELP)] = False,
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help=VERBOSE_HELP)] = False,
    progress: Annotated[bool | None, typer.Option("--progress/--no-progress", help=PROGRESS_HELP)] = None,
    allow_symlinks_outside: Annotated[
        bool,
        typer.Option("--allow-symlinks-outside", help=f"{ALLOW_SYMLINKS_HELP} Recorded in the work dir: resume, "
                     "status, submit and eval --work read the dataset the same way."),
    ] = False,
) -> None:
    """Run accumulate, project, infer, backproject, segregate and stitch for each scene.

    Stages that are already done with the same inputs and parameters are skipped; a changed parameter
    reruns that stage and those after it. One failing scene does not stop the others: the command
    ends with a summary of what failed and why, and exits 1.

    With the model backend, the settings the checkpoint recommends for its network apply (the shipped model's:
    benchmarks/RESULTS.md) unless --method-defaults; a --set wins over both. The work dir records which.
    """
    from lptpipe.config_files import official_splits
    from lptpipe.data.dataset import open_dataset, select_scenes
    from lptpipe.inference.model_backend import check_checkpoint_option, check_label_space
    from lptpipe.pipeline.fingerprint import DigestCache
    from lptpipe.pipeline.graph import StageGraph
    from lptpipe.pipeline.run_config import RunSettings, record_settings, settings_line, with_recommended
    from lptpipe.workdir import execute
    from lptpipe_stages import STAGES

    if bool(scene) == bool(split):
        raise ConfigError("give either --scene (one or more) or --split")
    StageGraph(STAGES).select(from_stage, only_stage)  # an unknown stage fails here, before anything is recorded
    check_not_precious(work, "--work", dataset_root=data, effect="a run writes its intermediates and manifests there")
    reader = open_dataset(data, dataset_format, version, allow_symlinks_outside=allow_symlinks_outside)
    scenes = reader.split_scene_names(split) if split else select_scenes(reader, scene or [])
    if split and reader.format == DatasetFormat.nuscenes and len(scenes) < len(official_splits()[split]):
        typer.echo(f"note: {Path(data) / version} holds {len(scenes)} of the {len(official_splits()[split])} scenes "
                   f"of split {split}; running those (submit and eval take whole splits only)", err=True)
    overrides = list(set_ or [])
    if backend is not None:
        overrides.append(f"infer.backend={backend}")
    settings = RunSettings(
        dataroot=str(Path(data).resolve()),
        version=version or "",
        scenes=tuple(scenes),
        overrides=tuple(overrides),
        checkpoint=str(Path(checkpoint).resolve()) if checkpoint else None,
        jobs=jobs,
        threads=threads,
        executor=str(executor),
        ray_address=ray_address,
        allow_symlinks_outside=allow_symlinks_outside,
        dataset_format=reader.format,
    )
    settings = with_recommended(settings, STAGES, method_defaults)
    params = settings.checked_params(STAGES)  # a bad --set fails here, before anything is recorded
    lacking = [s for s in scenes if not reader.has_ground_truth(s)] if params["infer"]["backend"] == "oracle" else []
    if lacking:
        files = "labels/" if reader.format == DatasetFormat.kitti else "panoptic.json"
        shown = ", ".join(lacking[:5]) + (", ..." if len(lacking) > 5 else "")
        raise ConfigError(
            f"{reader.location}: no panoptic ground truth ({files}) for {shown}, so the oracle backend cannot run "
            f"on {split or 'these scenes'}; use --backend model"
        )
    if params["infer"]["backend"] == "model":
        check_label_space(settings.checkpoint, reader.label_space, reader.location)
    check_checkpoint_option(checkpoint, params)
    digests = DigestCache()  # the raw inputs are hashed once, for the --only check and the run
    if only_stage is not None:
        check_only_inputs(work, settings, scenes, only_stage, digests)
    notes: list[str] = []
    record_settings(work, settings, notes)
    for note in notes:
        typer.echo(f"note: {note}", err=True)
    line = settings_line(settings)
    if line and not quiet:
        typer.echo(line, err=True)
    result = execute(work, settings, jobs=jobs, threads=threads, from_stage=from_stage, only_stage=only_stage,
                     scenes=scenes, show_progress=show_bars(progress, quiet), digests=digests, retries=retries,
                     verbose=verbose and not quiet)
    typer.echo(result.summary(), err=True)
    if not result.ok:
        raise typer.Exit(1)


def check_only_inputs(work: Path, settings: RunSettings, scenes: list[str], only_stage: str,
                      digests: DigestCache) -> None:
    """ConfigError unless, with the new settings, every stage before `only_stage` is done and current in every
    scene: --only reruns that stage alone, so settings it cannot run with must not be recorded."""
    from lptpipe.pipeline.graph import StageGraph
    from lptpipe.pipeline.status import CELL_DONE, work_status
    from lptpipe.workdir import pipeline_resources
    from lptpipe_stages import STAGES

    graph = StageGraph(STAGES)
    needed = [name for name in graph.names if only_stage in graph.downstream_of(name) and name != only_stage]
    if not needed:
        return
    table = work_status(work, scenes, STAGES, settings.params(), pipeline_resources(settings), digests)
    blocked = []
    for scene in scenes:
        stage = next((name for name in needed if table.cell(scene, name).state != CELL_DONE), None)
        if stage is not None:
            blocked.append(f"{scene}: {stage} {table.cell(scene, stage).describe()}")
    if blocked:
        shown = "; ".join(blocked[:5]) + ("; ..." if len(blocked) > 5 else "")
        raise ConfigError(
            f"--only {only_stage} needs the stages before it done and current with these settings, and they are "
            f"not: {shown}; run without --only (or with --from) to rerun them; nothing was run or recorded"
        )

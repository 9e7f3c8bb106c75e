"""`lptpipe run`: the pipeline over a scene, a list of scenes, or a split."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lptpipe.errors import ConfigError


def run(
    data: Annotated[Path, typer.Option("--data", help="nuScenes dataset root (holds samples/, panoptic/, v1.0-*/).")],
    version: Annotated[str, typer.Option("--version", help="Table version: v1.0-mini, v1.0-trainval or v1.0-test.")],
    work: Annotated[Path, typer.Option("--work", help="Work dir: per-scene Parquet intermediates and manifests.")],
    scene: Annotated[
        list[str] | None, typer.Option("--scene", help="A scene name (repeat for several). Excludes --split.")
    ] = None,
    split: Annotated[
        str | None, typer.Option("--split", help="An official split (mini_val, val, test, ...): all its scenes.")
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
    set_: Annotated[
        list[str] | None,
        typer.Option("--set", help="Override a stage parameter, e.g. --set backproject.k=7 (repeatable)."),
    ] = None,
    from_stage: Annotated[
        str | None, typer.Option("--from", help="Rerun this stage and all after it, even if up to date.")
    ] = None,
    only_stage: Annotated[
        str | None, typer.Option("--only", help="Rerun only this stage (its inputs must be done and current).")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help="No progress bars.")] = False,
) -> None:
    """Run accumulate, project, infer, backproject, segregate and stitch for each scene.

    Stages that are already done with the same inputs and parameters are skipped; a changed parameter
    reruns that stage and those after it. One failing scene does not stop the others: the command
    ends with a summary of what failed and why, and exits 1.
    """
    from lptpipe.data.nuscenes import NuScenesReader
    from lptpipe.workdir import RunSettings, check_scene_names, execute, record_settings

    if bool(scene) == bool(split):
        raise ConfigError("give either --scene (one or more) or --split")
    reader = NuScenesReader(data, version)
    scenes = reader.split_scene_names(split) if split else list(dict.fromkeys(scene or []))
    check_scene_names(reader, scenes)
    overrides = list(set_ or [])
    if backend is not None:
        overrides.append(f"infer.backend={backend}")
    settings = RunSettings(
        dataroot=str(Path(data).resolve()),
        version=version,
        scenes=tuple(scenes),
        overrides=tuple(overrides),
        checkpoint=str(Path(checkpoint).resolve()) if checkpoint else None,
        jobs=jobs,
    )
    params = settings.checked_params()  # a bad --set fails here, before anything is recorded
    if params["infer"]["backend"] == "oracle" and not reader.has_panoptic:
        raise ConfigError(
            f"{Path(data) / version}: no panoptic ground truth (panoptic.json), so the oracle backend cannot run "
            f"on {split or 'these scenes'}; use --backend model"
        )
    record_settings(work, settings)
    result = execute(
        work, settings, jobs=jobs, from_stage=from_stage, only_stage=only_stage, scenes=scenes, show_progress=not quiet
    )
    typer.echo(result.summary(), err=True)
    if not result.ok:
        raise typer.Exit(1)

"""`lptpipe demo`: the whole method on the embedded default, from nothing to metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lptpipe.errors import ConfigError
from lptpipe.paths import check_folder_target
from lptpipe.pipeline.params import METHOD_DEFAULTS_HELP
from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, show_bars
from lptpipe.pipeline.threads import THREADS_HELP


def demo(
    directory: Annotated[
        Path, typer.Option("--dir", help="Where the dataset, work dir, submission and metrics go.")
    ] = Path("lptpipe-demo"),
    backend: Annotated[
        str, typer.Option("--backend", help="'model' (the shipped network, or --checkpoint) or 'oracle'.")
    ] = "model",
    checkpoint: Annotated[
        Path | None, typer.Option("--checkpoint", help="Model checkpoint; default: the shipped efficientlpt-lite.")
    ] = None,
    keyframes: Annotated[int, typer.Option("--keyframes", min=1, max=400, help="Keyframes per synthetic scene.")] = 40,
    seed: Annotated[
        int, typer.Option("--seed", min=0, help="Seed of the synthetic dataset (the shipped model never saw 0).")
    ] = 0,
    jobs: Annotated[
        int, typer.Option("--jobs", min=1, help="Scenes made (synthetic dataset) and processed in parallel.")
    ] = 2,
    threads: Annotated[int | None, typer.Option("--threads", min=1, help=THREADS_HELP)] = None,
    set_: Annotated[
        list[str] | None,
        typer.Option(
            "--set",
            help="Override a stage parameter as `lptpipe run` does, e.g. --set infer.fusion_overlap_thresh=0.3 "
            "(repeatable); the stages it changes rerun.",
        ),
    ] = None,
    method_defaults: Annotated[bool, typer.Option("--method-defaults", help=METHOD_DEFAULTS_HELP)] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help=QUIET_HELP)] = False,
    progress: Annotated[bool | None, typer.Option("--progress/--no-progress", help=PROGRESS_HELP)] = None,
) -> None:
    """Make the synthetic mini dataset if it is missing, run the pipeline on mini_val, write and validate
    the challenge submission, and print the metrics (the official devkit's numbers, computed by lptpipe).

    Everything lands under --dir: data/ (a synthetic nuScenes v1.0-mini dataset), work/ (the pipeline's
    Parquet intermediates and manifests), results/ (the submission) and metrics.json. Running it again
    reuses what is there and redoes only what changed. The model runs with the settings its checkpoint recommends,
    as `lptpipe run` does (--method-defaults: the stage defaults).
    """
    import dataclasses

    from lptpipe.commands.eval import tq_breakdown_path, write_json
    from lptpipe.data.nuscenes import NuScenesReader
    from lptpipe.data.synth import make_dataset
    from lptpipe.evaluation.evaluate import fed_evaluator
    from lptpipe.evaluation.table import render_table, render_tq_table
    from lptpipe.inference.model_backend import check_checkpoint_option
    from lptpipe.pipeline.run_config import RunSettings, record_settings, settings_line, with_recommended
    from lptpipe.submission.report import render_problems
    from lptpipe.workdir import WorkDirPredictions, execute, future_data_problem, write_submission
    from lptpipe_stages import STAGES

    data, work, results = directory / "data", directory / "work", directory / "results"
    version, split = "v1.0-mini", "mini_val"
    settings = RunSettings(
        dataroot=str(data.resolve()),
        version=version,
        scenes=(),
        overrides=(*(set_ or []), f"infer.backend={backend}"),
        checkpoint=str(checkpoint.resolve()) if checkpoint else None,
        jobs=jobs,
        threads=threads,
    )
    settings = with_recommended(settings, STAGES, method_defaults)
    params = settings.checked_params(STAGES)  # a bad --set stops the demo before any data is made or anything recorded
    check_folder_target(directory, "--dir")
    check_checkpoint_option(checkpoint, params)
    if (data / version).is_dir():
        check_reused_dataset(data, seed, keyframes)
        typer.echo(f"dataset: reusing {data}", err=True)
    else:
        typer.echo(
            f"dataset: making a synthetic {version} dataset in {data} (seed {seed}, {keyframes} keyframes)", err=True
        )
        make_dataset(data, version=version, seed=seed, keyframes=keyframes, jobs=jobs)
    reader = NuScenesReader(data, version)
    scenes = reader.whole_split_scene_names(split)  # the submission and the score need all of mini_val
    settings = dataclasses.replace(settings, scenes=tuple(scenes))
    record_settings(work, settings)
    line = settings_line(settings)
    if line and not quiet:
        typer.echo(line, err=True)
    bars = show_bars(progress, quiet)
    result = execute(work, settings, scenes=scenes, show_progress=bars)
    typer.echo(result.summary(), err=True)
    if not result.ok:
        raise typer.Exit(1)

    _, problems = write_submission(work, reader, scenes, results, split, "tracking")
    if problems:
        typer.echo(render_problems(problems, results, split), err=True)
        typer.echo(f"nothing was written: {results} is as it was", err=True)
        raise typer.Exit(1)
    future = future_data_problem(work, scenes)
    keyframes_written = sum(len(reader.scene(s)) for s in scenes)
    if future:
        typer.echo(f"submission: {results} is in the challenge layout ({keyframes_written} keyframes) but not "
                   f"admissible: {future}", err=True)
    else:
        typer.echo(f"submission: {results} is valid ({keyframes_written} keyframes)", err=True)

    evaluator = fed_evaluator(reader, split, WorkDirPredictions(work, reader, scenes), task="tracking", progress=bars)
    metrics, by_class = evaluator.result(), evaluator.tq_by_class()
    write_json(directory / "metrics.json", metrics)
    write_json(tq_breakdown_path(directory / "metrics.json"), by_class)
    typer.echo(render_table(metrics, title=f"lptpipe demo: {backend} backend on synthetic {split} ({directory})"))
    typer.echo(f"metrics written to {directory / 'metrics.json'}")
    typer.echo("")
    typer.echo(render_tq_table(by_class))


def check_reused_dataset(data: Path, seed: int, keyframes: int) -> None:
    """ConfigError unless the dataset already in the demo's folder is the one --seed and --keyframes ask for (its
    lptpipe_synth.json says how it was made): a demo must not print another world's metrics for these options."""
    import json

    from lptpipe.data.synth import MARKER

    try:
        made = json.loads((data / MARKER).read_text())
    except (OSError, ValueError):
        raise ConfigError(f"{data}: holds a dataset that lptpipe synth did not record ({MARKER} missing or "
                          f"unreadable); give the demo another --dir") from None
    asked = {"seed": seed, "keyframes": keyframes}
    differ = {key: made.get(key) for key, value in asked.items() if made.get(key) != value}
    if differ:
        shown = ", ".join(f"--{key} {made.get(key)}" for key in differ)
        raise ConfigError(f"{data}: holds the dataset of {shown}, not the one asked for; give another --dir, or "
                          f"delete {data} to make the new one there")

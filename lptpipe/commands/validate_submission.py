"""`lptpipe validate-submission`: check a results folder against the challenge format."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from lptpipe.data.tables import ALLOW_SYMLINKS_HELP
from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, show_bars

_RESULTS_HELP = "The results folder (holds panoptic/<split>/ and <split>/submission.json)."
_DATA_HELP = "nuScenes dataset root; its tables say which keyframes are expected."
_VERSION_HELP = "Dataset version: v1.0-trainval, v1.0-mini or v1.0-test."
_SPLIT_HELP = "Official split of the submission: val, test, mini_val, ..."
_TASK_HELP = "tracking or segmentation: also check that submission.json names this task."


def validate_submission(
    results: Annotated[Path, typer.Argument(help=_RESULTS_HELP)],
    data: Annotated[Path, typer.Option("--data", help=_DATA_HELP)],
    version: Annotated[str, typer.Option("--version", help=_VERSION_HELP)] = "v1.0-trainval",
    split: Annotated[str, typer.Option("--split", help=_SPLIT_HELP)] = "val",
    task: Annotated[str | None, typer.Option("--task", help=_TASK_HELP)] = None,
    allow_symlinks_outside: Annotated[
        bool, typer.Option("--allow-symlinks-outside", help=ALLOW_SYMLINKS_HELP)
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help=QUIET_HELP)] = False,
    progress: Annotated[bool | None, typer.Option("--progress/--no-progress", help=PROGRESS_HELP)] = None,
) -> None:
    """Check a Panoptic nuScenes submission and print every problem at once.

    Every LIDAR_TOP keyframe of the split's scenes must have one
    <token>_panoptic.npz holding a 1-D uint16 'data' array, one label per
    point of the scan: class * 1000 + instance, class 0..16, instance 0 on
    void and stuff. Nothing else may be in panoptic/<split>/ (other splits' folders
    beside it are left alone), and <split>/submission.json must name the task and
    the sensors used. Exits 1 when anything is wrong.
    """
    from tqdm import tqdm

    from lptpipe.data.nuscenes import NuScenesReader
    from lptpipe.submission.report import render_problems
    from lptpipe.submission.validator import expected_keyframes
    from lptpipe.submission.validator import validate_submission as validate

    reader = NuScenesReader(data, version, allow_symlinks_outside=allow_symlinks_outside)
    bar = None
    if show_bars(progress, quiet):
        def bar(keyframes: list) -> tqdm:
            return tqdm(keyframes, desc=f"validate {split}", unit="keyframe", file=sys.stderr, dynamic_ncols=True)
    problems = validate(results, reader, split, task=task, progress=bar)
    if not problems:
        keyframes = expected_keyframes(reader, split)
        scenes = len({k.scene for k in keyframes})
        typer.echo(f"submission valid: {len(keyframes)} keyframes of {scenes} scenes ({split}, {results})")
        return

    typer.echo(render_problems(problems, results, split))
    raise typer.Exit(code=1)

"""`lptpipe validate-submission`: check a results folder against the challenge format."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from lptpipe.data.dataset import FORMAT_HELP, DatasetFormat
from lptpipe.data.tables import ALLOW_SYMLINKS_HELP
from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, show_bars

_RESULTS_HELP = ("The results folder (nuScenes: holds panoptic/<split>/ and <split>/submission.json; SemanticKITTI: "
                 "sequences/NN/predictions/).")
_DATA_HELP = "Dataset root, nuScenes or SemanticKITTI; it says which scans are expected."
_VERSION_HELP = "nuScenes dataset version: v1.0-trainval, v1.0-mini or v1.0-test."
_SPLIT_HELP = ("Official split of the submission: nuScenes val, test, mini_val, ... (default val); SemanticKITTI "
               "test, valid (default valid).")
_TASK_HELP = "tracking or segmentation: also check that submission.json names this task."


def validate_submission(
    results: Annotated[Path, typer.Argument(help=_RESULTS_HELP)],
    data: Annotated[Path, typer.Option("--data", help=_DATA_HELP)],
    version: Annotated[str, typer.Option("--version", help=_VERSION_HELP)] = "v1.0-trainval",
    dataset_format: Annotated[DatasetFormat | None, typer.Option("--format", help=FORMAT_HELP)] = None,
    split: Annotated[str | None, typer.Option("--split", help=_SPLIT_HELP)] = None,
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

    For SemanticKITTI (a --data that holds sequences/, or --format kitti): every scan of the split's sequences must
    have its sequences/NN/predictions/NNNNNN.label, 4 bytes a point, raw ids the label map writes, instance 0 on
    stuff, one class per instance id within a sequence (lptpipe/submission/kitti.py).
    """
    from tqdm import tqdm

    from lptpipe.data.dataset import detect_format
    from lptpipe.data.nuscenes import NuScenesReader
    from lptpipe.submission.report import render_problems
    from lptpipe.submission.validator import expected_keyframes
    from lptpipe.submission.validator import validate_submission as validate

    if (dataset_format or detect_format(data)) == DatasetFormat.kitti:
        from lptpipe.data.kitti_dataset import KittiDataset
        from lptpipe.submission.kitti import validate_kitti_submission

        split = split or "valid"
        kitti = KittiDataset(data, allow_symlinks_outside=allow_symlinks_outside)
        sequences = kitti.whole_split_scene_names(split)
        problems = validate_kitti_submission(results, kitti.reader, sequences, kitti.label_map)
        if problems:
            typer.echo(render_problems(problems, results, split))
            raise typer.Exit(code=1)
        scans = sum(len(kitti.sequence(name)) for name in sequences)
        typer.echo(f"submission valid: {scans} scans of {len(sequences)} sequence(s) ({split}, {results})")
        return
    split = split or "val"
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

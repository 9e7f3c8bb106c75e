"""`lptpipe submit`: the challenge submission of a split from a finished work dir, validated."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from lptpipe.data.dataset import DatasetFormat
from lptpipe.errors import ConfigError
from lptpipe.paths import check_not_precious
from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, show_bars

if TYPE_CHECKING:
    from lptpipe.data.dataset import Dataset
    from lptpipe.pipeline.run_config import RunSettings


def submit(
    work: Annotated[Path, typer.Option("--work", help="Work dir of a finished `lptpipe run`.")],
    split: Annotated[str, typer.Option("--split", help="Official split to submit (nuScenes test, val, mini_val, ...; "
                                       "SemanticKITTI test, valid).")],
    out: Annotated[Path, typer.Option("--out", help="Results folder to write (nuScenes: panoptic/<split>/, <split>/; "
                                      "SemanticKITTI: sequences/NN/predictions/).")],
    task: Annotated[str, typer.Option("--task", help="tracking or segmentation.")] = "tracking",
    meta: Annotated[
        list[str] | None,
        typer.Option(
            "--meta",
            help="submission.json flag, e.g. --meta use_map=true (repeatable). "
            "Defaults: use_lidar=true, the others false.",
        ),
    ] = None,
    allow_future_data: Annotated[
        bool,
        typer.Option(
            "--allow-future-data",
            help="Write it even where the run read later scans (stitch.later_view_vote): for offline use, "
            "not for the challenge, which forbids future data.",
        ),
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", help=QUIET_HELP)] = False,
    progress: Annotated[bool | None, typer.Option("--progress/--no-progress", help=PROGRESS_HELP)] = None,
) -> None:
    """Write <out>/panoptic/<split>/<lidar_token>_panoptic.npz for every keyframe of the split and
    <out>/<split>/submission.json, then validate the folder as the server and the devkit would.

    Every scene of the split must be done in the work dir with its recorded settings (what `lptpipe status`
    calls done, not stale). The submission is written and validated aside and then replaces the split's
    earlier one in <out> whole, so the folder holds exactly one run; if anything fails, <out> is left as it was.
    A run whose labels read later scans (stitch.later_view_vote) is refused unless --allow-future-data:
    the challenge forbids future data in both of its lidar tracks.

    For a SemanticKITTI run it writes the 4D panoptic benchmark's layout instead, <out>/sequences/NN/predictions/
    NNNNNN.label (raw ids through the label map, instance ids unique over each sequence), validated aside and
    moved in place sequence by sequence; --task and --meta do not apply.
    """
    import sys

    from tqdm import tqdm

    from lptpipe.pipeline.run_config import load_settings
    from lptpipe.submission.layout import check_task, parse_meta_overrides, submission_meta
    from lptpipe.submission.report import render_problems
    from lptpipe.workdir import write_submission

    errors, flags = [], {}
    for check in (lambda: check_task(task), lambda: flags.update(parse_meta_overrides(meta or []))):
        try:
            check()
        except ConfigError as e:  # every bad argument at once, not one per attempt
            errors.append(str(e))
    if not errors:
        try:
            submission_meta(task, flags)  # what the flags say together, before anything is read or written
        except ConfigError as e:
            errors.append(str(e))
    if errors:
        raise ConfigError("; ".join(errors))
    settings = load_settings(work)
    check_not_precious(out, "--out", dataset_root=Path(settings.dataroot), work_dir=work,
                       effect="a submission replaces its split's folders there whole")
    if settings.dataset_format == DatasetFormat.kitti:
        if meta:
            raise ConfigError("--meta sets nuScenes' submission.json flags; a SemanticKITTI submission has none")
        submit_kitti(work, settings, split, out, allow_future_data)
        return
    reader, scenes = submittable_scenes(work, settings, split, allow_future_data)
    keyframes = sum(len(reader.scene(name).keyframes) for name in scenes)

    def bar(labels: Iterator) -> tqdm:
        return tqdm(labels, total=keyframes, desc=f"submit {split}", unit="keyframe", file=sys.stderr, leave=False,
                    dynamic_ncols=True, disable=not show_bars(progress, quiet))

    written, problems = write_submission(work, reader, scenes, out, split, task, flags, progress=bar)
    if written.stale:
        typer.echo(
            f"removed {len(written.stale)} file(s) of an earlier submission that this one does not have", err=True
        )
    if problems:
        typer.echo(render_problems(problems, out, split), err=True)
        typer.echo(f"nothing was written: {out} is as it was", err=True)
        raise typer.Exit(1)
    typer.echo(f"submission written and valid: {written.files} keyframes of {len(scenes)} scenes in {out} ({task})")


def submit_kitti(work: Path, settings: RunSettings, split: str, out: Path, allow_future_data: bool) -> None:
    """`lptpipe submit` of a SemanticKITTI run: every sequence of the split, finished, written and validated."""
    from lptpipe.submission.kitti import install_kitti_submission
    from lptpipe.submission.report import render_problems
    from lptpipe.workdir import kitti_labels

    reader, sequences = submittable_scenes(work, settings, split, allow_future_data)
    files, problems = install_kitti_submission(kitti_labels(work, reader), reader.reader, sequences, out,
                                               reader.label_map)
    if problems:
        typer.echo(render_problems(problems, out, split), err=True)
        typer.echo(f"nothing was written: {out} is as it was", err=True)
        raise typer.Exit(1)
    typer.echo(f"submission written and valid: {files} scans of {len(sequences)} sequence(s) in {out}")


def submittable_scenes(work: Path, settings: RunSettings, split: str, allow_future_data: bool) -> tuple[Dataset,
                                                                                                    list[str]]:
    """(the run's dataset, every scene of the split), or the error that stops the submission: a scene never run
    or not finished here, or labels that read later scans without --allow-future-data (a warning with it)."""
    from lptpipe.workdir import IncompleteRunError, describe_unfinished, future_data_problem, unfinished_scenes

    reader = settings.reader()
    scenes = reader.whole_split_scene_names(split)
    not_run = [s for s in scenes if s not in settings.scenes]
    if not_run:
        raise ConfigError(
            f"{work}: {len(not_run)} scene(s) of {split} were never run here: {', '.join(not_run)}; "
            f"run them with `lptpipe run --work {work} --split {split} ...`"
        )
    unfinished = unfinished_scenes(work, scenes, settings)
    if unfinished:
        raise IncompleteRunError(describe_unfinished(work, unfinished, split))
    future = future_data_problem(work, scenes)
    if future and not allow_future_data:
        raise ConfigError(future + ", or pass --allow-future-data for offline use")
    if future:
        typer.echo(f"warning: {future}", err=True)
    return reader, scenes

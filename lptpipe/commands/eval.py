"""`lptpipe eval`: score a submission folder on a split, with the official devkit's metrics."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lptpipe.data.tables import ALLOW_SYMLINKS_HELP
from lptpipe.errors import ConfigError, LptpipeError
from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, show_bars

_DATA_HELP = "With --results: nuScenes dataset root (holds <version>/ tables and panoptic/<version>/ ground truth)."
_VERSION_HELP = "With --results: dataset version, v1.0-trainval or v1.0-mini (v1.0-test has no ground truth)."
_SPLIT_HELP = "Official split to score: val, mini_val, train, ... Every keyframe of every scene is scored."
_RESULTS_HELP = "Results folder: panoptic/<split>/<token>_panoptic.npz and <split>/submission.json."
_TASK_HELP = ("tracking or segmentation. The task scored is the one submission.json names, as in the devkit "
              "and on the server; give --task to insist on one: a submission.json naming another is then an error.")
_MIN_POINTS_HELP = ("Instances with fewer points are no FP/FN in PQ (and need more than this many for LSTQ and TQ). "
                    "15, the devkit's default and the challenge's value.")
_OUT_HELP = ("Where to write the metrics JSON (the devkit's <task>-result.json structure). "
             "Default with --work: <work>/metrics-<split>-<task>.json.")
_WORK_HELP = "A pipeline work dir (lptpipe run): score its finished labels directly, without a submission."


class InvalidSubmissionError(LptpipeError):
    """The submission cannot be scored; the message lists every problem the validator found."""

    def __init__(self, results: Path, problems: list) -> None:
        self.problems = problems
        files = len({p.path for p in problems})
        lines = [f"submission in {results} cannot be scored: {len(problems)} problem(s) in {files} file(s)"]
        for p in problems:
            try:
                shown = p.path.relative_to(results)
            except ValueError:
                shown = p.path
            lines.append(f"  {shown}: {p.message}")
        super().__init__("\n".join(lines))


def eval_command(
    results: Annotated[Path | None, typer.Option("--results", help=_RESULTS_HELP)] = None,
    work: Annotated[Path | None, typer.Option("--work", help=_WORK_HELP)] = None,
    data: Annotated[Path | None, typer.Option("--data", help=_DATA_HELP)] = None,
    version: Annotated[str | None, typer.Option("--version", help=_VERSION_HELP)] = None,
    split: Annotated[str, typer.Option("--split", help=_SPLIT_HELP)] = "val",
    task: Annotated[str | None, typer.Option("--task", help=_TASK_HELP)] = None,
    min_inst_points: Annotated[int, typer.Option("--min-inst-points", min=0, help=_MIN_POINTS_HELP)] = 15,
    out: Annotated[Path | None, typer.Option("--out", help=_OUT_HELP)] = None,
    progress: Annotated[bool | None, typer.Option("--progress/--no-progress", help=PROGRESS_HELP)] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help=QUIET_HELP)] = False,
    allow_symlinks_outside: Annotated[
        bool, typer.Option("--allow-symlinks-outside", help=f"With --results: {ALLOW_SYMLINKS_HELP} With --work: "
                           "the run's choice holds (lptpipe run records it).")
    ] = False,
) -> None:
    """Score a Panoptic nuScenes submission, or a pipeline run, exactly as the official devkit does, and faster.

    The numbers and the JSON layout are those of nuscenes-devkit 1.2.0 (python -m
    nuscenes.eval.panoptic.evaluate): "segmentation" with PQ, SQ, RQ, mIoU, PQ-dagger and per-class
    PQ/SQ/RQ/IoU, and for tracking also "tracking" with PAT, PQ, TQ, PTQ, sPTQ, LSTQ, S_assoc, MOTSA,
    sMOTSA, MOTSP, PTQ-dagger and per-class PTQ/sPTQ/IoU.

    With --results (and --data, --version, --out) a submission folder is checked as a whole first
    (`lptpipe validate-submission`); if anything is wrong, every problem is listed and nothing is
    scored (exit 2). With --work the labels of a finished `lptpipe run` are scored directly, without
    writing a submission; the dataset is the one the run used. Writes the metrics JSON and prints a
    per-class table in percent. For tracking it also prints and writes (<out stem>.tq-by-class.json)
    what the devkit does not: TQ per thing class with its tracks, the share of their frames matched, and
    the TQ those matches would give if perfectly associated, which tells detection losses from tracking ones.
    """
    import json

    from lptpipe.data.nuscenes import NuScenesReader
    from lptpipe.evaluation.evaluate import fed_evaluator
    from lptpipe.evaluation.sources import SubmissionFolder
    from lptpipe.evaluation.table import render_table, render_tq_table
    from lptpipe.submission.layout import check_task, submission_json_path
    from lptpipe.submission.validator import validate_submission

    if task is not None:
        check_task(task)
    if (results is None) == (work is None):
        raise ConfigError("give either --results (a submission folder) or --work (a pipeline work dir)")
    if results is not None:
        if data is None or version is None or out is None:
            raise ConfigError("--results needs --data, --version and --out")
        reader = NuScenesReader(data, version, allow_symlinks_outside=allow_symlinks_outside)
        problems = validate_submission(results, reader, split, task=task)
        if problems:
            raise InvalidSubmissionError(results, problems)
        # The validator has checked that submission.json exists and names a valid task.
        with open(submission_json_path(results, split)) as f:
            scored_task = json.load(f)["meta"]["task"]
        check_output_paths(out, scored_task)
        predictions = SubmissionFolder(results, split)
        source = str(results)
    else:
        from lptpipe.pipeline.run_config import load_settings
        from lptpipe.workdir import WorkDirPredictions, future_data_problem

        if data is not None or version is not None:
            raise ConfigError("--work scores the dataset its run used: leave out --data and --version")
        settings = load_settings(work)
        if allow_symlinks_outside and not settings.allow_symlinks_outside:
            raise ConfigError(f"--work scores the dataset as its run read it, and the run of {work} did not allow "
                              f"symbolic links out of the dataset root: rerun `lptpipe run --work {work} ... "
                              f"--allow-symlinks-outside` to record it (what is current is not rerun)")
        reader = settings.reader()
        version = settings.version
        scenes = reader.whole_split_scene_names(split)
        not_run = [s for s in scenes if s not in settings.scenes]
        if not_run:
            raise ConfigError(f"{work}: {len(not_run)} scene(s) of {split} were never run here: {', '.join(not_run)}")
        scored_task = task or "tracking"
        out = out if out is not None else Path(work) / f"metrics-{split}-{scored_task}.json"
        check_output_paths(out, scored_task)  # before the status check hashes the raw inputs
        predictions = WorkDirPredictions(work, reader, scenes)
        future = future_data_problem(work, scenes)
        if future:
            typer.echo(f"note: offline figures. {future}", err=True)
        source = str(work)

    evaluator = fed_evaluator(reader, split, predictions, task=scored_task, min_inst_points=min_inst_points,
                              progress=show_bars(progress, quiet))
    metrics = evaluator.result()
    write_json(out, metrics)
    typer.echo(render_table(metrics, title=f"Panoptic nuScenes {scored_task}, {version} {split}, "
                                          f"min_inst_points {min_inst_points}: {source}"))
    typer.echo(f"metrics written to {out}")
    if scored_task == "tracking":
        by_class = evaluator.tq_by_class()
        breakdown = tq_breakdown_path(out)
        write_json(breakdown, by_class)
        typer.echo("")
        typer.echo(render_tq_table(by_class))
        typer.echo(f"TQ breakdown written to {breakdown}")


def tq_breakdown_path(metrics_json: Path) -> Path:
    """Beside the devkit-shaped metrics JSON, which must keep the devkit's keys and nothing else."""
    return metrics_json.with_name(f"{metrics_json.stem}.tq-by-class.json")


def check_output_paths(out: Path, task: str) -> None:
    """ConfigError unless the metrics file (and, for tracking, the TQ breakdown beside it) can be written: checked
    before scoring, which takes minutes on a split."""
    from lptpipe.paths import check_file_target

    for path in (out, tq_breakdown_path(out)) if task == "tracking" else (out,):
        check_file_target(path, "--out", f"the metrics file to write, e.g. {path / 'metrics.json'}")


def write_json(path: Path, content: dict) -> None:
    """`content` as indented JSON at `path` (parents made), atomically: a reader never sees half a file."""
    import json

    from lptpipe.atomic import atomic_write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(content, indent=2))

"""`lptpipe eval`: score a submission folder on a split, with the official devkit's metrics."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from lptpipe.data.dataset import FORMAT_HELP, DatasetFormat
from lptpipe.data.tables import ALLOW_SYMLINKS_HELP
from lptpipe.errors import ConfigError, LptpipeError
from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, show_bars

_DATA_HELP = ("With --results: the dataset root, nuScenes (holds <version>/ tables and panoptic/<version>/ ground "
              "truth) or SemanticKITTI (holds sequences/NN/labels/).")
_VERSION_HELP = ("With --results on nuScenes: dataset version, v1.0-trainval or v1.0-mini (v1.0-test has no "
                 "ground truth).")
_SPLIT_HELP = ("Official split to score: nuScenes val, mini_val, train, ... (default val); SemanticKITTI valid "
               "or train (default valid). Every keyframe of every scene is scored.")
_RESULTS_HELP = ("Results folder: nuScenes panoptic/<split>/<token>_panoptic.npz and <split>/submission.json; "
                 "SemanticKITTI sequences/NN/predictions/NNNNNN.label.")
_TASK_HELP = ("tracking or segmentation. The task scored is the one submission.json names, as in the devkit "
              "and on the server; give --task to insist on one: a submission.json naming another is then an error.")
_MIN_POINTS_HELP = ("nuScenes: instances with fewer points are no FP/FN in PQ (and need more than this many for LSTQ "
                    "and TQ); default 15, the devkit's and the challenge's value. SemanticKITTI: a ground-truth tube's "
                    "points count in a scan where it has more than this many there; default 50, the benchmark's.")
_OUT_HELP = ("Where to write the metrics JSON (the devkit's <task>-result.json structure). "
             "Default with --work: <work>/metrics-<split>-<task>.json.")
_WORK_HELP = "A pipeline work dir (lptpipe run): score its finished labels directly, without a submission."


if TYPE_CHECKING:
    from lptpipe.data.kitti_dataset import KittiDataset
    from lptpipe.evaluation.kitti_scores import SequenceLabels
    from lptpipe.pipeline.run_config import RunSettings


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
    dataset_format: Annotated[DatasetFormat | None, typer.Option("--format", help=FORMAT_HELP)] = None,
    split: Annotated[str | None, typer.Option("--split", help=_SPLIT_HELP)] = None,
    task: Annotated[str | None, typer.Option("--task", help=_TASK_HELP)] = None,
    min_inst_points: Annotated[int | None, typer.Option("--min-inst-points", min=0, help=_MIN_POINTS_HELP)] = None,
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

    On SemanticKITTI (a --work of a KITTI run, or --results with a KITTI --data) it computes the 4D panoptic
    benchmark's metrics instead: LSTQ, S_assoc, S_cls and the IoU and association per class.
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
        from lptpipe.data.dataset import detect_format

        if data is not None and (dataset_format or detect_format(data)) == DatasetFormat.kitti:
            if out is None:
                raise ConfigError("--results needs --data and --out")
            eval_kitti_results(results, data, split, min_inst_points, out, allow_symlinks_outside,
                               show_bars(progress, quiet))
            return
        if data is None or version is None or out is None:
            raise ConfigError("--results needs --data, --version and --out")
        split = split or "val"
        min_inst_points = 15 if min_inst_points is None else min_inst_points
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
        if settings.dataset_format == DatasetFormat.kitti:
            eval_kitti_work(work, settings, split, min_inst_points, out, show_bars(progress, quiet))
            return
        split = split or "val"
        min_inst_points = 15 if min_inst_points is None else min_inst_points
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


def eval_kitti_work(work: Path, settings: RunSettings, split: str | None, min_points: int | None, out: Path | None,
                    progress: bool) -> None:
    """`lptpipe eval --work` of a SemanticKITTI run: the finished labels of the split's sequences, scored."""
    from lptpipe.workdir import IncompleteRunError, describe_unfinished, kitti_labels, unfinished_scenes

    split = split or "valid"
    reader = settings.reader()
    sequences = reader.whole_split_scene_names(split)
    not_run = [s for s in sequences if s not in settings.scenes]
    if not_run:
        raise ConfigError(f"{work}: {len(not_run)} sequence(s) of {split} were never run here: {', '.join(not_run)}")
    out = out if out is not None else Path(work) / f"metrics-{split}-4dpanoptic.json"
    check_output_paths(out, "4dpanoptic")
    unfinished = unfinished_scenes(work, sequences, settings)
    if unfinished:
        raise IncompleteRunError(describe_unfinished(work, unfinished, f"the {len(sequences)} scored"))
    _score_kitti(reader, sequences, kitti_labels(work, reader), split, min_points, out, str(work), progress)


def eval_kitti_results(results: Path, data: Path, split: str | None, min_points: int | None, out: Path,
                       allow_symlinks_outside: bool, progress: bool) -> None:
    """`lptpipe eval --results` of a SemanticKITTI submission folder: validated whole, then scored."""
    from lptpipe.data.kitti_dataset import KittiDataset
    from lptpipe.evaluation.kitti_scores import submission_labels
    from lptpipe.submission.kitti import validate_kitti_submission

    split = split or "valid"
    reader = KittiDataset(data, allow_symlinks_outside=allow_symlinks_outside)
    sequences = reader.whole_split_scene_names(split)
    problems = validate_kitti_submission(results, reader.reader, sequences, reader.label_map)
    if problems:
        raise InvalidSubmissionError(results, problems)
    check_output_paths(out, "4dpanoptic")
    _score_kitti(reader, sequences, submission_labels(results, reader), split, min_points, out, str(results),
                 progress)


def _score_kitti(reader: KittiDataset, sequences: list[str], labels: SequenceLabels, split: str,
                 min_points: int | None, out: Path, source: str, progress: bool) -> None:
    import sys

    from tqdm import tqdm

    from lptpipe.evaluation.kitti_scores import metrics_json, render_kitti_table, score_sequences

    min_points = 50 if min_points is None else min_points
    scans = sum(len(reader.sequence(name)) for name in sequences)
    bar = tqdm(total=scans, desc=f"eval {split}", unit="scan", file=sys.stderr, leave=False, dynamic_ncols=True,
               disable=not progress)

    def counted(frames: Iterable) -> Iterator:
        for frame in frames:
            yield frame
            bar.update()

    with bar:
        result = score_sequences(reader, sequences, labels, min_points=min_points, progress=counted)
    metrics = metrics_json(result, reader, sequences, min_points)
    write_json(out, metrics)
    typer.echo(render_kitti_table(metrics, title=f"SemanticKITTI 4D panoptic, {split} ({', '.join(sequences)}), "
                                                 f"min_inst_points {min_points}: {source}"))
    typer.echo(f"metrics written to {out}")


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

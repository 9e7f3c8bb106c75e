"""`lptpipe render`: bird's-eye-view frames and videos of a finished work dir's tracks, or its range images."""

from __future__ import annotations

import enum
import os
import sys
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from lptpipe.errors import ConfigError
from lptpipe.paths import check_folder_target, check_not_precious
from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, show_bars

if TYPE_CHECKING:
    import numpy as np

    from lptpipe.data.dataset import Dataset
    from lptpipe.data.nuscenes import Scan
    from lptpipe.label_space import LabelSpace
    from lptpipe.render.frames import FrameData

PANEL_PIXELS = 576  # side of one bird's-eye panel; three side by side fit a 1920-pixel screen


class Compare(enum.StrEnum):
    gt = "gt"
    none = "none"


class Video(enum.StrEnum):
    mp4 = "mp4"
    gif = "gif"
    none = "none"


class View(enum.StrEnum):
    bev = "bev"
    range = "range"


def parse_frames(text: str | None, count: int, scene: str) -> range:
    """The keyframes `--frames a:b` selects (a included, b not, either may be left out) of a scene of `count`."""
    if text is None:
        return range(count)
    start, sep, stop = text.partition(":")
    try:
        a = int(start) if start.strip() else 0
        b = int(stop) if stop.strip() else count
    except ValueError:
        a = b = -1
    if not sep or a < 0 or b < 0:
        raise ConfigError(f"--frames '{text}': give a:b, keyframe indices from 0 (a included, b not), e.g. 0:10")
    if a >= min(b, count):
        raise ConfigError(f"--frames '{text}': selects no keyframe of {scene}, which has {count} (0 to {count - 1})")
    return range(a, min(b, count))


def render(
    work: Annotated[Path, typer.Option("--work", help="Work dir of a finished `lptpipe run`.")],
    out: Annotated[Path, typer.Option("--out", help="Folder to write <scene>/<frame>.png and the videos into.")],
    scene: Annotated[
        list[str] | None, typer.Option("--scene", help="A scene of the run (repeat for several). Excludes --split.")
    ] = None,
    split: Annotated[str | None, typer.Option("--split", help="An official split: its scenes of the run.")] = None,
    range_m: Annotated[
        float, typer.Option("--range", min=1.0, help="Metres from the ego to the edge of the view.")
    ] = 50.0,
    frames: Annotated[
        str | None, typer.Option("--frames", help="Keyframes a:b only (a included, b not, from 0), e.g. 0:10.")
    ] = None,
    compare: Annotated[
        Compare | None,
        typer.Option("--compare", help="gt: ground truth, prediction and errors side by side; none: the "
                     "prediction only. Default: gt for each scene with ground truth (nuScenes' panoptic labels, "
                     "SemanticKITTI's label files)."),
    ] = None,
    video: Annotated[
        Video | None,
        typer.Option("--video", help="One video per scene of its frames (mp4 needs the optional extra: "
                     "`pip install -e '.\\[video]'`; gif only Pillow). Default: mp4 where the extra is installed, "
                     "gif otherwise."),
    ] = None,
    fps: Annotated[
        float | None,
        typer.Option("--fps", min=0.1, max=60.0, help="Frames per second of the video. Default: the dataset's "
                     "keyframe rate, 2 for nuScenes, 10 for SemanticKITTI (every scan)."),
    ] = None,
    view: Annotated[
        View, typer.Option("--view", help="bev: bird's-eye frames of the labels; range: per triplet the "
                           "network's 5 input channels and its panoptic output (from the project and infer outputs).")
    ] = View.bev,
    data: Annotated[
        Path | None, typer.Option("--data", help="Dataset root to read in place of the run's (moved since).")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", help=QUIET_HELP)] = False,
    progress: Annotated[bool | None, typer.Option("--progress/--no-progress", help=PROGRESS_HELP)] = None,
) -> None:
    """Draw each keyframe of the scenes as <out>/<scene>/<frame>.png (frame 000, 001, ...) and each scene's frames
    as one video, <out>/<scene>.mp4 or .gif.

    A frame is the scan in bird's-eye view around the ego, heading up: with ground truth, the ground truth, the
    prediction (each track in the colour of the ground-truth instance it mostly covers: a track that keeps its
    colour follows one object) and the frame's errors (identity switches, missed instances, false positives,
    points of a wrong class; counts in the title); without, the prediction in one colour per track. --view range
    draws the range images instead, as <out>/<scene>/range-<frame>.png and <out>/<scene>-range.mp4.

    Every scene must be finished in the work dir (`lptpipe status` calls it done); every file is written whole
    or not at all.
    """
    from dataclasses import replace

    from lptpipe.data.dataset import select_scenes
    from lptpipe.pipeline.run_config import load_settings
    from lptpipe.render.video import check_video_support, keyframe_rate, mp4_supported
    from lptpipe.workdir import IncompleteRunError, describe_unfinished, unfinished_scenes

    if bool(scene) == bool(split):
        raise ConfigError("give either --scene (one or more) or --split")
    settings = load_settings(work)
    if data is not None:
        settings = replace(settings, dataroot=str(Path(data).resolve()))
    check_folder_target(out, "--out")
    check_not_precious(out, "--out", dataset_root=Path(settings.dataroot), work_dir=work,
                       effect="render writes its frames and videos there")
    reader = settings.reader()
    if split:
        of_split = reader.split_scene_names(split)
        scenes = [s for s in of_split if s in settings.scenes]
        if not scenes:
            raise ConfigError(f"{work}: no scene of {split} was run here; run them with `lptpipe run --work "
                              f"{work} --split {split} ...`")
        if len(scenes) < len(of_split):
            typer.echo(f"note: {len(scenes)} of the {len(of_split)} scenes of {split} were run in {work}; "
                       f"rendering those", err=True)
    else:
        scenes = list(dict.fromkeys(scene or []))
    scenes = select_scenes(reader, scenes)
    not_run = [s for s in scenes if s not in settings.scenes]
    if not_run:
        raise ConfigError(f"{work}: scene(s) {', '.join(not_run)} were never run here (it holds "
                          f"{', '.join(settings.scenes)})")
    unfinished = unfinished_scenes(work, scenes, settings)
    if unfinished:
        raise IncompleteRunError(describe_unfinished(work, unfinished, f"the {len(scenes)} to render"))
    with_gt = compared_scenes(reader, scenes, compare)
    if fps is None:
        fps = keyframe_rate(settings.dataset_format)
    if video is None:
        video = Video.mp4 if mp4_supported() else Video.gif
        if video is Video.gif:
            typer.echo("note: writing GIF videos; mp4 needs the optional extra (`pip install -e '.[video]'`)",
                       err=True)
    check_video_support(video.value)
    selected = {name: parse_frames(frames, len(reader.scene(name).keyframes), name) for name in scenes}
    if view is View.range:
        for name in scenes:
            check_range_inputs(work, name, len(reader.scene(name).keyframes))
    make_output_folder(out)

    from tqdm import tqdm

    total = sum(len(r) for r in selected.values())
    bar = tqdm(total=total, desc="render", unit="frame", file=sys.stderr, leave=False, dynamic_ncols=True,
               disable=not show_bars(progress, quiet))
    videos = []
    with bar:
        for name in scenes:
            if view is View.bev:
                images = bev_frames(work, reader, name, selected[name], range_m, with_gt[name], out)
                stem = name
            else:
                images = range_frames(work, name, selected[name], out, reader.label_space)
                stem = f"{name}-range"
            images = _counted(images, bar)
            if video is Video.none:
                for _ in images:
                    pass
            else:
                from lptpipe.render.video import write_video

                path = out / f"{stem}.{video.value}"
                write_video(path, images, fps, video.value)
                videos.append(path)
    shown = f"; videos: {', '.join(str(v) for v in videos)}" if videos else ""
    typer.echo(f"rendered {total} frame(s) of {len(scenes)} scene(s) into {out}{shown}")


def compared_scenes(reader: Dataset, scenes: Sequence[str], compare: Compare | None) -> dict[str, bool]:
    """Per scene, whether its frames are drawn against the ground truth: with --compare gt every scene, refused
    (ConfigError) where one has none; with none, no scene; by default, those that have it."""
    has = {name: reader.has_ground_truth(name) for name in scenes}
    if compare is None:
        return has
    missing = [name for name in scenes if not has[name]]
    if compare is Compare.gt and missing:
        if reader.format == "kitti":
            raise ConfigError(f"--compare gt: sequence{'s' if len(missing) > 1 else ''} {', '.join(missing)} of "
                              f"{reader.location} {'have' if len(missing) > 1 else 'has'} no labels (a test "
                              f"sequence); pass --compare none")
        raise ConfigError(f"--compare gt: {reader.location} has no panoptic ground truth (panoptic.json); pass "
                          f"--compare none")
    return {name: compare is Compare.gt for name in scenes}


def _counted(images: Iterator[np.ndarray], bar) -> Iterator[np.ndarray]:
    for image in images:
        yield image
        bar.update(1)


def make_output_folder(out: Path) -> None:
    """Create --out, and refuse it in one line where this user cannot write into it (before anything is drawn)."""
    from lptpipe.atomic import WriteError

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise WriteError(out, e) from None
    if not os.access(out, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {out}: cannot write into this folder (permission denied)")


def write_png(path: Path, image: np.ndarray) -> None:
    from PIL import Image

    from lptpipe.atomic import atomic_write

    # compress_level 1: a third of the default's time for a file a fifth larger, on these flat-coloured frames.
    atomic_write(path, lambda tmp: Image.fromarray(image, "RGB").save(tmp, format="PNG", compress_level=1))


def _read_frame(scan: Scan, labels: np.ndarray, with_gt: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """A keyframe's usable points in the ego frame, their predicted labels and their ground truth as the dataset
    gives it (class << 16 | instance) or None."""
    from lptpipe.render.bev import ego_points

    cloud = scan.load_points()
    keep = cloud.valid
    truth = scan.load_ground_truth(cloud.num_points)[keep] if with_gt else None
    return ego_points(cloud.points[keep], scan.sensor_to_ego), labels[keep], truth


def load_frame(scan: Scan, labels: np.ndarray, with_gt: bool) -> FrameData:
    """A keyframe's usable points in the ego frame, with the prediction's labels and the ground truth's (class *
    1000 + instance; ValueError where an instance id is over 999: load_frames renumbers a scene's)."""
    from lptpipe.render.frames import FrameData
    from lptpipe.render.labels import panoptic_ground_truth

    xyz, pred, truth = _read_frame(scan, labels, with_gt)
    return FrameData(xyz, pred, None if truth is None else panoptic_ground_truth(truth))


def load_frames(keyframes: Sequence[Scan], labels: Iterable[np.ndarray], with_gt: bool, label_space: LabelSpace,
                where: Path) -> list[FrameData]:
    """Every keyframe of a scene as load_frame reads it, the ground-truth instance ids renumbered where the scene
    holds ids over 999 (lptpipe.render.labels.InstanceFold); DatasetError naming `where` where it holds more than
    999 instances of a class."""
    from lptpipe.errors import DatasetError
    from lptpipe.render.frames import FrameData
    from lptpipe.render.labels import InstanceFold

    parts = [_read_frame(scan, frame_labels, with_gt) for scan, frame_labels in zip(keyframes, labels, strict=True)]
    if not with_gt:
        return [FrameData(xyz, pred, None) for xyz, pred, _ in parts]
    try:
        fold = InstanceFold.of_scene((truth for _, _, truth in parts), label_space.class_names)
    except ValueError as e:
        raise DatasetError(where, str(e)) from None
    return [FrameData(xyz, pred, fold.panoptic(truth)) for xyz, pred, truth in parts]


def bev_frames(work: Path, reader: Dataset, scene: str, selected: Sequence[int], range_m: float,
               compare: bool, out: Path) -> Iterator[np.ndarray]:
    """The scene's selected frames, each written as <out>/<scene>/<frame>.png as it is drawn."""
    from lptpipe.render.bev import BevGrid
    from lptpipe.render.frames import prepare_scene, render_frame
    from lptpipe.workdir import iter_scene_labels

    keyframes = reader.scene(scene).keyframes
    # Every frame is read, not only those drawn: the colours hold for the whole scene, and an identity switch is
    # a change since the frames before.
    labels = (frame_labels for _, frame_labels in iter_scene_labels(work, reader, scene))
    data = load_frames(keyframes, labels, compare, reader.label_space, reader.location / scene)
    plan = prepare_scene(scene, data, BevGrid(range_m, PANEL_PIXELS), compare, reader.label_space)
    folder = out / scene
    folder.mkdir(exist_ok=True)
    for i in selected:
        image = render_frame(data[i], i, len(data), plan)
        write_png(folder / f"{i:03d}.png", image)
        yield image


RANGE_STAGES = ("accumulate", "project", "infer")


def check_range_inputs(work: Path, scene: str, keyframes: int) -> None:
    """ConfigError unless the scene's accumulate, project and infer outputs are there, one row group a triplet."""
    from lptpipe.pipeline.parquet_io import RowGroupReader
    from lptpipe_stages import accumulate, infer, project

    for stage, schema in zip(RANGE_STAGES, (accumulate.SCHEMA, project.SCHEMA, infer.SCHEMA), strict=True):
        path = Path(work) / scene / f"{stage}.parquet"
        if not path.is_file():
            raise ConfigError(f"{path}: not found; --view range reads the {', '.join(RANGE_STAGES)} outputs: run "
                              f"`lptpipe run --work {work} --scene {scene} --from {stage} ...` to make them again")
        with RowGroupReader(path, schema) as src:
            if src.num_row_groups != keyframes:
                raise ConfigError(f"{path}: {src.num_row_groups} triplets for a scene of {keyframes} keyframes")


def range_frames(work: Path, scene: str, selected: Sequence[int], out: Path, label_space: LabelSpace | None = None
                 ) -> Iterator[np.ndarray]:
    """Range images of the selected triplets, each written as <out>/<scene>/range-<frame>.png as it is drawn; the
    panoptic output in the classes of the label space (None: nuScenes')."""
    from lptpipe.geometry.projection import range_image
    from lptpipe.pipeline.parquet_io import RowGroupReader, column_numpy
    from lptpipe.render.range_view import range_view_image
    from lptpipe_stages import accumulate, infer, project

    folder = out / scene
    folder.mkdir(exist_ok=True)
    paths = {stage: Path(work) / scene / f"{stage}.parquet" for stage in RANGE_STAGES}
    height, width = project.image_size(paths["project"])
    with (
        RowGroupReader(paths["accumulate"], accumulate.SCHEMA) as acc,
        RowGroupReader(paths["project"], project.SCHEMA) as proj,
        RowGroupReader(paths["infer"], infer.SCHEMA) as inf,
    ):
        for t in selected:
            p = proj.read_row_group(t)
            pixel_point = project.pixel_point_image(column_numpy(p, "row"), column_numpy(p, "col"),
                                                    column_numpy(p, "kept"), height, width)
            points, _ = project.points_of(acc.read_row_group(t))
            image = range_image(points, pixel_point, column_numpy(p, "range"))
            panoptic = infer.panoptic_from_columns(inf.read_row_group(t), height, width)
            frame = range_view_image(image, panoptic, f"{scene}  triplet {t:03d}  ({height} x {width})", label_space)
            write_png(folder / f"range-{t:03d}.png", frame)
            yield frame

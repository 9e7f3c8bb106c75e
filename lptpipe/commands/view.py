"""`lptpipe view`: a Rerun recording (.rrd) of one scene of a finished work dir, for the Rerun viewer."""

from __future__ import annotations

import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from lptpipe.errors import ConfigError

if TYPE_CHECKING:
    from lptpipe.data.dataset import Dataset
    from lptpipe.label_space import LabelSpace
    from lptpipe.pipeline.run_config import RunSettings
    from lptpipe.render.recording import Frame

INSTALL_HINT = ("lptpipe view needs the Rerun SDK, an optional extra: install it with `pip install -e '.[viewer]'` "
                "in the lptpipe checkout (or `pip install rerun-sdk==0.47.0`)")
APPLICATION_ID = "lptpipe"
_DATA_HELP = ("The run's dataset root where it has moved since the run (nuScenes: holds samples/, panoptic/, "
              "v1.0-*/; SemanticKITTI: sequences/); default: the one run.json records.")


def view(
    work: Annotated[Path, typer.Option("--work", help="Work dir of a finished `lptpipe run`.")],
    scene: Annotated[str, typer.Option("--scene", help="The scene to record, e.g. scene-0103 (SemanticKITTI: a "
                                       "sequence, e.g. 08).")],
    out: Annotated[Path, typer.Option("--out", help="The recording to write, a file ending in .rrd.")],
    data: Annotated[Path | None, typer.Option("--data", help=_DATA_HELP)] = None,
) -> None:
    """Write a Rerun recording of one scene of a finished work dir: open it with `rerun S.rrd`.

    Per keyframe, on the timelines `keyframe` and `time`: the ego pose, the scan in the world frame with class
    and track ids, predicted and ground-truth labels as separate entities (world/prediction,
    world/ground_truth) that the viewer shows side by side and toggles, and (nuScenes) the ground-truth 3D
    boxes; the classes are the dataset's (SemanticKITTI: its learning classes, every scan a keyframe). Each scan
    shows at its own keyframe; the viewer's visible time range accumulates them. The layout is in
    docs/formats.md. The scene must be done in the work dir with its recorded settings (`lptpipe status`).
    Needs rerun-sdk, lptpipe's optional extra "viewer" (without it the command says how to install it); the
    viewer itself comes with it.
    """
    try:
        import rerun  # noqa: F401
    except ImportError:
        raise ConfigError(INSTALL_HINT) from None
    from dataclasses import replace

    from lptpipe.atomic import atomic_write
    from lptpipe.data.dataset import select_scenes
    from lptpipe.pipeline.run_config import load_settings
    from lptpipe.render.recording import GROUND_TRUTH, PREDICTION
    from lptpipe.render.video import keyframe_rate
    from lptpipe.workdir import IncompleteRunError, describe_unfinished, unfinished_scenes

    settings = load_settings(work)
    if data is not None:
        settings = replace(settings, dataroot=str(data))  # fingerprints hold no paths: a moved dataset stays done
    check_output(out, Path(settings.dataroot), work)
    reader = open_dataset(settings, work, moved=data is not None)
    (scene,) = select_scenes(reader, [scene])
    if scene not in settings.scenes:
        raise ConfigError(f"{work}: scene {scene} was never run here; the work dir holds "
                          f"{', '.join(settings.scenes)}")
    unfinished = unfinished_scenes(work, [scene], settings)
    if unfinished:
        raise IncompleteRunError(describe_unfinished(work, unfinished, f"the scene to view ({scene})"))

    with_truth = reader.has_ground_truth(scene)
    sources = (PREDICTION, GROUND_TRUTH) if with_truth else (PREDICTION,)
    label_space = reader.label_space
    out.parent.mkdir(parents=True, exist_ok=True)
    counted: list[int] = []
    atomic_write(out, lambda tmp: counted.append(
        write_recording(tmp, out, recording_id(work, scene), f"{scene} ({work})", sources,
                        scene_frames(work, reader, scene, with_truth), label_space,
                        keyframe_rate(settings.dataset_format))))
    shown = " and ".join(s.replace("_", " ") for s in sources)
    typer.echo(f"recording of {scene} written to {out}: {counted[0]} keyframes, {shown}; "
               f"open it with `rerun {out}`")


def check_output(out: Path, dataroot: Path, work: Path) -> None:
    """ConfigError unless --out names a .rrd file that can be written, outside the dataset and the work dir."""
    from lptpipe.paths import check_file_target, check_not_precious

    check_file_target(out, "--out", f"the recording to write, e.g. {out / 'scene.rrd'}")
    if out.suffix != ".rrd":
        raise ConfigError(f"--out {out}: give a file name ending in .rrd, which is what the viewer opens")
    check_not_precious(out, "--out", dataset_root=dataroot, work_dir=work,
                       effect="a recording there could replace a file of the dataset or of the run")


def open_dataset(settings: RunSettings, work: Path, moved: bool) -> Dataset:
    """The run's dataset; where it is no longer where the run read it, say how to point at it."""
    from lptpipe.errors import DatasetError

    try:
        return settings.reader()
    except DatasetError as e:
        if moved or Path(settings.dataroot).exists():
            raise
        raise ConfigError(f"{work}: the run's dataset {settings.dataroot} is not there any more ({e.problem}); "
                          f"pass --data with where it is now") from None


def recording_id(work: Path, scene: str) -> str:
    """The same for every recording of this scene of this work dir, so that the viewer replaces an older one
    instead of merging the two; different for another work dir, whose recording may be opened beside it."""
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"lptpipe:{Path(work).resolve()}:{scene}"))


def scene_frames(work: Path, reader: Dataset, scene: str, with_truth: bool) -> Iterator[Frame]:
    """Each keyframe's scan in the world frame with its predicted and (with_truth) ground-truth labels, and the
    boxes where the dataset has them (nuScenes), read one keyframe at a time.

    The ground truth is class * 1000 + instance as the predictions are; where a scene's instance ids do not fit
    (SemanticKITTI's are 16 bits), they are renumbered over the scene (lptpipe.render.labels.InstanceFold), which
    reads its label files once before."""
    from lptpipe.data.annotations import has_boxes, load_boxes
    from lptpipe.errors import DatasetError
    from lptpipe.geometry.transforms import transform_points
    from lptpipe.render.labels import InstanceFold
    from lptpipe.render.recording import GROUND_TRUTH, PREDICTION, Frame
    from lptpipe.workdir import iter_scene_labels

    keyframes = reader.scene(scene).keyframes
    boxes = None
    if reader.format == "nuscenes" and has_boxes(reader.dataroot, reader.version):
        boxes = load_boxes(reader.dataroot, reader.version, [k.sample_token for k in keyframes])
    fold = InstanceFold()  # nuScenes' instance ids are below 1000: kept
    if with_truth and reader.format != "nuscenes":
        try:
            fold = InstanceFold.of_scene((scan.load_ground_truth() for scan in keyframes),
                                         reader.label_space.class_names)
        except ValueError as e:
            raise DatasetError(reader.location / scene, str(e)) from None
    for scan, (_, predicted) in zip(keyframes, iter_scene_labels(work, reader, scene), strict=True):
        cloud = scan.load_points()
        keep = cloud.valid  # NaN coordinates have no place in the 3D view
        labels = {PREDICTION: predicted[keep]}
        if with_truth and scan.ground_truth_path is not None:
            labels[GROUND_TRUTH] = fold.panoptic(scan.load_ground_truth(cloud.num_points))[keep]
        yield Frame(
            timestamp_us=scan.timestamp,
            ego_to_world=scan.ego_to_global,
            points=transform_points(scan.sensor_to_global, cloud.points[keep, :3]),
            labels=labels,
            boxes=boxes[scan.sample_token] if boxes is not None else None,
        )


def write_recording(tmp: Path, out: Path, rec_id: str, name: str, sources: tuple[str, ...],
                    frames: Iterator[Frame], label_space: LabelSpace, fps: float) -> int:
    """Log the frames into a recording saved at `tmp`; the number of frames. `out`: the file named in errors."""
    import rerun as rr

    from lptpipe.errors import PathError
    from lptpipe.render.recording import blueprint, log_scene

    # An unwritable folder fails here, as an OSError that atomic_write names, rather than inside Rerun's writer.
    tmp.open("wb").close()
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=rec_id)
    rec.set_log_time_enabled(False)  # the wall clock of the writing is no time of the drive's
    try:
        try:
            rec.save(tmp, default_blueprint=blueprint(sources, fps))
        except RuntimeError as e:
            raise PathError(out, f"cannot write the recording ({e})") from None
        rec.send_recording_name(name)
        count = log_scene(rec, frames, label_space)
        rec.flush()
    finally:
        rec.disconnect()  # closes the file, footer written, before it is renamed or removed
    check_complete(tmp, out)
    return count


def check_complete(tmp: Path, out: Path) -> None:
    """PathError where the file Rerun wrote does not read back whole (its writer thread reports a full disk only
    in its log): a truncated recording must not be renamed into place."""
    import warnings

    from rerun.chunk import RrdReader

    from lptpipe.errors import PathError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the reader's warning says what the error below says
            RrdReader(tmp).store()
    except Exception as e:  # the reader's errors are Rust's, of several types
        raise PathError(out, f"cannot write the recording: it does not read back whole ({e})") from None

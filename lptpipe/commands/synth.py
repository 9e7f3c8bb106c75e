"""`lptpipe synth`: make a synthetic Panoptic nuScenes dataset in the real nuScenes v1.0 layout."""

from __future__ import annotations

import enum
import sys
import time
from pathlib import Path
from typing import Annotated

import typer

from lptpipe.pipeline.progress import PROGRESS_HELP, QUIET_HELP, show_bars


class Version(enum.StrEnum):
    mini = "v1.0-mini"
    trainval = "v1.0-trainval"
    test = "v1.0-test"


class Layout(enum.StrEnum):
    nuscenes = "nuscenes"
    kitti = "kitti"


class Traffic(enum.StrEnum):
    sparse = "sparse"
    normal = "normal"
    dense = "dense"


def synth(
    out: Annotated[
        Path,
        typer.Option(
            "--out",
            help="Dataset root to create. Must be new or empty; a folder holding an earlier synthetic "
            "dataset of the same version is replaced only with --overwrite.",
        ),
    ],
    layout: Annotated[
        Layout,
        typer.Option(
            "--format",
            help="nuscenes: the nuScenes layout (--version, --scenes, --sweeps); kitti: the SemanticKITTI odometry "
            "layout (sequences/NN/velodyne, labels, poses.txt, calib.txt, times.txt) seen by a 64-beam sensor, "
            "scans at 10 Hz, every one labelled (--sequences).",
        ),
    ] = Layout.nuscenes,
    sequences: Annotated[
        str,
        typer.Option(
            "--sequences",
            help="With --format kitti: the sequences to write, comma-separated (00-21; 11-21, the test ones, "
            "without labels).",
        ),
    ] = "00,08",
    version: Annotated[
        Version,
        typer.Option(
            help="nuScenes version to write. v1.0-mini: the ten real mini scene names; v1.0-trainval: names from "
            "the official train and val lists; v1.0-test: test names, without panoptic/lidarseg labels.",
        ),
    ] = Version.mini,
    seed: Annotated[int, typer.Option(min=0, help="World seed. The same seed gives a byte-identical dataset.")] = 0,
    scenes: Annotated[
        int | None,
        typer.Option(
            min=1,
            help="Number of scenes (default: all of the version's list). mini: the first N of the ten in name "
            "order; trainval: about 80 percent from train, then val; test: the first N test scenes. A split "
            "only partly made can be run and trained on, not submitted or scored (whole splits only).",
        ),
    ] = None,
    keyframes: Annotated[
        int,
        typer.Option(
            min=1,
            max=400,
            help="2 Hz keyframes per scene (real scenes have about 40); with --format kitti, 10 Hz scans per "
            "sequence.",
        ),
    ] = 40,
    traffic: Annotated[Traffic, typer.Option(help="How many vehicles, cyclists and pedestrians.")] = Traffic.normal,
    sweeps: Annotated[
        bool,
        typer.Option(
            "--sweeps/--no-sweeps",
            help="Also write the 9 non-key 20 Hz scans between keyframes (sweeps/LIDAR_TOP).",
        ),
    ] = False,
    overwrite: Annotated[
        bool,
        typer.Option(
            "--overwrite",
            help="Replace an earlier synthetic dataset of the same version in --out.",
        ),
    ] = False,
    jobs: Annotated[
        int,
        typer.Option("--jobs", min=1, help="Scenes made at once (worker processes); the dataset is the same."),
    ] = 1,
    quiet: Annotated[bool, typer.Option("--quiet", help=QUIET_HELP)] = False,
    progress: Annotated[bool | None, typer.Option("--progress/--no-progress", help=PROGRESS_HELP)] = None,
) -> None:
    """Make a synthetic Panoptic nuScenes dataset that the official devkit loads and scores.

    A procedural city with traffic, seen by a simulated Velodyne HDL-32E on a driving ego car.

    Writes the 13 nuScenes tables, lidarseg and panoptic labels, maps, keyframe scans and optional sweeps. With
    --format kitti, the same world in the SemanticKITTI layout instead, seen by an HDL-64E.
    """
    from tqdm import tqdm

    from lptpipe.data.synth import make_dataset, naming

    started = time.perf_counter()
    if layout == Layout.kitti:
        _synth_kitti(out, seed, sequences, keyframes, traffic, overwrite, scenes, sweeps, show_bars(progress, quiet),
                     quiet)
        typer.echo(f"wrote the SemanticKITTI layout to {out} in {time.perf_counter() - started:.1f} s")
        return
    total = len(naming.scene_names(version.value, scenes))
    bar = tqdm(total=total, desc=f"synth {version.value}", unit="scene", file=sys.stderr, dynamic_ncols=True,
               disable=not show_bars(progress, quiet))

    def report(name: str, stats: dict) -> None:
        bar.update(1)
        if not quiet:  # above the bar, which tqdm.write redraws below the line
            bar.write(f"{name}: {stats['keyframes']} keyframes, {stats['instances']} objects, "
                      f"{stats['points_mean']:.0f} points per keyframe", file=sys.stdout)

    with bar:
        root = make_dataset(
            out,
            version=version.value,
            seed=seed,
            scenes=scenes,
            keyframes=keyframes,
            traffic=traffic.value,
            sweeps=sweeps,
            overwrite=overwrite,
            progress=report,
            jobs=jobs,
        )
    typer.echo(f"wrote {version.value} to {root} in {time.perf_counter() - started:.1f} s")


def _synth_kitti(out: Path, seed: int, sequences: str, keyframes: int, traffic: Traffic, overwrite: bool,
                 scenes: int | None, sweeps: bool, bars: bool, quiet: bool) -> None:
    from tqdm import tqdm

    from lptpipe.data.synth.kitti import make_kitti_dataset
    from lptpipe.errors import ConfigError

    if scenes is not None or sweeps:
        raise ConfigError("--scenes and --sweeps are for the nuScenes layout; with --format kitti give --sequences")
    names = [name.strip() for name in sequences.split(",") if name.strip()]
    bar = tqdm(total=len(names), desc="synth kitti", unit="sequence", file=sys.stderr, dynamic_ncols=True,
               disable=not bars)

    def report(name: str, stats: dict) -> None:
        bar.update(1)
        if not quiet:
            bar.write(f"sequence {name}: {stats['keyframes']} scans, {stats['instances']} objects, "
                      f"{stats['points_mean']:.0f} points per scan", file=sys.stdout)

    with bar:
        make_kitti_dataset(out, seed=seed, sequences=names, keyframes=keyframes, traffic=traffic.value,
                           overwrite=overwrite, progress=report)

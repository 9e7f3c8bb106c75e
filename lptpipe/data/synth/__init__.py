"""The synthetic Panoptic nuScenes world: `make_dataset` writes a complete nuScenes v1.0 dataset.

A procedural city (streets.py, world.py) with traffic (actors.py) seen by a simulated HDL-32E (lidar.py)
from an ego car driving its streets (route.py), labelled as Panoptic nuScenes does (labels.py) and
written in the real layout (writer.py); scene.py runs one scene, naming.py derives names, tokens and
timestamps from the seed. The official devkit loads and scores what this writes.

Same arguments, byte-identical dataset. The dataset is built in a temporary folder beside `out` and
moved into place when complete, so an interrupted run never leaves a dataset that looks finished.
"""

from __future__ import annotations

import json
import logging
import multiprocessing
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

from lptpipe.errors import ConfigError, DatasetError

log = logging.getLogger("lptpipe.synth")

MARKER = "lptpipe_synth.json"
MARKER_FORMAT = 1
TRAFFIC = ("sparse", "normal", "dense")
MAX_KEYFRAMES = 400


def _our_entries(version: str) -> set[str]:
    if version == "semantic-kitti":  # lptpipe.data.synth.kitti.KITTI_LAYOUT
        return {MARKER, "sequences"}
    return {MARKER, "samples", "sweeps", "maps", "lidarseg", "panoptic", version}


def _check_out(out: Path, version: str, overwrite: bool) -> bool:
    """Whether `out` holds an earlier dataset that will be replaced; refuses anything else non-empty."""
    if out.exists() and not out.is_dir():
        raise DatasetError(out, "exists and is not a folder")
    if not out.exists() or not any(out.iterdir()):
        return False
    marker = out / MARKER
    if not marker.is_file():
        raise DatasetError(
            out, "folder is not empty and holds no lptpipe synthetic dataset; choose an empty or new folder"
        )
    try:
        meta = json.loads(marker.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise DatasetError(marker, f"unreadable marker of an earlier synthetic dataset ({e})") from e
    if meta.get("version") != version:
        raise DatasetError(out, f"holds a synthetic {meta.get('version')} dataset; refusing to mix it with {version}")
    if not overwrite:
        raise DatasetError(out, f"already holds a synthetic {version} dataset; pass --overwrite to replace it")
    strangers = sorted(p.name for p in out.iterdir() if p.name not in _our_entries(version))
    if strangers:
        raise DatasetError(
            out, f"holds files that synth did not write ({', '.join(strangers[:5])}); refusing to overwrite"
        )
    return True


def _move_into_place(tmp: Path, out: Path, replace: bool) -> None:
    """Swap the finished dataset in; the earlier one (when replaced) is removed only afterwards."""
    if replace:
        old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old-", dir=out.parent))
        try:
            os.replace(out, old / "dataset")
        except OSError:
            shutil.rmtree(old, ignore_errors=True)  # never left behind: it would block the next --overwrite
            raise
        try:
            os.replace(tmp, out)
        except OSError:
            # The earlier dataset goes back where it was; should that fail too, it stays in `old`, never deleted.
            os.replace(old / "dataset", out)
            shutil.rmtree(old, ignore_errors=True)
            raise
        shutil.rmtree(old)
        return
    if out.exists():
        try:
            out.rmdir()
        except OSError as e:
            raise DatasetError(out, "was filled by someone else while synth ran; the new dataset is discarded") from e
    os.replace(tmp, out)


def _make_scene_in_worker(spec: Any, root: Path, version: str) -> tuple[dict, list]:
    from lptpipe.data.synth.scene import make_scene
    from lptpipe.data.synth.writer import RecordingWriter

    writer = RecordingWriter(root, version, spec.labelled)
    stats = make_scene(spec, writer)
    return stats, writer.records


def _made_scenes(specs: list, writer: Any, jobs: int) -> Iterator[tuple[Any, dict]]:
    """Make each scene into `writer`, yielding (spec, stats) in scene order. With jobs > 1, worker processes make
    them (the files straight into the dataset folder) and `writer` streams their table records in scene order."""
    from lptpipe.data.synth.scene import make_scene

    if jobs == 1 or len(specs) < 2:
        for spec in specs:
            yield spec, make_scene(spec, writer)
        return
    context = multiprocessing.get_context("spawn")  # as the pipeline's workers: no state of this process inherited
    with ProcessPoolExecutor(max_workers=min(jobs, len(specs)), mp_context=context) as pool:
        futures = [pool.submit(_make_scene_in_worker, spec, writer.root, writer.version) for spec in specs]
        try:
            for spec, future in zip(specs, futures, strict=True):
                stats, records = future.result()
                writer.replay(records)
                yield spec, stats
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def make_dataset(
    out: Path,
    *,
    version: str = "v1.0-mini",
    seed: int = 0,
    scenes: int | None = None,
    keyframes: int = 40,
    traffic: str = "normal",
    sweeps: bool = False,
    overwrite: bool = False,
    progress: Callable[[str, dict], None] | None = None,
    jobs: int = 1,
) -> Path:
    """Write a synthetic nuScenes dataset of `version` under `out` and return the dataroot (= out).

    scenes: how many scenes (None: all of the version's official list; see naming.py for which);
    keyframes: 2 Hz keyframes per scene (1..400; real scenes have about 40); traffic: sparse, normal or
    dense; sweeps: also write the 9 non-key 20 Hz scans between keyframes; overwrite: replace an
    earlier synthetic dataset of the same version in `out`. progress(scene_name, stats) is called after
    each scene, in scene order. jobs: scenes made at once, in worker processes; the dataset is the same byte
    for byte whatever the number.
    """
    from lptpipe.data.synth import naming
    from lptpipe.data.synth.scene import SceneSpec
    from lptpipe.data.synth.writer import DatasetWriter

    given, out = Path(out), Path(out).resolve()  # "." and symlinks: the temporary folder goes beside the real one
    if traffic not in TRAFFIC:
        raise ConfigError(f"unknown traffic {traffic!r}; choose one of {', '.join(TRAFFIC)}")
    if not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be a positive integer, got {jobs!r}")
    if not 1 <= keyframes <= MAX_KEYFRAMES:
        raise ConfigError(f"keyframes must be between 1 and {MAX_KEYFRAMES}, got {keyframes}")
    names = naming.scene_names(version, scenes)
    replace = _check_out(out, version, overwrite)
    labelled = version != "v1.0-test"
    specs = [SceneSpec(name=name, seed=seed, keyframes=keyframes, traffic=traffic, sweeps=sweeps, labelled=labelled)
             for name in names]

    def fill(tmp: Path) -> dict[str, Any]:
        writer = DatasetWriter(tmp, version, labelled)
        try:
            for spec, stats in _made_scenes(specs, writer, jobs):
                log.info("%s: %s", spec.name, stats)
                if progress is not None:
                    progress(spec.name, stats)
            writer.finish()
        finally:
            writer.close()
        return {"version": version, "seed": seed, "scenes": names, "keyframes": keyframes, "traffic": traffic,
                "sweeps": sweeps}

    return build_dataset_folder(given, out, replace, fill)


def build_dataset_folder(given: Path, out: Path, replace: bool, fill: Callable[[Path], dict[str, Any]]) -> Path:
    """Make a dataset in a folder beside `out` (resolved; `given` as the user wrote it, for messages): `fill` writes
    it and returns the marker's fields; then the marker goes in and the folder is moved into place, replacing an
    earlier dataset where `replace`. Whatever fails, the temporary folder is removed and `out` is left as it was."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.synth-", dir=out.parent))
    except OSError as e:
        raise DatasetError(out.parent, f"cannot create the dataset folder here ({e.strerror})") from e
    try:
        meta = {"format": MARKER_FORMAT, **fill(tmp)}
        (tmp / MARKER).write_text(json.dumps(meta, indent=1) + "\n")
        os.chmod(tmp, 0o755)
        _move_into_place(tmp, out, replace)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise DatasetError(given, f"writing the dataset failed ({e})") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return given

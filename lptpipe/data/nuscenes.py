"""A reader of the nuScenes v1.0 layout (mini, trainval, test) that does not need the devkit.

It indexes the JSON tables once, keeps only what LiDAR panoptic tracking needs (the LIDAR_TOP
records), and reads scans and labels lazily, one scan at a time. The LIDAR_TOP index of a version is
cached beside the user's other caches (or where the caller says: a work dir every Ray node sees), keyed by the
tables' sizes and modification times, so the second opening of trainval takes well under a second instead of
re-parsing sample_data.json for two minutes. The cache is a folder with one file per scene: a worker that runs a
few scenes of trainval reads those scenes' entries, not the 140 MB of the whole index.
Every problem with the data is a DatasetError that names the file and what is wrong: every field the reader
uses is checked when the index is built (lptpipe/data/tables.py), so a malformed table is refused at opening,
in one line naming the table, the record and the field, and never turns into a KeyError later.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import socket
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from lptpipe.config_files import official_splits
from lptpipe.data.npz import MissingKeyError, read_npz_array
from lptpipe.data.tables import ALLOW_SYMLINKS_OPTION, Table, check_chains, outside_link
from lptpipe.errors import DatasetError
from lptpipe.geometry.transforms import make_transform
from lptpipe.label_space import LabelSpace, nuscenes_ground_truth, nuscenes_label_space

log = logging.getLogger("lptpipe.data")

LIDAR_CHANNEL = "LIDAR_TOP"
POINT_COLUMNS = 5  # x, y, z, intensity, ring index
POINT_BYTES = POINT_COLUMNS * 4
VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
REQUIRED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "category")
# 3: a folder of one file per scene; 2: the tables checked field by field (tables.py), where 1 may hold what 2 refuses
INDEX_FORMAT = 3
INDEX_META = "index.json"
# The tables a scene's stages depend on: a changed pose or file name must rerun them.
SCENE_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")


@dataclass(frozen=True)
class PointCloud:
    """One scan as stored: (N, 5) float32 [x, y, z, intensity, ring], and which points are usable."""

    points: np.ndarray
    valid: np.ndarray  # (N,) bool: False where a coordinate or intensity is NaN or infinite
    path: Path

    @property
    def num_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def num_invalid(self) -> int:
        return int(self.points.shape[0] - np.count_nonzero(self.valid))


@dataclass(frozen=True)
class Scan:
    """One LIDAR_TOP sample_data record: a keyframe or a sweep."""

    token: str
    sample_token: str
    timestamp: int  # microseconds
    is_key_frame: bool
    path: Path
    sensor_to_ego: np.ndarray = field(repr=False)  # (4, 4) float64
    ego_to_global: np.ndarray = field(repr=False)  # (4, 4) float64
    panoptic_path: Path | None = None
    lidarseg_path: Path | None = None

    @property
    def sensor_to_global(self) -> np.ndarray:
        return self.ego_to_global @ self.sensor_to_ego

    @property
    def num_points(self) -> int:
        """The scan's point count, from its file's size."""
        return scan_point_count(self.path)

    def load_points(self) -> PointCloud:
        return read_points(self.path)

    def load_panoptic(self, num_points: int | None = None) -> np.ndarray:
        """Panoptic ground truth (uint16, general class * 1000 + instance), checked against the scan length."""
        if self.panoptic_path is None:
            raise DatasetError(
                self.path, f"scan {self.token} has no panoptic label record (test split, or panoptic.json missing)"
            )
        if num_points is None:
            num_points = scan_point_count(self.path)
        return read_panoptic(self.panoptic_path, num_points)

    @property
    def ground_truth_path(self) -> Path | None:
        """The file load_ground_truth reads (the panoptic labels), None where there is none."""
        return self.panoptic_path

    def load_ground_truth(self, num_points: int | None = None) -> np.ndarray:
        """The panoptic ground truth in the challenge classes, as the stages take it from any dataset: (N,) uint32
        class << 16 | instance (lptpipe.label_space.ground_truth_labels), instance 0 on stuff and ignored points."""
        return nuscenes_ground_truth(self.load_panoptic(num_points))

    def load_lidarseg(self, num_points: int | None = None) -> np.ndarray:
        if self.lidarseg_path is None:
            raise DatasetError(self.path, f"scan {self.token} has no lidarseg label record")
        if num_points is None:
            num_points = scan_point_count(self.path)
        return read_lidarseg(self.lidarseg_path, num_points)


@dataclass(frozen=True)
class Scene:
    """A scene's LIDAR_TOP keyframes in order (first_sample -> next) and the sweeps between them."""

    name: str
    token: str
    keyframes: tuple[Scan, ...]
    # sweeps[i]: the non-key scans after keyframe i-1 and before keyframe i, oldest first
    # (sweeps[0] holds those before the first keyframe, usually none).
    sweeps: tuple[tuple[Scan, ...], ...]

    def __len__(self) -> int:
        return len(self.keyframes)


# --------------------------------------------------------------------------------------------
# Scan and label files


def scan_point_count(path: Path) -> int:
    try:
        size = os.path.getsize(path)
    except FileNotFoundError as e:
        raise DatasetError(path, "scan file not found") from e
    except OSError as e:
        raise DatasetError(path, f"cannot read scan ({e.strerror or e})") from e
    if size % POINT_BYTES != 0:
        raise DatasetError(path, f"size {size} bytes is not a multiple of {POINT_BYTES} (5 float32 columns per point)")
    if size == 0:
        raise DatasetError(path, "scan file is empty (no points)")
    return size // POINT_BYTES


def read_points(path: Path) -> PointCloud:
    """A .pcd.bin scan: headerless little-endian float32, 5 columns per point."""
    n = scan_point_count(path)
    try:
        points = np.fromfile(path, dtype="<f4").reshape(n, POINT_COLUMNS)
    except OSError as e:
        raise DatasetError(path, f"cannot read scan ({e})") from e
    points = points.astype(np.float32, copy=False)
    valid = np.isfinite(points[:, :4]).all(axis=1)
    bad = n - int(np.count_nonzero(valid))
    if bad:
        log.warning("%s: %d of %d points have NaN or infinite values; they are marked invalid", path, bad, n)
    return PointCloud(points=points, valid=valid, path=Path(path))


def read_panoptic(path: Path, num_points: int | None) -> np.ndarray:
    """A panoptic .npz: key 'data', uint16, one label per point of its scan (num_points None: length unchecked)."""
    try:
        labels = read_npz_array(path, "data")
    except MissingKeyError as e:
        raise DatasetError(path, f"no array under key 'data' (keys: {', '.join(e.keys) or 'none'})") from e
    except FileNotFoundError as e:
        raise DatasetError(path, "panoptic label file not found") from e
    except Exception as e:
        # np.load's errors for a damaged file are many; for bytes that are neither a zip nor an .npy it speaks of
        # pickled data, which would send the user looking for the wrong thing.
        why = "neither a zip archive nor an .npy array" if "pickled" in str(e) else f"{type(e).__name__}: {e}"
        raise DatasetError(path, f"not a readable .npz file ({why})") from e
    if labels.ndim != 1:
        raise DatasetError(path, f"labels must be 1-D, got shape {labels.shape}")
    if num_points is not None and labels.shape[0] != num_points:
        raise DatasetError(path, f"{labels.shape[0]} labels for a scan of {num_points} points")
    if labels.dtype != np.uint16:
        if not np.issubdtype(labels.dtype, np.integer) or labels.min(initial=0) < 0 or labels.max(initial=0) > 65535:
            raise DatasetError(path, f"labels must be uint16, got {labels.dtype}")
        labels = labels.astype(np.uint16)
    return labels


def read_lidarseg(path: Path, num_points: int) -> np.ndarray:
    try:
        labels = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError as e:
        raise DatasetError(path, "lidarseg label file not found") from e
    except OSError as e:
        raise DatasetError(path, f"cannot read lidarseg labels ({e.strerror or e})") from e
    if labels.shape[0] != num_points:
        raise DatasetError(path, f"{labels.shape[0]} labels for a scan of {num_points} points")
    return labels


# --------------------------------------------------------------------------------------------
# Tables


def _safe_join(root: Path, relative: str, table: Table, rec: dict[str, Any], real_root: Path | None) -> Path:
    """root/relative, refusing an absolute path or '..', and a path that a symbolic link takes out of the dataset
    root (real_root: root.resolve(); None allows that): a table must not make lptpipe read arbitrary files."""
    rel = Path(relative)
    if rel.is_absolute() or ".." in rel.parts:
        raise table.error(rec, f"file name {relative!r} leads outside the dataset root (an absolute path or '..'); "
                               f"refused: a table may only name files inside the root, whatever "
                               f"{ALLOW_SYMLINKS_OPTION} says")
    full = root / rel
    if real_root is None:
        return full
    try:
        resolved = full.resolve()
        inside = resolved.is_relative_to(real_root)
    except (OSError, RuntimeError) as e:  # RuntimeError: a symbolic link loop (Python < 3.13)
        raise table.error(rec, f"file name {relative!r} cannot be resolved ({e})") from None
    if not inside:
        raise table.error(
            rec,
            f"file name {relative!r} resolves outside the dataset root, to {resolved}, through "
            f"{outside_link(root, rel)}; refused: paths must stay inside the root so that a table cannot make "
            f"lptpipe read arbitrary files. "
            f"If the link is yours (part of the dataset kept on another disk), pass {ALLOW_SYMLINKS_OPTION}",
        )
    return full


def _cache_root() -> Path:
    env = os.environ.get("LPTPIPE_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "lptpipe"


def _tables_key(table_dir: Path, allow_outside: bool = False) -> str:
    h = hashlib.sha256()
    # The symlink allowance is part of the key: an index built with it must not serve a reader without it.
    h.update(f"{INDEX_FORMAT}:{table_dir.resolve()}:{'outside' if allow_outside else 'inside'}".encode())
    for p in sorted(table_dir.glob("*.json")):
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:24]


def _build_index(dataroot: Path, version: str, allow_outside: bool = False) -> dict[str, Any]:
    """Parse and check the tables and keep the LIDAR_TOP chain of every scene, with resolved poses and file names.

    Every field used is checked here, once (lptpipe/data/tables.py FIELDS): of every record of scene, sample,
    calibrated_sensor, sensor, category, panoptic and lidarseg, and of the LIDAR_TOP records of sample_data and
    the ego poses they name (the other sensors' records, most of these two tables, are checked for a unique token
    and, in sample_data, the calibrated_sensor that tells their sensor). Every token used must name a record, and
    the prev/next chains of the samples and of the LIDAR_TOP records must be unbroken lines."""
    table_dir = dataroot / version
    if not table_dir.is_dir():
        raise DatasetError(table_dir, f"table folder of version {version} not found under the dataset root")
    t = {name: Table.load(table_dir, name) for name in REQUIRED_TABLES}
    optional = {name: Table.load(table_dir, name) for name in ("panoptic", "lidarseg")
                if (table_dir / f"{name}.json").exists()}
    for table in (*(t[name] for name in ("scene", "sample", "calibrated_sensor", "sensor", "category")),
                  *optional.values()):
        table.check()
    scenes, samples, sample_data, calib = t["scene"], t["sample"], t["sample_data"], t["calibrated_sensor"]
    real_root = None if allow_outside else dataroot.resolve()

    lidar_calib = set()
    for cs in calib.records:
        if calib.follow(cs, "sensor_token", t["sensor"])["channel"] == LIDAR_CHANNEL:
            lidar_calib.add(cs["token"])
    if not lidar_calib:
        raise DatasetError(t["sensor"].path, f"no {LIDAR_CHANNEL} sensor with a calibrated_sensor record: "
                           "nothing to read")

    sample_data.check(only=("calibrated_sensor_token",))
    lidar: dict[str, dict[str, Any]] = {}
    for sd in sample_data.records:  # most of trainval's 2.6 million records are other sensors': kept lean
        cs_tok = sd["calibrated_sensor_token"]
        if cs_tok in lidar_calib:
            lidar[sd["token"]] = sd
        elif cs_tok not in calib.by_token:
            sample_data.follow(sd, "calibrated_sensor_token", calib)  # the DatasetError of a token naming nothing
    sample_data.check(lidar.values())
    poses = {}
    for sd in lidar.values():
        sample_data.follow(sd, "sample_token", samples)
        pose = sample_data.follow(sd, "ego_pose_token", t["ego_pose"])
        poses[pose["token"]] = pose
        _safe_join(dataroot, sd["filename"], sample_data, sd, real_root)
    t["ego_pose"].check(poses.values())
    check_chains(sample_data, lidar, f"a {LIDAR_CHANNEL} record")
    check_chains(samples, samples.by_token, "a record")

    labels: dict[str, dict[str, dict[str, Any]]] = {"panoptic": {}, "lidarseg": {}}  # label record by scan token
    for name, table in optional.items():
        for rec in table.records:
            sd_tok = table.follow(rec, "sample_data_token", lidar, f"a {LIDAR_CHANNEL} record")["token"]
            if sd_tok in labels[name]:
                raise table.error(rec, f"sample_data {sd_tok} has a second {name} record (the first is "
                                       f"{labels[name][sd_tok]['token']})")
            _safe_join(dataroot, rec["filename"], table, rec, real_root)
            labels[name][sd_tok] = rec

    def label_file(name: str, sd: dict[str, Any]) -> str | None:
        rec = labels[name].get(sd["token"])
        return rec["filename"] if rec is not None else None

    keyframe_of_sample: dict[str, str] = {}
    for sd in lidar.values():
        if sd["is_key_frame"]:
            if sd["sample_token"] in keyframe_of_sample:
                raise sample_data.error(sd, f"sample {sd['sample_token']} has two {LIDAR_CHANNEL} keyframes, "
                                            f"{keyframe_of_sample[sd['sample_token']]} and this one")
            keyframe_of_sample[sd["sample_token"]] = sd["token"]

    def scan_entry(sd: dict[str, Any]) -> dict[str, Any]:
        cs = calib.by_token[sd["calibrated_sensor_token"]]
        ep = poses[sd["ego_pose_token"]]
        return {
            "token": sd["token"],
            "sample_token": sd["sample_token"],
            "timestamp": sd["timestamp"],
            "is_key_frame": sd["is_key_frame"],
            "filename": sd["filename"],
            "cs_t": list(cs["translation"]),
            "cs_q": list(cs["rotation"]),
            "ep_t": list(ep["translation"]),
            "ep_q": list(ep["rotation"]),
            "panoptic": label_file("panoptic", sd),
            "lidarseg": label_file("lidarseg", sd),
        }

    for smp in samples.records:
        samples.follow(smp, "scene_token", scenes)
    scene_index: dict[str, Any] = {}
    on_a_scene: set[str] = set()
    for sc in scenes.records:
        name = sc["name"]
        if name in scene_index:
            raise scenes.error(sc, f"scene name {name} appears twice")
        last = scenes.follow(sc, "last_sample_token", samples)["token"]
        smp = scenes.follow(sc, "first_sample_token", samples)
        keyframes: list[str] = []
        while True:  # check_chains has made sure that following next ends
            tok = smp["token"]
            if smp["scene_token"] != sc["token"]:
                raise samples.error(smp, f"on the sample chain of scene {name}, but its scene_token is "
                                         f"{smp['scene_token']}")
            if tok not in keyframe_of_sample:
                raise DatasetError(sample_data.path, f"scene {name}: keyframe {len(keyframes)} (sample {tok}) has "
                                                     f"no {LIDAR_CHANNEL} keyframe record")
            keyframes.append(keyframe_of_sample[tok])
            on_a_scene.add(tok)
            if tok == last:
                break
            smp = samples.follow(smp, "next", samples)
            if smp is None:
                raise DatasetError(samples.path, f"scene {name}: the sample chain from first_sample_token ends "
                                                 f"before last_sample_token {last}")
        # Sweeps: follow the sensor chain backwards from each keyframe to the previous keyframe.
        sweeps: list[list[dict[str, Any]]] = []
        for kf in keyframes:
            before: list[dict[str, Any]] = []
            rec = lidar[kf]
            while (rec := lidar.get(rec["prev"])) is not None and not rec["is_key_frame"]:
                before.append(scan_entry(rec))
            sweeps.append(before[::-1])
        scene_index[name] = {
            "token": sc["token"],
            "keyframes": [scan_entry(lidar[k]) for k in keyframes],
            "sweeps": sweeps,
        }
    if len(on_a_scene) < len(samples.records):
        smp = next(s for s in samples.records if s["token"] not in on_a_scene)
        raise samples.error(smp, f"is on no scene's chain (scene {smp['scene_token']} runs from its "
                                 f"first_sample_token to its last_sample_token without it)")

    return {
        "format": INDEX_FORMAT,
        "version": version,
        "has_panoptic": "panoptic" in optional,
        "has_lidarseg": "lidarseg" in optional,
        "categories": [{"name": c["name"], "index": c.get("index")} for c in t["category"].records],
        "scenes": scene_index,
    }


def _scene_file(position: int) -> str:
    # By position, not name: a scene's name comes from the tables and need not be a safe file name.
    return f"scene-{position:05d}.json"


def _folder_into_place(folder: Path, fill: Callable[[Path], None]) -> None:
    """`fill` a folder beside `folder`, then rename it into place: the cache is complete or not there. Where another
    process got there first, its folder (of the same tables) stays."""
    # The host too: two nodes writing the same shared cache folder may have processes of the same pid.
    tmp = folder.with_name(f"{folder.name}.tmp-{socket.gethostname()}-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        fill(tmp)
        try:
            os.rename(tmp, folder)
        except OSError:
            if not (folder / INDEX_META).is_file():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _write_index_cache(folder: Path, meta: dict[str, Any], entries: dict[str, Any]) -> None:
    def fill(tmp: Path) -> None:
        tmp.mkdir(parents=True)
        for i, (name, entry) in enumerate(entries.items()):
            (tmp / _scene_file(i)).write_text(json.dumps({"name": name, **entry}), encoding="utf-8")
        (tmp / INDEX_META).write_text(json.dumps(meta), encoding="utf-8")

    _folder_into_place(folder, fill)


class NuScenesReader:
    """The LIDAR_TOP view of one nuScenes version on disk.

    >>> reader = NuScenesReader("/data/sets/nuscenes", "v1.0-mini")
    >>> scene = reader.scene("scene-0103")
    >>> cloud = scene.keyframes[0].load_points()
    """

    # How this process's readers got their indexes: built from the tables (re-parsing sample_data.json, the slow
    # part on trainval) or loaded from the cache. Counted as DigestCache counts the files it hashes, so that a
    # cache which stops being used shows as a count, not only as a slower start.
    index_builds: ClassVar[int] = 0
    index_cache_loads: ClassVar[int] = 0

    def __init__(self, dataroot: str | Path, version: str, *, use_cache: bool = True,
                 allow_symlinks_outside: bool = False, cache_root: str | Path | None = None) -> None:
        """allow_symlinks_outside: accept file names that a symbolic link inside the root takes out of it (a
        samples/ folder kept on another disk); an absolute file name or one with '..' is refused all the same.
        cache_root: the folder of the index cache (default: $LPTPIPE_CACHE, else the user's cache folder)."""
        self.dataroot = Path(dataroot)
        self.version = version
        self.allow_symlinks_outside = allow_symlinks_outside
        if not self.dataroot.is_dir():
            raise DatasetError(self.dataroot, "is a file, not a dataset root" if self.dataroot.exists()
                               else "dataset root not found")
        if version not in VERSIONS:
            log.warning("%s: version %r is not one of %s", self.dataroot, version, ", ".join(VERSIONS))
        table_dir = self.dataroot / version
        if not table_dir.is_dir():
            raise DatasetError(table_dir, f"table folder of version {version} not found under the dataset root")
        root = Path(cache_root) if cache_root is not None else _cache_root()
        self._cache_dir: Path | None = root / f"index-{_tables_key(table_dir, allow_symlinks_outside)}" \
            if use_cache else None
        self._entries: dict[str, Any] = {}  # scene name -> its index entry, as read
        self._meta = self._load_meta()
        self._position = {name: i for i, name in enumerate(self._meta["scenes"])}

    def _load_meta(self) -> dict[str, Any]:
        if self._cache_dir is not None:
            try:
                meta = json.loads((self._cache_dir / INDEX_META).read_text(encoding="utf-8"))
            except FileNotFoundError:
                return self._build()
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                meta = None
            if (isinstance(meta, dict) and meta.get("format") == INDEX_FORMAT and meta.get("version") == self.version
                    and isinstance(meta.get("scenes"), list)):
                NuScenesReader.index_cache_loads += 1
                return meta
            log.warning("%s: unreadable index cache, rebuilding it", self._cache_dir)
            shutil.rmtree(self._cache_dir, ignore_errors=True)  # else the rebuilt one could not take its place
        return self._build()

    def _build(self) -> dict[str, Any]:
        """Index the tables, keep every scene's entry in memory and (with a cache) write the cache folder."""
        index = _build_index(self.dataroot, self.version, self.allow_symlinks_outside)
        NuScenesReader.index_builds += 1
        entries = index.pop("scenes")
        meta = {**index, "scenes": list(entries)}
        self._entries = entries
        if self._cache_dir is not None:
            try:
                _write_index_cache(self._cache_dir, meta, entries)
            except OSError as e:
                log.warning("%s: cannot write the index cache (%s); continuing without it", self._cache_dir, e)
        return meta

    def _scene_entry(self, name: str) -> dict[str, Any]:
        """The index entry of a scene the index holds, read from the cache on first use."""
        entry = self._entries.get(name)
        if entry is None:
            path = self._cache_dir / _scene_file(self._position[name]) if self._cache_dir is not None else None
            try:
                entry = json.loads(path.read_text(encoding="utf-8")) if path is not None else None
            except (OSError, UnicodeDecodeError, json.JSONDecodeError):
                entry = None
            if not (isinstance(entry, dict) and entry.pop("name", None) == name):
                log.warning("%s: the index cache lacks or garbles scene %s, rebuilding it", self._cache_dir, name)
                if self._cache_dir is not None:
                    shutil.rmtree(self._cache_dir, ignore_errors=True)
                self._build()
                return self._entries[name]
            self._entries[name] = entry
        return entry

    @property
    def scene_names(self) -> tuple[str, ...]:
        """Scene names in scene.json order."""
        return tuple(self._meta["scenes"])

    # What every dataset of the pipeline answers (lptpipe/data/dataset.py).
    format: ClassVar[str] = "nuscenes"
    sensor: ClassVar[str] = "hdl32e"  # manifests/sensors.toml

    @property
    def label_space(self) -> LabelSpace:
        return nuscenes_label_space()

    @property
    def location(self) -> Path:
        """The folder messages name for the dataset: the table folder of the version."""
        return self.dataroot / self.version

    def has_ground_truth(self, name: str) -> bool:
        """Whether the scene has panoptic ground truth: every scene of a version with panoptic.json has."""
        return self.has_panoptic

    def scene_input_files(self, name: str) -> list[Path]:
        """The files besides the scans that a scene's stages read: the tables its poses and file names come from."""
        return [self.dataroot / self.version / f"{table}.json" for table in SCENE_TABLES]

    def ground_truth_files(self, name: str) -> list[Path]:
        """The panoptic ground truth of every keyframe; DatasetError where there is none (the test split)."""
        out = []
        for i, scan in enumerate(self.scene(name).keyframes):
            if scan.panoptic_path is None:
                raise DatasetError(
                    self.location / "panoptic.json",
                    f"scene {name}: keyframe {i} ({scan.token}) has no panoptic ground truth; the oracle backend "
                    "needs ground truth and cannot run on a split without it (test): use --backend model",
                )
            out.append(scan.panoptic_path)
        return out

    @property
    def has_panoptic(self) -> bool:
        return bool(self._meta["has_panoptic"])

    @property
    def has_lidarseg(self) -> bool:
        return bool(self._meta["has_lidarseg"])

    @property
    def categories(self) -> list[dict[str, Any]]:
        """category.json's records as [{'name', 'index'}], in table order."""
        return list(self._meta["categories"])

    def split_scene_names(self, split: str) -> list[str]:
        """The scenes of an official split that this version holds, in the devkit's evaluation order."""
        splits = official_splits()
        if split not in splits:
            raise DatasetError(
                self.dataroot / self.version,
                f"unknown split {split!r}; the official splits are {', '.join(sorted(splits))}",
            )
        present = set(self._position)
        names = [s for s in splits[split] if s in present]
        if not names:
            raise DatasetError(self.dataroot / self.version, f"version {self.version} holds no scene of split {split}")
        return names

    def whole_split_scene_names(self, split: str) -> list[str]:
        """Every scene of an official split, in the devkit's order; DatasetError unless this version holds them all.

        What a submission or an evaluation needs: the server takes whole splits only, and the devkit looks up every
        scene of the split by name (a KeyError on the first one missing)."""
        names = self.split_scene_names(split)
        official = official_splits()[split]
        if len(names) < len(official):
            present = set(names)
            missing = [s for s in official if s not in present]
            shown = ", ".join(missing[:5]) + (", ..." if len(missing) > 5 else "")
            raise DatasetError(
                self.dataroot / self.version,
                f"split {split} has {len(official)} scenes; {len(missing)} of them are not in version "
                f"{self.version} ({shown}), and submissions and the devkit take whole splits only",
            )
        return names

    def scene(self, name: str) -> Scene:
        if name not in self._position:
            raise DatasetError(self.dataroot / self.version / "scene.json", f"no scene named {name!r}")
        entry = self._scene_entry(name)
        return Scene(
            name=name,
            token=entry["token"],
            keyframes=tuple(self._scan(k) for k in entry["keyframes"]),
            sweeps=tuple(tuple(self._scan(s) for s in group) for group in entry["sweeps"]),
        )

    def index_entries(self) -> dict[str, Any]:
        """Every scene's index entry by name (reads the whole cache): to compare two readers' indexes."""
        return {name: self._scene_entry(name) for name in self.scene_names}

    def scenes(self, names: list[str] | None = None) -> Iterator[Scene]:
        for name in names if names is not None else self.scene_names:
            yield self.scene(name)

    def _scan(self, e: dict[str, Any]) -> Scan:
        root = self.dataroot
        return Scan(
            token=e["token"],
            sample_token=e["sample_token"],
            timestamp=e["timestamp"],
            is_key_frame=e["is_key_frame"],
            path=root / e["filename"],
            # The poses were checked when the index was built: make_transform takes every one the tables pass.
            sensor_to_ego=make_transform(e["cs_t"], e["cs_q"]),
            ego_to_global=make_transform(e["ep_t"], e["ep_q"]),
            panoptic_path=root / e["panoptic"] if e["panoptic"] else None,
            lidarseg_path=root / e["lidarseg"] if e["lidarseg"] else None,
        )


def share_index(dataroot: str | Path, version: str, cache_root: str | Path, *,
                allow_symlinks_outside: bool = False) -> Path:
    """Make the index cache of these tables present under `cache_root` (a folder that other machines see, for their
    readers' cache_root), copied from this user's cache where it is there, else built; returns its folder."""
    table_dir = Path(dataroot) / version
    name = f"index-{_tables_key(table_dir, allow_symlinks_outside)}"
    folder = Path(cache_root) / name
    mine = _cache_root() / name
    if not (folder / INDEX_META).is_file() and (mine / INDEX_META).is_file():
        _folder_into_place(folder, lambda tmp: shutil.copytree(mine, tmp))
    NuScenesReader(dataroot, version, allow_symlinks_outside=allow_symlinks_outside, cache_root=cache_root)
    return folder

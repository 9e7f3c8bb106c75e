"""A reader of the nuScenes v1.0 layout (mini, trainval, test) that does not need the devkit.

It indexes the JSON tables once, keeps only what LiDAR panoptic tracking needs (the LIDAR_TOP
records), and reads scans and labels lazily, one scan at a time. The LIDAR_TOP index of a version is
cached beside the user's other caches, keyed by the tables' sizes and modification times, so the
second opening of trainval takes well under a second instead of re-parsing sample_data.json.
Every problem with the data is a DatasetError that names the file and what is wrong.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from lptpipe.atomic import atomic_write_text
from lptpipe.config_files import official_splits
from lptpipe.data.npz import MissingKeyError, read_npz_array
from lptpipe.errors import ConfigError, DatasetError
from lptpipe.geometry.transforms import make_transform

log = logging.getLogger("lptpipe.data")

LIDAR_CHANNEL = "LIDAR_TOP"
POINT_COLUMNS = 5  # x, y, z, intensity, ring index
POINT_BYTES = POINT_COLUMNS * 4
VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
REQUIRED_TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "category")
INDEX_FORMAT = 1

_FIELDS: dict[str, tuple[str, ...]] = {
    "scene": ("token", "name", "first_sample_token", "last_sample_token", "nbr_samples"),
    "sample": ("token", "timestamp", "scene_token", "prev", "next"),
    "sample_data": (
        "token",
        "sample_token",
        "ego_pose_token",
        "calibrated_sensor_token",
        "filename",
        "timestamp",
        "is_key_frame",
        "prev",
        "next",
    ),
    "ego_pose": ("token", "translation", "rotation"),
    "calibrated_sensor": ("token", "sensor_token", "translation", "rotation"),
    "sensor": ("token", "channel"),
    "category": ("token", "name"),
    "panoptic": ("token", "sample_data_token", "filename"),
    "lidarseg": ("token", "sample_data_token", "filename"),
}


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
    if labels.shape[0] != num_points:
        raise DatasetError(path, f"{labels.shape[0]} labels for a scan of {num_points} points")
    return labels


# --------------------------------------------------------------------------------------------
# Tables


def _load_table(table_dir: Path, name: str) -> list[dict[str, Any]]:
    path = table_dir / f"{name}.json"
    try:
        with open(path, "rb") as f:
            records = json.load(f)
    except FileNotFoundError as e:
        raise DatasetError(path, "table missing") from e
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(path, f"not valid JSON ({e})") from e
    if not isinstance(records, list):
        raise DatasetError(path, f"a table must be a JSON list of records, got {type(records).__name__}")
    needed = _FIELDS.get(name, ("token",))
    for i, rec in enumerate(records):
        if not isinstance(rec, dict):
            raise DatasetError(path, f"record {i} is not a JSON object")
        missing = [k for k in needed if k not in rec]
        if missing:
            raise DatasetError(path, f"record {i} (token {rec.get('token', '?')}) lacks field(s) {', '.join(missing)}")
    return records


def _by_token(records: list[dict[str, Any]], path: Path) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for rec in records:
        tok = rec["token"]
        if tok in out:
            raise DatasetError(path, f"token {tok} appears twice")
        out[tok] = rec
    return out


def _safe_join(root: Path, relative: str, table: Path, token: str) -> Path:
    """root/relative, refusing absolute paths and any path that leads outside the dataset root."""
    if not isinstance(relative, str) or not relative:
        raise DatasetError(table, f"record {token} has an empty file name")
    rel = Path(relative)
    if rel.is_absolute() or ".." in rel.parts:
        raise DatasetError(table, f"record {token}: file name {relative!r} leads outside the dataset root; refused")
    full = root / rel
    try:
        full.resolve().relative_to(root.resolve())
    except ValueError as e:
        raise DatasetError(
            table, f"record {token}: file name {relative!r} resolves outside the dataset root; refused"
        ) from e
    return full


def _cache_root() -> Path:
    env = os.environ.get("LPTPIPE_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "lptpipe"


def _tables_key(table_dir: Path) -> str:
    h = hashlib.sha256()
    h.update(f"{INDEX_FORMAT}:{table_dir.resolve()}".encode())
    for p in sorted(table_dir.glob("*.json")):
        st = p.stat()
        h.update(f"{p.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:24]


def _build_index(dataroot: Path, version: str) -> dict[str, Any]:
    """Parse the tables and keep the LIDAR_TOP chain of every scene, with resolved poses and file names."""
    table_dir = dataroot / version
    if not table_dir.is_dir():
        raise DatasetError(table_dir, f"table folder of version {version} not found under the dataset root")
    tables = {name: _load_table(table_dir, name) for name in REQUIRED_TABLES}
    paths = {name: table_dir / f"{name}.json" for name in (*REQUIRED_TABLES, "panoptic", "lidarseg")}
    optional = {}
    for name in ("panoptic", "lidarseg"):
        if paths[name].exists():
            optional[name] = _load_table(table_dir, name)

    sensors = _by_token(tables["sensor"], paths["sensor"])
    calib = _by_token(tables["calibrated_sensor"], paths["calibrated_sensor"])
    poses = _by_token(tables["ego_pose"], paths["ego_pose"])
    samples = _by_token(tables["sample"], paths["sample"])
    scenes = tables["scene"]
    scene_tokens = {s["token"] for s in scenes}

    for cs in calib.values():
        if cs["sensor_token"] not in sensors:
            raise DatasetError(
                paths["calibrated_sensor"],
                f"record {cs['token']} points to sensor {cs['sensor_token']} that is not in sensor.json",
            )
    lidar_calib = {tok for tok, cs in calib.items() if sensors[cs["sensor_token"]]["channel"] == LIDAR_CHANNEL}
    if not lidar_calib:
        raise DatasetError(paths["sensor"], f"no {LIDAR_CHANNEL} sensor with a calibrated_sensor record: "
                           "nothing to read")

    lidar: dict[str, dict[str, Any]] = {}
    sd_path = paths["sample_data"]
    for sd in tables["sample_data"]:
        cs_tok = sd["calibrated_sensor_token"]
        if cs_tok not in calib:
            raise DatasetError(
                sd_path,
                f"record {sd['token']} points to calibrated_sensor {cs_tok} that is not in calibrated_sensor.json",
            )
        if cs_tok not in lidar_calib:
            continue
        if sd["ego_pose_token"] not in poses:
            raise DatasetError(
                sd_path, f"record {sd['token']} points to ego_pose {sd['ego_pose_token']} that is not in ego_pose.json"
            )
        if sd["sample_token"] not in samples:
            raise DatasetError(
                sd_path, f"record {sd['token']} points to sample {sd['sample_token']} that is not in sample.json"
            )
        _safe_join(dataroot, sd["filename"], sd_path, sd["token"])
        lidar[sd["token"]] = sd

    labels: dict[str, dict[str, str]] = {"panoptic": {}, "lidarseg": {}}
    for name, records in optional.items():
        for rec in records:
            sd_tok = rec["sample_data_token"]
            if sd_tok not in lidar:
                raise DatasetError(
                    paths[name], f"record {rec['token']} points to sample_data {sd_tok} that is not a LIDAR_TOP record"
                )
            _safe_join(dataroot, rec["filename"], paths[name], rec["token"])
            labels[name][sd_tok] = rec["filename"]

    keyframe_of_sample: dict[str, str] = {}
    for sd in lidar.values():
        if sd["is_key_frame"]:
            if sd["sample_token"] in keyframe_of_sample:
                raise DatasetError(sd_path, f"sample {sd['sample_token']} has two LIDAR_TOP keyframes")
            keyframe_of_sample[sd["sample_token"]] = sd["token"]

    def scan_entry(sd: dict[str, Any]) -> dict[str, Any]:
        cs = calib[sd["calibrated_sensor_token"]]
        ep = poses[sd["ego_pose_token"]]
        return {
            "token": sd["token"],
            "sample_token": sd["sample_token"],
            "timestamp": int(sd["timestamp"]),
            "is_key_frame": bool(sd["is_key_frame"]),
            "filename": sd["filename"],
            "cs_t": list(cs["translation"]),
            "cs_q": list(cs["rotation"]),
            "ep_t": list(ep["translation"]),
            "ep_q": list(ep["rotation"]),
            "panoptic": labels["panoptic"].get(sd["token"]),
            "lidarseg": labels["lidarseg"].get(sd["token"]),
        }

    scene_index: dict[str, Any] = {}
    sample_path = paths["sample"]
    for sc in scenes:
        name = sc["name"]
        if name in scene_index:
            raise DatasetError(paths["scene"], f"scene name {name} appears twice")
        keyframes: list[str] = []
        tok = sc["first_sample_token"]
        seen: set[str] = set()
        while tok:
            if tok not in samples:
                raise DatasetError(sample_path, f"scene {name}: sample {tok} is not in sample.json")
            if tok in seen:
                raise DatasetError(sample_path, f"scene {name}: the sample chain loops at {tok}")
            seen.add(tok)
            smp = samples[tok]
            if smp["scene_token"] != sc["token"]:
                raise DatasetError(sample_path, f"scene {name}: sample {tok} belongs to scene {smp['scene_token']}")
            if tok not in keyframe_of_sample:
                raise DatasetError(
                    sd_path, f"scene {name}: keyframe {len(keyframes)} (sample {tok}) has no LIDAR_TOP keyframe record"
                )
            keyframes.append(keyframe_of_sample[tok])
            if tok == sc["last_sample_token"]:
                break
            tok = smp["next"]
        else:
            raise DatasetError(
                sample_path, f"scene {name}: the sample chain ends before last_sample_token {sc['last_sample_token']}"
            )
        # Sweeps: follow the sensor chain backwards from each keyframe to the previous keyframe.
        sweeps: list[list[dict[str, Any]]] = []
        for kf in keyframes:
            before: list[dict[str, Any]] = []
            prev = lidar[kf]["prev"]
            while prev:
                if prev not in lidar:
                    raise DatasetError(
                        sd_path, f"scene {name}: record {kf} has prev {prev} that is not a LIDAR_TOP record"
                    )
                rec = lidar[prev]
                if rec["is_key_frame"]:
                    break
                before.append(scan_entry(rec))
                prev = rec["prev"]
            sweeps.append(before[::-1])
        scene_index[name] = {
            "token": sc["token"],
            "keyframes": [scan_entry(lidar[k]) for k in keyframes],
            "sweeps": sweeps,
        }
    for smp in samples.values():
        if smp["scene_token"] not in scene_tokens:
            raise DatasetError(
                sample_path, f"sample {smp['token']} points to scene {smp['scene_token']} that is not in scene.json"
            )

    return {
        "format": INDEX_FORMAT,
        "version": version,
        "has_panoptic": "panoptic" in optional,
        "has_lidarseg": "lidarseg" in optional,
        "categories": [{"name": c["name"], "index": c.get("index")} for c in tables["category"]],
        "scenes": scene_index,
    }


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

    def __init__(self, dataroot: str | Path, version: str, *, use_cache: bool = True) -> None:
        self.dataroot = Path(dataroot)
        self.version = version
        if not self.dataroot.is_dir():
            raise DatasetError(self.dataroot, "is a file, not a dataset root" if self.dataroot.exists()
                               else "dataset root not found")
        if version not in VERSIONS:
            log.warning("%s: version %r is not one of %s", self.dataroot, version, ", ".join(VERSIONS))
        table_dir = self.dataroot / version
        if not table_dir.is_dir():
            raise DatasetError(table_dir, f"table folder of version {version} not found under the dataset root")
        self._index = self._load_index(use_cache)

    def _load_index(self, use_cache: bool) -> dict[str, Any]:
        table_dir = self.dataroot / self.version
        cache_file = _cache_root() / f"index-{_tables_key(table_dir)}.json"
        if use_cache and cache_file.exists():
            try:
                with open(cache_file) as f:
                    index = json.load(f)
                if index.get("format") == INDEX_FORMAT and index.get("version") == self.version:
                    NuScenesReader.index_cache_loads += 1
                    return index
            except (OSError, json.JSONDecodeError):
                log.warning("%s: unreadable index cache, rebuilding it", cache_file)
        index = _build_index(self.dataroot, self.version)
        NuScenesReader.index_builds += 1
        if use_cache:
            try:
                cache_file.parent.mkdir(parents=True, exist_ok=True)
                atomic_write_text(cache_file, json.dumps(index), tmp=cache_file.with_suffix(f".tmp{os.getpid()}"))
            except OSError as e:
                log.warning("%s: cannot write the index cache (%s); continuing without it", cache_file, e)
        return index

    @property
    def scene_names(self) -> tuple[str, ...]:
        """Scene names in scene.json order."""
        return tuple(self._index["scenes"])

    @property
    def has_panoptic(self) -> bool:
        return bool(self._index["has_panoptic"])

    @property
    def has_lidarseg(self) -> bool:
        return bool(self._index["has_lidarseg"])

    @property
    def categories(self) -> list[dict[str, Any]]:
        """category.json's records as [{'name', 'index'}], in table order."""
        return list(self._index["categories"])

    def split_scene_names(self, split: str) -> list[str]:
        """The scenes of an official split that this version holds, in the devkit's evaluation order."""
        splits = official_splits()
        if split not in splits:
            raise DatasetError(
                self.dataroot / self.version,
                f"unknown split {split!r}; the official splits are {', '.join(sorted(splits))}",
            )
        present = set(self._index["scenes"])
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
        entry = self._index["scenes"].get(name)
        if entry is None:
            raise DatasetError(self.dataroot / self.version / "scene.json", f"no scene named {name!r}")
        return Scene(
            name=name,
            token=entry["token"],
            keyframes=tuple(self._scan(k) for k in entry["keyframes"]),
            sweeps=tuple(tuple(self._scan(s) for s in group) for group in entry["sweeps"]),
        )

    def scenes(self, names: list[str] | None = None) -> Iterator[Scene]:
        for name in names if names is not None else self.scene_names:
            yield self.scene(name)

    def _pose(self, e: dict[str, Any], prefix: str, table: str) -> np.ndarray:
        """The 4 x 4 transform of a scan's record in `table`, or a DatasetError naming the table and the scan."""
        try:
            return make_transform(e[f"{prefix}_t"], e[f"{prefix}_q"])
        except (ValueError, TypeError) as err:
            raise DatasetError(
                self.dataroot / self.version / table,
                f"the record of sample_data {e['token']} has no usable pose (translation {e[f'{prefix}_t']!r}, "
                f"rotation {e[f'{prefix}_q']!r}: {err})",
            ) from None

    def _scan(self, e: dict[str, Any]) -> Scan:
        root = self.dataroot
        return Scan(
            token=e["token"],
            sample_token=e["sample_token"],
            timestamp=e["timestamp"],
            is_key_frame=e["is_key_frame"],
            path=root / e["filename"],
            sensor_to_ego=self._pose(e, "cs", "calibrated_sensor.json"),
            ego_to_global=self._pose(e, "ep", "ego_pose.json"),
            panoptic_path=root / e["panoptic"] if e["panoptic"] else None,
            lidarseg_path=root / e["lidarseg"] if e["lidarseg"] else None,
        )


def check_scene_names(reader: NuScenesReader, scenes: Sequence[str]) -> None:
    """ConfigError naming every scene the dataset lacks, and what it holds."""
    unknown = [s for s in scenes if s not in set(reader.scene_names)]
    if unknown:
        raise ConfigError(
            f"{reader.dataroot / reader.version}: no scene named {', '.join(map(repr, unknown))}; "
            f"it holds {len(reader.scene_names)} scenes ({', '.join(reader.scene_names[:5])}"
            f"{', ...' if len(reader.scene_names) > 5 else ''})"
        )

"""nuScenes v1.0-trainval's tables at their real size, with no point or label file: what the reader's opening costs.

    python benchmarks/trainval_tables.py --out DIR [--scenes 850] [--keyframes 40] [--seed 0]

`write_trainval_tables` writes, under <root>/<version>/, the tables NuScenesReader reads (scene, sample,
sample_data, ego_pose, calibrated_sensor, sensor, category), log.json, and panoptic.json (one record per LIDAR_TOP
keyframe, so has_panoptic is true). The defaults give what trainval holds: 850 scenes of 40 keyframes, the
LIDAR_TOP at 20 Hz (a keyframe and 9 sweeps per 0.5 s), and the 6 cameras (12 Hz) and 5 radars (13 Hz) sharing
67 records per keyframe, which makes 850 * 40 * (1 + 9 + 67) = 2,618,000 sample_data records (trainval: about
2.63 million) and as many ego poses; 12 calibrated sensors per scene, as trainval's 10,200.

Every sensor has a prev/next chain of its own per scene, whose first record in each keyframe's 0.5 s is its
keyframe; a non-key record belongs to the next sample (the scene's last one after the last keyframe), as in the
synthetic world (lptpipe/data/synth/scene.py). Each LIDAR_TOP keyframe is followed by its sweeps, the last one
too, so a scene's `sweeps` groups hold none before the first keyframe and `sweeps_per_keyframe` before each
other one. The file names are those of the real layout, inside the root; the files themselves are not written.

The two big tables are written record by record, one per line, so memory stays that of one scene's tokens
whatever the size; each table goes in under a temporary name and is renamed when complete. Tokens are md5 hashes
of the seed and the record's place, so the same arguments give the same bytes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import random
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from lptpipe.data.synth import naming
from lptpipe.data.synth.writer import category_records
from lptpipe.errors import ConfigError

LIDAR = "LIDAR_TOP"
KEYFRAME_PERIOD_US = 500_000  # samples at 2 Hz
SCENE_SPACING_US = 100_000_000  # scenes 100 s apart: a 20 s scene never overlaps the next one's timestamps
SCENES_PER_LOG = 12.5  # trainval: 850 scenes recorded in 68 logs
CAMERA_INTRINSIC = [[1266.417203046554, 0.0, 816.2670197447984], [0.0, 1266.417203046554, 491.50706579294757],
                    [0.0, 0.0, 1.0]]


@dataclass(frozen=True)
class Channel:
    name: str
    modality: str
    rate_hz: float
    mount: tuple[float, float, float, float]  # x, y, z (m) and yaw (rad) on the ego car: plausible poses only


CHANNELS = (
    Channel(LIDAR, "lidar", 20.0, (0.985, 0.0, 1.841, -math.pi / 2)),
    Channel("CAM_FRONT", "camera", 12.0, (1.704, 0.016, 1.511, 0.0)),
    Channel("CAM_FRONT_RIGHT", "camera", 12.0, (1.580, -0.499, 1.523, -0.96)),
    Channel("CAM_BACK_RIGHT", "camera", 12.0, (1.049, -0.484, 1.563, -1.92)),
    Channel("CAM_BACK", "camera", 12.0, (0.051, 0.0, 1.577, math.pi)),
    Channel("CAM_BACK_LEFT", "camera", 12.0, (1.052, 0.485, 1.569, 1.92)),
    Channel("CAM_FRONT_LEFT", "camera", 12.0, (1.522, 0.495, 1.510, 0.96)),
    Channel("RADAR_FRONT", "radar", 13.0, (3.412, 0.0, 0.5, 0.0)),
    Channel("RADAR_FRONT_LEFT", "radar", 13.0, (2.422, 0.800, 0.78, 1.54)),
    Channel("RADAR_FRONT_RIGHT", "radar", 13.0, (2.422, -0.800, 0.77, -1.55)),
    Channel("RADAR_BACK_LEFT", "radar", 13.0, (-0.562, 0.628, 0.53, 3.05)),
    Channel("RADAR_BACK_RIGHT", "radar", 13.0, (-0.562, -0.618, 0.53, -3.04)),
)
OTHERS = CHANNELS[1:]
FILE_FORMAT = {"lidar": ("pcd", ".pcd.bin"), "camera": ("jpg", ".jpg"), "radar": ("pcd", ".pcd")}
IMAGE_SIZE = {"camera": (900, 1600)}


def token(seed: int, *parts: object) -> str:
    """32 hex characters, as nuScenes' tokens: a function of the seed and the record's place only."""
    return hashlib.md5("|".join(("trainval-tables", str(seed), *map(str, parts))).encode()).hexdigest()


def per_keyframe_counts(others: int) -> list[int]:
    """How the other sensors share `others` records per keyframe: in proportion to their rates, rounded by largest
    remainder so that the shares add up to exactly `others` (67 gives each camera 6 and the radars 31)."""
    total_rate = sum(c.rate_hz for c in OTHERS)
    exact = [others * c.rate_hz / total_rate for c in OTHERS]
    counts = [math.floor(x) for x in exact]
    by_remainder = sorted(range(len(OTHERS)), key=lambda i: (counts[i] - exact[i], i))
    for i in by_remainder[: others - sum(counts)]:
        counts[i] += 1
    return counts


def _quaternion(yaw: float) -> list[float]:
    return [round(math.cos(yaw / 2), 8), 0.0, 0.0, round(math.sin(yaw / 2), 8)]


class _JsonList:
    """One table written record by record, one per line, under a temporary name until `commit`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
        self.count = 0
        self._file: TextIO = open(self.tmp, "w", encoding="utf-8", buffering=1 << 20)  # closed by commit/discard

    def add(self, record: dict[str, Any]) -> None:
        self._file.write(("[\n" if self.count == 0 else ",\n") + json.dumps(record, ensure_ascii=False))
        self.count += 1

    def commit(self) -> None:
        self._file.write("\n]\n" if self.count else "[]\n")
        self._file.close()
        os.replace(self.tmp, self.path)

    def discard(self) -> None:
        self._file.close()
        self.tmp.unlink(missing_ok=True)


@contextmanager
def _tables(table_dir: Path, names: tuple[str, ...]) -> Iterator[dict[str, _JsonList]]:
    """The tables, all renamed into place when the block ends, none of them (and no temporary file) on a failure:
    a half-written set must not look like tables that a reader could open."""
    tables: dict[str, _JsonList] = {}
    try:
        for name in names:
            tables[name] = _JsonList(table_dir / f"{name}.json")
        yield tables
        for table in tables.values():
            table.commit()
    except BaseException:
        for table in tables.values():
            table.discard()
        raise


def _scene_names(version: str, scenes: int) -> list[str]:
    """The official names (so that the split lists find them) as far as the version has them, else numbered ones."""
    try:
        names = naming.scene_names(version, scenes)
        pool = naming.scene_names(version, None)
    except ConfigError:  # a version or a count beyond the official lists: any unique names do
        return [f"scene-{i + 1:04d}" for i in range(scenes)]
    if len(names) < scenes:
        # naming takes a fifth of the scenes from val, whose 150 run out above 750 scenes (850 gives 830 names):
        # the rest come from the scenes it left out, in name order.
        chosen = set(names)
        names = sorted([*names, *[n for n in pool if n not in chosen][: scenes - len(names)]])
    return names


def _write_scene(t: dict[str, _JsonList], *, seed: int, version: str, index: int, name: str, log_token: str,
                 logfile: str, keyframes: int, sweeps: int, other_counts: list[int],
                 sensor_tokens: dict[str, str]) -> None:
    rng = random.Random(token(seed, "scene-pose", index))
    start_us = naming.TIME_BASE_US + index * SCENE_SPACING_US
    x0, y0 = rng.uniform(-2000.0, 2000.0), rng.uniform(-2000.0, 2000.0)
    heading = rng.uniform(-math.pi, math.pi)
    speed = rng.uniform(2.0, 12.0)  # m/s
    turn = rng.choice((-1.0, 1.0)) * rng.uniform(0.005, 0.05)  # rad/s: never 0, so the arc below is defined

    def ego_pose(sd_token: str, timestamp: int) -> None:
        s = (timestamp - start_us) / 1e6
        yaw = heading + turn * s
        x = x0 + speed / turn * (math.sin(yaw) - math.sin(heading))
        y = y0 - speed / turn * (math.cos(yaw) - math.cos(heading))
        # nuScenes gives ego_pose the token of its sample_data record.
        t["ego_pose"].add({"token": sd_token, "timestamp": timestamp, "rotation": _quaternion(yaw),
                           "translation": [round(x, 6), round(y, 6), 0.0]})

    scene_token = token(seed, "scene", index)
    samples = [token(seed, "sample", index, k) for k in range(keyframes)]
    key_us = [start_us + k * KEYFRAME_PERIOD_US for k in range(keyframes)]
    t["scene"].add({"token": scene_token, "log_token": log_token, "nbr_samples": keyframes,
                    "first_sample_token": samples[0], "last_sample_token": samples[-1], "name": name,
                    "description": f"Tables-only trainval scene {index} (no point files)."})
    for k in range(keyframes):
        t["sample"].add({"token": samples[k], "timestamp": key_us[k], "scene_token": scene_token,
                         "prev": samples[k - 1] if k else "", "next": samples[k + 1] if k + 1 < keyframes else ""})

    for c, (channel, per_key) in enumerate(zip(CHANNELS, [1 + sweeps, *other_counts], strict=True)):
        cs_token = token(seed, "calibrated_sensor", index, channel.name)
        x, y, z, yaw = channel.mount
        t["calibrated_sensor"].add({
            "token": cs_token, "sensor_token": sensor_tokens[channel.name], "translation": [x, y, z],
            "rotation": _quaternion(yaw),
            "camera_intrinsic": CAMERA_INTRINSIC if channel.modality == "camera" else [],
        })
        if per_key == 0:
            continue
        fileformat, ext = FILE_FORMAT[channel.modality]
        height, width = IMAGE_SIZE.get(channel.modality, (0, 0))
        step_us = KEYFRAME_PERIOD_US // per_key
        # The sensors do not fire together: each channel starts a few milliseconds after the LIDAR_TOP keyframe.
        offset_us = c * 3_125
        n = keyframes * per_key
        chain = [token(seed, "sample_data", index, channel.name, j) for j in range(n)]
        for j, sd_token in enumerate(chain):
            k, within = divmod(j, per_key)
            key = within == 0
            timestamp = key_us[k] + offset_us + within * step_us
            t["sample_data"].add({
                "token": sd_token,
                "sample_token": samples[k if key else min(k + 1, keyframes - 1)],
                "ego_pose_token": sd_token,
                "calibrated_sensor_token": cs_token,
                "timestamp": timestamp,
                "fileformat": fileformat,
                "is_key_frame": key,
                "height": height,
                "width": width,
                "filename": f"{'samples' if key else 'sweeps'}/{channel.name}/{logfile}__{channel.name}__"
                            f"{timestamp}{ext}",
                "prev": chain[j - 1] if j else "",
                "next": chain[j + 1] if j + 1 < n else "",
            })
            ego_pose(sd_token, timestamp)
            if key and channel.name == LIDAR:
                t["panoptic"].add({"token": token(seed, "panoptic", index, k), "sample_data_token": sd_token,
                                   "filename": f"panoptic/{version}/{sd_token}_panoptic.npz"})


def write_trainval_tables(root: Path, version: str = "v1.0-trainval", scenes: int = 850, keyframes: int = 40,
                          sweeps_per_keyframe: int = 9, other_sensors_per_keyframe: int = 67,
                          seed: int = 0) -> dict[str, int]:
    """Write the tables under root/version/ (replacing those there) and return the records per table."""
    for what, value, least in (("scenes", scenes, 1), ("keyframes", keyframes, 1),
                               ("sweeps_per_keyframe", sweeps_per_keyframe, 0),
                               ("other_sensors_per_keyframe", other_sensors_per_keyframe, 0), ("seed", seed, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < least:
            raise ValueError(f"{what} must be an integer of at least {least}, got {value!r}")
    if 1 + sweeps_per_keyframe > KEYFRAME_PERIOD_US // 1000:
        raise ValueError(f"sweeps_per_keyframe {sweeps_per_keyframe}: the scans of a 0.5 s keyframe period would "
                         f"come less than 1 ms apart")
    table_dir = Path(root) / version
    table_dir.mkdir(parents=True, exist_ok=True)
    names = _scene_names(version, scenes)
    other_counts = per_keyframe_counts(other_sensors_per_keyframe)
    sensor_tokens = {c.name: token(seed, "sensor", c.name) for c in CHANNELS}
    n_logs = max(1, round(scenes / SCENES_PER_LOG))
    big = ("log", "scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "panoptic")
    with _tables(table_dir, (*big, "sensor", "category")) as t:
        for c in CHANNELS:
            t["sensor"].add({"token": sensor_tokens[c.name], "channel": c.name, "modality": c.modality})
        for rec in category_records():
            t["category"].add(rec)
        logs = []
        for i in range(n_logs):
            location, _, vehicle, utc = naming.LOCATIONS[i % len(naming.LOCATIONS)]
            start_us = naming.TIME_BASE_US + i * scenes * SCENE_SPACING_US // n_logs
            logs.append((token(seed, "log", i), naming.log_name(vehicle, utc, start_us)))
            t["log"].add({"token": logs[-1][0], "logfile": logs[-1][1], "vehicle": vehicle,
                          "date_captured": naming.date_captured(utc, start_us), "location": location})
        for index, name in enumerate(names):
            log_token, logfile = logs[index * n_logs // scenes]
            _write_scene(t, seed=seed, version=version, index=index, name=name, log_token=log_token,
                         logfile=logfile, keyframes=keyframes, sweeps=sweeps_per_keyframe,
                         other_counts=other_counts, sensor_tokens=sensor_tokens)
    return {name: table.count for name, table in t.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True, help="dataset root: the tables go under OUT/VERSION/")
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--scenes", type=int, default=850)
    parser.add_argument("--keyframes", type=int, default=40)
    parser.add_argument("--sweeps-per-keyframe", type=int, default=9)
    parser.add_argument("--other-sensors-per-keyframe", type=int, default=67)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    try:
        counts = write_trainval_tables(args.out, args.version, args.scenes, args.keyframes, args.sweeps_per_keyframe,
                                       args.other_sensors_per_keyframe, args.seed)
    except ValueError as e:
        parser.error(str(e))
    seconds = time.perf_counter() - t0
    table_dir = args.out / args.version
    for name, n in counts.items():
        size = (table_dir / f"{name}.json").stat().st_size
        print(f"{name:>18}  {n:>10,} records  {size / 2**20:>9.1f} MiB")
    print(f"written to {table_dir} in {seconds:.1f} s", file=sys.stderr)


if __name__ == "__main__":
    main()

"""Writing a synthetic dataset in the nuScenes v1.0 layout, byte for byte reproducibly.

Tables: the 13 nuScenes tables plus lidarseg.json and panoptic.json (not for v1.0-test), written as
JSON lists, one record per line, streamed scene by scene (records in a fixed order, floats rounded
before they are used anywhere). Files:
samples/ and sweeps/LIDAR_TOP/*.pcd.bin (float32 x, y, z, intensity, ring), lidarseg/<version>/
*_lidarseg.bin (uint8), panoptic/<version>/*_panoptic.npz (key `data`, uint16; the zip entry carries
a fixed date, so repeated runs give identical bytes), maps/*.png (8-bit grey, written by hand: 255 on
driveable surface).
"""

from __future__ import annotations

import io
import json
import struct
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from lptpipe.data.synth import classes as C
from lptpipe.data.synth.naming import fixed_token

ATTRIBUTES = (
    ("vehicle.moving", "Vehicle is moving."),
    ("vehicle.stopped", "Vehicle, with a driver or rider in or on it, is stationary but about to move."),
    ("vehicle.parked", "Vehicle is stationary with no one in it and not about to move."),
    ("cycle.with_rider", "There is someone on the bicycle or motorcycle."),
    ("cycle.without_rider", "There is nobody on the bicycle or motorcycle."),
    ("pedestrian.sitting_lying_down", "The human is sitting or lying down."),
    ("pedestrian.standing", "The human is standing."),
    ("pedestrian.moving", "The human is moving."),
)
VISIBILITY = (
    ("1", "v0-40", "visibility of whole object is between 0 and 40%"),
    ("2", "v40-60", "visibility of whole object is between 40 and 60%"),
    ("3", "v60-80", "visibility of whole object is between 60 and 80%"),
    ("4", "v80-100", "visibility of whole object is between 80 and 100%"),
)
ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def category_records() -> list[dict[str, Any]]:
    """category.json with the 32 general classes and their `index`, as the lidarseg download ships it."""
    return [
        {
            "token": fixed_token("category", name),
            "name": name,
            "description": f"Synthetic Panoptic nuScenes class {name} (general index {i}).",
            "index": i,
        }
        for i, name in enumerate(C.GENERAL_NAMES)
    ]


def attribute_records() -> list[dict[str, Any]]:
    return [{"token": fixed_token("attribute", n), "name": n, "description": d} for n, d in ATTRIBUTES]


def visibility_records() -> list[dict[str, Any]]:
    return [{"description": d, "token": t, "level": lv} for t, lv, d in VISIBILITY]


def visibility_token(num_points: int) -> str:
    """A LiDAR proxy of nuScenes' camera visibility levels, from the points an object gets."""
    return "4" if num_points >= 50 else "3" if num_points >= 15 else "2" if num_points >= 5 else "1"


def write_npz(path: Path, data: np.ndarray) -> None:
    """What np.savez_compressed(path, data=data) writes, with a fixed zip date so the bytes repeat."""
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.ascontiguousarray(data), allow_pickle=False)
    info = zipfile.ZipInfo("data.npy", date_time=ZIP_DATE)
    info.compress_type = zipfile.ZIP_DEFLATED
    info.external_attr = 0o644 << 16
    info.create_system = 3
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(info, buf.getvalue(), compress_type=zipfile.ZIP_DEFLATED, compresslevel=6)


def write_png_grey(path: Path, image: np.ndarray) -> None:
    """An 8-bit greyscale PNG (no filter, zlib level 1: the masks are mostly flat): minimal and deterministic."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    h, w = image.shape
    raw = np.zeros((h, w + 1), np.uint8)
    raw[:, 1:] = image

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    data = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw.tobytes(), 1))
        + chunk(b"IEND", b"")
    )
    path.write_bytes(data)


def write_table(path: Path, records: list[dict[str, Any]]) -> None:
    """A JSON list with one record per line (json's fast encoder, readable and diff-friendly)."""
    body = ",\n".join(json.dumps(r, ensure_ascii=False) for r in records)
    path.write_text(f"[\n{body}\n]\n" if records else "[]\n")


def round_list(values, digits: int) -> list[float]:
    return [round(float(v), digits) + 0.0 for v in values]


class _TableStream:
    """A JSON table written record by record (one per line), so memory stays bounded by one scene."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, "w", encoding="utf-8")  # closed in close()
        self._count = 0

    def add(self, record: dict[str, Any]) -> None:
        self._file.write(("[\n" if self._count == 0 else ",\n") + json.dumps(record, ensure_ascii=False))
        self._count += 1

    def close(self) -> None:
        self._file.write("\n]\n" if self._count else "[]\n")
        self._file.close()


class DatasetWriter:
    """Writes files as they come and streams the table records; `finish` closes the tables."""

    STREAMED = (
        "log",
        "map",
        "scene",
        "sample",
        "sample_data",
        "ego_pose",
        "calibrated_sensor",
        "instance",
        "sample_annotation",
        "lidarseg",
        "panoptic",
    )

    def __init__(self, root: Path, version: str, labelled: bool) -> None:
        self._init_files(root, version, labelled)
        names = [n for n in self.STREAMED if labelled or n not in ("lidarseg", "panoptic")]
        self._tables = {n: _TableStream(root / version / f"{n}.json") for n in names}

    def _init_files(self, root: Path, version: str, labelled: bool) -> None:
        self.root = root
        self.version = version
        self.labelled = labelled
        self.sensor_token = fixed_token("sensor", "LIDAR_TOP")
        self.category_token = {c["index"]: c["token"] for c in category_records()}
        self.attribute_token = {n: fixed_token("attribute", n) for n, _ in ATTRIBUTES}
        for sub in ("samples/LIDAR_TOP", "sweeps/LIDAR_TOP", "maps", version):
            (root / sub).mkdir(parents=True, exist_ok=True)
        if labelled:
            for sub in (f"lidarseg/{version}", f"panoptic/{version}"):
                (root / sub).mkdir(parents=True, exist_ok=True)

    def add(self, table: str, record: dict[str, Any]) -> None:
        self._tables[table].add(record)

    def replay(self, records: list[tuple[str, dict[str, Any]]]) -> None:
        """Stream the table records a RecordingWriter kept, in their order."""
        for table, record in records:
            self.add(table, record)

    def scan_filename(self, logfile: str, timestamp: int, key: bool) -> str:
        folder = "samples" if key else "sweeps"
        return f"{folder}/LIDAR_TOP/{logfile}__LIDAR_TOP__{timestamp}.pcd.bin"

    def write_scan(self, filename: str, points: np.ndarray) -> None:
        (self.root / filename).write_bytes(np.ascontiguousarray(points, dtype="<f4").tobytes())

    def write_labels(self, sd_token: str, lidarseg: np.ndarray, panoptic: np.ndarray) -> None:
        seg_name = f"lidarseg/{self.version}/{sd_token}_lidarseg.bin"
        pan_name = f"panoptic/{self.version}/{sd_token}_panoptic.npz"
        (self.root / seg_name).write_bytes(np.ascontiguousarray(lidarseg, dtype=np.uint8).tobytes())
        write_npz(self.root / pan_name, panoptic.astype(np.uint16))
        self.add("lidarseg", {"token": sd_token, "sample_data_token": sd_token, "filename": seg_name})
        self.add("panoptic", {"token": sd_token, "sample_data_token": sd_token, "filename": pan_name})

    def write_map(self, filename: str, mask: np.ndarray) -> None:
        write_png_grey(self.root / filename, mask)

    def close(self) -> None:
        """Close the streamed tables (also after a failure, so no file handle stays open)."""
        for table in self._tables.values():
            if not table._file.closed:
                table.close()

    def finish(self) -> None:
        table_dir = self.root / self.version
        write_table(table_dir / "category.json", category_records())
        write_table(table_dir / "attribute.json", attribute_records())
        write_table(table_dir / "visibility.json", visibility_records())
        write_table(
            table_dir / "sensor.json", [{"token": self.sensor_token, "channel": "LIDAR_TOP", "modality": "lidar"}]
        )
        self.close()


class RecordingWriter(DatasetWriter):
    """What a worker process of a parallel synth writes one scene with: its files go into the dataset folder
    itself (every scene's file names are its own), its table records are kept in order, for the parent's
    DatasetWriter to replay. Scenes replayed in their order give the tables a sequential run writes."""

    def __init__(self, root: Path, version: str, labelled: bool) -> None:
        self._init_files(root, version, labelled)
        self.records: list[tuple[str, dict[str, Any]]] = []

    def add(self, table: str, record: dict[str, Any]) -> None:
        self.records.append((table, record))

    def close(self) -> None:
        pass  # no tables of its own

    def finish(self) -> None:
        raise TypeError("a RecordingWriter writes no tables: its parent's DatasetWriter replays its records")

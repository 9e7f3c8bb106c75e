"""The ground-truth 3D boxes of a scene's keyframes, from sample_annotation.json (with instance.json and
category.json for each box's class).

NuScenesReader does not read these tables: the pipeline needs no boxes, and sample_annotation.json is the largest
table after sample_data.json. They are read here on demand, for the viewer (lptpipe view), and only the records of
the samples asked for are checked, field by field as the reader checks its own tables (lptpipe/data/tables.py):
ANNOTATION_FIELDS and INSTANCE_FIELDS, kept out of tables.py FIELDS, which lists what the reader reads.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lptpipe.data.tables import QUATERNION, TOKEN, VECTOR3, Field, Table

ANNOTATION_FIELDS = (
    Field("token", TOKEN),
    Field("sample_token", TOKEN, names="sample"),
    Field("instance_token", TOKEN, names="instance"),
    Field("translation", VECTOR3),
    Field("size", VECTOR3),
    Field("rotation", QUATERNION),
)
INSTANCE_FIELDS = (Field("token", TOKEN), Field("category_token", TOKEN, names="category"))


@dataclass(frozen=True)
class Boxes:
    """The annotated boxes of one sample, in the global frame, as nuScenes gives them."""

    centers: np.ndarray  # (M, 3) float64, metres
    sizes: np.ndarray  # (M, 3) float64: width, length, height (nuScenes' order)
    rotations: np.ndarray  # (M, 4) float64: w, x, y, z
    categories: tuple[str, ...]  # general category name of each box

    def __len__(self) -> int:
        return len(self.categories)


def empty_boxes() -> Boxes:
    return Boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), ())


def has_boxes(dataroot: Path, version: str) -> bool:
    """Whether the version holds box annotations (the test split has none)."""
    return (Path(dataroot) / version / "sample_annotation.json").is_file()


def load_boxes(dataroot: Path, version: str, sample_tokens: Collection[str]) -> dict[str, Boxes]:
    """The boxes of each of these samples (a sample without any gets empty Boxes), in table order.

    DatasetError naming the table and the record where a field used is missing or malformed, or a token names
    nothing."""
    table_dir = Path(dataroot) / version
    annotations = Table.load(table_dir, "sample_annotation")
    instances = Table.load(table_dir, "instance")
    categories = Table.load(table_dir, "category")
    wanted = set(sample_tokens)
    records = [r for r in annotations.records if isinstance(r.get("sample_token"), str) and r["sample_token"] in wanted]
    annotations.check(records, fields=ANNOTATION_FIELDS)
    grouped: dict[str, list[tuple[list[float], list[float], list[float], str]]] = {t: [] for t in wanted}
    for rec in records:
        instance = annotations.follow(rec, "instance_token", instances)
        instances.check([instance], fields=INSTANCE_FIELDS)
        category = instances.follow(instance, "category_token", categories)
        categories.check([category], only=("name",))
        grouped[rec["sample_token"]].append((rec["translation"], rec["size"], rec["rotation"], category["name"]))
    return {token: _as_boxes(rows) for token, rows in grouped.items()}


def _as_boxes(rows: list[tuple[list[float], list[float], list[float], str]]) -> Boxes:
    if not rows:
        return empty_boxes()
    centers, sizes, rotations, names = zip(*rows, strict=True)
    return Boxes(np.array(centers, dtype=np.float64), np.array(sizes, dtype=np.float64),
                 np.array(rotations, dtype=np.float64), tuple(names))

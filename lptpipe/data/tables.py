"""The nuScenes tables as NuScenesReader reads them: each table's fields, the JSON shape each must have, and what
its tokens name.

`Table.load` reads one <version>/<name>.json and refuses, as a DatasetError naming the file, anything that is not a
list of JSON objects each with a token of its own (a non-empty string, no two alike). `Table.check` then checks the
fields of FIELDS on the records the reader uses, `Table.follow` a token field to the record it names, and
`check_chains` the prev/next chains; every refusal names the file, the record and the field, in one line:

    <root>/v1.0-mini/ego_pose.json: record 1a2b...: 'translation' must be a list of 3 finite numbers, got null

Fields the reader does not use are not looked at, so an unknown field, or one of the devkit's that lptpipe has no
use for, is no error.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lptpipe.errors import DatasetError

ALLOW_SYMLINKS_OPTION = "--allow-symlinks-outside"
ALLOW_SYMLINKS_HELP = (
    "Read the dataset's files where a symbolic link inside its root takes them out of it (samples/ kept on another "
    "disk, say). Without it they are refused, so that a table cannot make lptpipe read arbitrary files; a file name "
    "that is absolute or holds '..' is refused either way."
)

_MISSING = object()
_LARGEST_FLOAT = 1.7976931348623157e308


def _is_number(x: Any) -> bool:
    """A finite JSON number (float() of it is finite; bool, a subclass of int, is no number here)."""
    t = type(x)
    return (t is float and x - x == 0.0) or (t is int and -_LARGEST_FLOAT <= x <= _LARGEST_FLOAT)


def _is_vector3(v: Any) -> bool:
    return type(v) is list and len(v) == 3 and _is_number(v[0]) and _is_number(v[1]) and _is_number(v[2])


def _is_quaternion(v: Any) -> bool:
    """4 finite numbers of a norm that make_transform can divide by (lptpipe/geometry/transforms.py)."""
    if not (type(v) is list and len(v) == 4 and all(_is_number(x) for x in v)):
        return False
    w, x, y, z = (float(c) for c in v)
    norm = math.sqrt(w * w + x * x + y * y + z * z)  # as quaternion_to_matrix computes it, and its bound
    return 1e-12 <= norm < math.inf


def _is_text(v: Any) -> bool:
    # Printable: a token or a name goes into messages, which are one line each.
    return type(v) is str and v != "" and v.isprintable()


def _is_scene_name(v: Any) -> bool:
    # A scene's name names its folder in a work dir: no separator, no "." or "..".
    return _is_text(v) and v not in (".", "..") and not any(c in v for c in "/\\")


@dataclass(frozen=True)
class Kind:
    """A JSON shape: `ok(value)` says whether a value has it, `expected` says it in words for the message."""

    expected: str
    ok: Callable[[Any], bool]


TOKEN = Kind("a non-empty string of printable characters", _is_text)
LINK = Kind('a token (a string of printable characters), or "" at the end of a chain',
            lambda v: v == "" or _is_text(v))
TEXT = TOKEN  # a name or a channel: the same shape as a token
SCENE_NAME = Kind("a non-empty printable name without '/' or '\\', not '.' or '..'", _is_scene_name)
FILE_NAME = Kind("a non-empty file name without NUL", lambda v: type(v) is str and v != "" and
                 "\x00" not in v)
INTEGER = Kind("an integer", lambda v: type(v) is int)
COUNT = Kind("a non-negative integer", lambda v: type(v) is int and v >= 0)
COUNT_OR_NULL = Kind("a non-negative integer or null", lambda v: v is None or (type(v) is int and v >= 0))
BOOLEAN = Kind("true or false", lambda v: type(v) is bool)
VECTOR3 = Kind("a list of 3 finite numbers", _is_vector3)
QUATERNION = Kind("a list of 4 finite numbers [w, x, y, z] of norm 1e-12 or more", _is_quaternion)


@dataclass(frozen=True)
class Field:
    """A field the reader uses: its JSON shape, whether a record may lack it, and the table its token names."""

    name: str
    kind: Kind
    required: bool = True
    names: str | None = None  # the table a token field points into (LINK: "" points nowhere, and may)


FIELDS: dict[str, tuple[Field, ...]] = {
    "scene": (
        Field("token", TOKEN),
        Field("name", SCENE_NAME),
        Field("first_sample_token", TOKEN, names="sample"),
        Field("last_sample_token", TOKEN, names="sample"),
        Field("nbr_samples", COUNT),
    ),
    "sample": (
        Field("token", TOKEN),
        Field("timestamp", INTEGER),
        Field("scene_token", TOKEN, names="scene"),
        Field("prev", LINK, names="sample"),
        Field("next", LINK, names="sample"),
    ),
    "sample_data": (
        Field("token", TOKEN),
        Field("sample_token", TOKEN, names="sample"),
        Field("ego_pose_token", TOKEN, names="ego_pose"),
        Field("calibrated_sensor_token", TOKEN, names="calibrated_sensor"),
        Field("filename", FILE_NAME),
        Field("timestamp", INTEGER),
        Field("is_key_frame", BOOLEAN),
        Field("prev", LINK, names="sample_data"),
        Field("next", LINK, names="sample_data"),
    ),
    "ego_pose": (Field("token", TOKEN), Field("translation", VECTOR3), Field("rotation", QUATERNION)),
    "calibrated_sensor": (
        Field("token", TOKEN),
        Field("sensor_token", TOKEN, names="sensor"),
        Field("translation", VECTOR3),
        Field("rotation", QUATERNION),
    ),
    "sensor": (Field("token", TOKEN), Field("channel", TEXT)),
    "category": (Field("token", TOKEN), Field("name", TEXT), Field("index", COUNT_OR_NULL, required=False)),
    "panoptic": (Field("token", TOKEN), Field("sample_data_token", TOKEN, names="sample_data"),
                 Field("filename", FILE_NAME)),
    "lidarseg": (Field("token", TOKEN), Field("sample_data_token", TOKEN, names="sample_data"),
                 Field("filename", FILE_NAME)),
}


def shown(value: Any, limit: int = 60) -> str:
    """A JSON value as the table spells it (null, true, NaN, "..."), cut to `limit` characters, on one line."""
    text = json.dumps(value, ensure_ascii=True)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _label(rec: Mapping[str, Any] | None, index: int | None) -> str:
    token = rec.get("token") if isinstance(rec, Mapping) else None
    if TOKEN.ok(token):
        return f"record {token}"
    return f"record {index}" if index is not None else "a record"


@dataclass(frozen=True)
class Table:
    """One table as read: its file, its records in file order, and each record by its token."""

    name: str
    path: Path
    records: list[dict[str, Any]]
    by_token: dict[str, dict[str, Any]]

    @classmethod
    def load(cls, table_dir: Path, name: str) -> Table:
        """<table_dir>/<name>.json: a list of objects, each with a token of its own; DatasetError otherwise."""
        path = table_dir / f"{name}.json"
        try:
            with open(path, "rb") as f:
                records = json.load(f)
        except FileNotFoundError as e:
            raise DatasetError(path, "table missing") from e
        except OSError as e:
            raise DatasetError(path, f"cannot read the table ({e.strerror or e})") from e
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(path, f"not valid JSON ({e})") from e
        except RecursionError:
            raise DatasetError(path, "not valid JSON for a table (nested too deeply to read)") from None
        if not isinstance(records, list):
            raise DatasetError(path, f"a table must be a JSON list of records, got {type(records).__name__}")
        table = cls(name, path, records, {})
        for i, rec in enumerate(records):
            if not isinstance(rec, dict):
                raise table.error(None, f"must be a JSON object, got {shown(rec)}", index=i)
            token = rec.get("token", _MISSING)
            if token is _MISSING:
                raise table.error(rec, "'token' is missing", index=i)
            if not TOKEN.ok(token):
                raise table.error(rec, f"'token' must be {TOKEN.expected}, got {shown(token)}", index=i)
            if token in table.by_token:
                first = next(j for j, r in enumerate(records) if r is table.by_token[token])
                raise table.error(rec, f"token appears twice in the table (records {first} and {i}); tokens must "
                                       "be unique", index=i)
            table.by_token[token] = rec
        return table

    def error(self, rec: Mapping[str, Any] | None, problem: str, *, index: int | None = None) -> DatasetError:
        """'<table file>: record <token>: <problem>' (the record's position where it has no usable token)."""
        return DatasetError(self.path, f"{_label(rec, index)}: {problem}")

    def check(self, records: Iterable[dict[str, Any]] | None = None, only: Iterable[str] | None = None,
              fields: Iterable[Field] | None = None) -> None:
        """Every field of FIELDS (or those named in `only`) of these records (default: all) has its shape.
        fields: those to check instead of FIELDS', for a table that the reader does not read (annotations.py)."""
        wanted = None if only is None else set(only)
        fields = [f for f in (FIELDS[self.name] if fields is None else fields)
                  if f.name != "token" and (wanted is None or f.name in wanted)]
        for rec in self.records if records is None else records:
            for f in fields:
                value = rec.get(f.name, _MISSING)
                if value is _MISSING:
                    if f.required:
                        raise self.error(rec, f"{f.name!r} is missing (it must be {f.kind.expected})")
                elif not f.kind.ok(value):
                    raise self.error(rec, f"{f.name!r} must be {f.kind.expected}, got {shown(value)}")

    def follow(self, rec: Mapping[str, Any], field: str, target: Table | Mapping[str, dict[str, Any]],
               what: str | None = None) -> dict[str, Any] | None:
        """The record that a checked token field names (None for a "" link), or a DatasetError where it names
        none. target: a table, or a subset of one by token, which `what` then describes ('a LIDAR_TOP record')."""
        token = rec[field]
        if token == "":
            return None
        found = (target.by_token if isinstance(target, Table) else target).get(token)
        if found is None:
            into = target.name if isinstance(target, Table) else next(f.names for f in FIELDS[self.name]
                                                                      if f.name == field)
            raise self.error(rec, f"{field!r} names {into} {token}, which is not "
                                  f"{what or 'a record'} of {into}.json")
        return found


def check_chains(table: Table, members: Mapping[str, dict[str, Any]], what: str) -> None:
    """The prev/next chains of `members` (records of `table` by token, prev and next checked as links): each
    link names a member or is "", the two directions agree (a.next is b exactly where b.prev is a), and no chain
    loops. Then every chain runs from a record with prev "" to one with next "", and following one ends.
    `what`: the members in words, for the message ('a LIDAR_TOP record')."""
    for rec in members.values():  # first the links to nowhere, each named as such
        table.follow(rec, "prev", members, what)
        table.follow(rec, "next", members, what)
    for token, rec in members.items():
        for field, back in (("next", "prev"), ("prev", "next")):
            other = members.get(rec[field])
            if other is not None and other[back] != token:
                raise table.error(rec, f"{field!r} names {other['token']}, whose {back!r} is {shown(other[back])}, "
                                       f"not this record: the prev/next chain is broken")
    # With the directions agreeing, every record has at most one predecessor, so a chain is a line (reached
    # from its head, the record with prev "") or a loop (no head at all).
    on_line: set[str] = set()
    for head, rec in members.items():
        if rec["prev"] == "":
            token = head
            while token:
                on_line.add(token)
                token = members[token]["next"]
    if len(on_line) < len(members):
        rec = next(r for t, r in members.items() if t not in on_line)
        raise table.error(rec, "its prev/next chain loops: following 'next' from it comes back to it, and no "
                               "record of the chain has prev \"\"")


def outside_link(root: Path, rel: Path) -> str:
    """The first symbolic link on root/rel that leads out of the root, as 'the symbolic link <link> -> <target>':
    what the nuScenes and the SemanticKITTI readers name when they refuse a path."""
    inside = root.resolve()
    for i in range(1, len(rel.parts) + 1):
        p = root.joinpath(*rel.parts[:i])
        try:
            if p.is_symlink() and not p.resolve().is_relative_to(inside):
                return f"the symbolic link {p} -> {os.readlink(p)}"
        except (OSError, RuntimeError):
            break
    return "a symbolic link"

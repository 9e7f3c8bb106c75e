"""Seeded random damage to a tiny synthetic dataset: NuScenesReader ends every case in a DatasetError, one line that
names the file, or in a correct load where the damage is harmless; never another exception, never a hang.

Each case is one seed (test id seed-NNNN, so `pytest tests/data/test_data_reader_fuzz.py -k seed-0042` replays it).
The seed picks an entry of PLAN (a table or a scan or label file, and what to do to it) and the details (which
record, which field, which value). The dataset is made once, with two scenes of three keyframes and their sweeps;
each case writes the damaged file into a fresh folder that hard-links every other file, and opens it with
use_cache=False. A table case opens the reader; a scan or label case then loads the damaged scan and its labels.

What the reader must do is decided from the damage: a required field deleted or of another type, a token twice or
naming nothing, a loop, truncated JSON, a scan whose size is no whole number of points: refused, the message naming
the damaged file (and the record and the field where there is one); an unknown field added, or a field the reader
does not use changed: the same index as the undamaged dataset. Which fields the reader uses, and whether a new value
fits one, come from lptpipe/data/tables.py FIELDS (a null category index is allowed: changing an integer index to
null is no damage). Every scene of a dataset that opens is read whole, so an index that holds an unusable pose fails.
"""

from __future__ import annotations

import copy
import io
import json
import os
import random
import shutil
import signal
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from lptpipe.data.npz import read_npz_array
from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.data.tables import FIELDS
from lptpipe.errors import DatasetError, LptpipeError

VERSION = "v1.0-mini"
CASES = 640
CASE_SECONDS = 10  # a case that takes longer hangs: the reader must end every case quickly (each takes ~20 ms)

READ_TABLES = tuple(FIELDS)  # the tables the reader reads
UNREAD_TABLES = ("instance", "sample_annotation", "log", "map")  # there, but of no use to LiDAR panoptic tracking

# A value of every JSON type; a type change picks one of another Python type than the field's value.
VALUES: tuple[Any, ...] = (None, True, False, 0, -7, 2**70, 1.5, -0.0, float("nan"), float("inf"), "", "x", "\n",
                           "0" * 32, [], [1, 2, 3], [0.0, 0.0, 0.0, 0.0], {}, {"token": "x"})

REFUSED, LOADS, LOADS_OTHERWISE, EITHER = "refused", "loads", "loads otherwise", "either"


@dataclass(frozen=True)
class Pristine:
    root: Path
    tables: dict[str, list[dict[str, Any]]]  # every table of the version, as parsed
    index: dict[str, Any]  # NuScenesReader(root).index_entries()


@pytest.fixture(scope="module")
def pristine(tmp_path_factory: pytest.TempPathFactory) -> Pristine:
    from lptpipe.data.synth import make_dataset

    root = make_dataset(tmp_path_factory.mktemp("fuzz") / "nuscenes", version=VERSION, seed=0, scenes=2,
                        keyframes=3, sweeps=True)
    tables = {p.stem: json.loads(p.read_text()) for p in (root / VERSION).glob("*.json")}
    index = NuScenesReader(root, VERSION, use_cache=False).index_entries()
    assert sum(len(e["keyframes"]) for e in index.values()) == 6
    assert sum(len(g) for e in index.values() for g in e["sweeps"]) > 0  # the sweep chains are there
    return Pristine(root, tables, index)


# ------------------------------------------------------------------------------------------------------------
# The damage: each returns what the reader must do, and what its message must hold where it refuses


@dataclass
class Case:
    """One damaged dataset: which file, its new content, what the reader must do and what its message says."""

    file: str  # relative to the dataset root
    content: bytes | None  # None: the file is deleted
    expect: str  # REFUSED, LOADS (the same scenes as the pristine dataset), LOADS_OTHERWISE (other scenes) or EITHER
    says: tuple[str, ...] = ()  # what a refusal's message must hold
    scan: tuple[str, int] | None = None  # (scene, keyframe) whose scan and labels are loaded; None: table case
    sweep: bool = False  # load the sweep before that keyframe instead
    invalid_points: int | None = None  # where the load succeeds: how many points must be marked invalid


def _dump(records: Any) -> bytes:
    return json.dumps(records).encode()


def _table_file(name: str) -> str:
    return f"{VERSION}/{name}.json"


def _field(table: str, name: str):
    return next((f for f in FIELDS.get(table, ()) if f.name == name), None)


def _other_type_value(rng: random.Random, old: Any) -> Any:
    return rng.choice([v for v in VALUES if type(v) is not type(old)])


def _fresh_token(rng: random.Random) -> str:
    return f"{rng.getrandbits(128):032x}"


def change_type(rng, table, records):
    rec = rng.choice(records)
    name = rng.choice(sorted(rec))
    new = _other_type_value(rng, rec[name])
    rec[name] = new
    field = _field(table, name)
    if field is None:
        return LOADS, ()
    if field.kind.ok(new):
        return LOADS, ()
    return REFUSED, (f"{name!r}",) if name == "token" else (rec_label(rec), f"{name!r}")


def delete_field(rng, table, records):
    rec = rng.choice(records)
    name = rng.choice(sorted(rec))
    del rec[name]
    field = _field(table, name)
    if field is None or not field.required:
        return LOADS, ()
    return REFUSED, (f"{name!r} is missing",) if name == "token" else (rec_label(rec), f"{name!r} is missing")


def add_field(rng, table, records):
    rec = rng.choice(records)
    rec[f"fuzz_{rng.randrange(1000)}"] = rng.choice(VALUES)
    return LOADS, ()


def duplicate_record(rng, table, records):
    rec = rng.choice(records)
    records.insert(rng.randrange(len(records) + 1), copy.deepcopy(rec))
    return REFUSED, (rec_label(rec), "appears twice")


def dangling_reference(rng, table, records):
    refs = [f.name for f in FIELDS[table] if f.names is not None]
    rec = rng.choice(records)
    name = rng.choice(refs)
    rec[name] = rng.choice([_fresh_token(rng), _fresh_token(rng) * 20, "line\nbreak", "tab\t"])
    if rec[name].isprintable():
        return REFUSED, (rec_label(rec), f"{name!r} names", rec[name])
    return REFUSED, (rec_label(rec), f"{name!r} must be")  # a token prints on one line


def not_an_object(rng, table, records):
    i = rng.randrange(len(records))
    records[i] = rng.choice([None, 3, "token", [records[i]], []])
    return REFUSED, (f"record {i}: must be a JSON object",)


def non_finite(rng, table, records):
    rec = rng.choice(records)
    bad = rng.choice([float("nan"), float("inf"), float("-inf")])
    if table in ("ego_pose", "calibrated_sensor"):
        name = rng.choice(["translation", "rotation"])
        rec[name] = list(rec[name])
        rec[name][rng.randrange(len(rec[name]))] = bad
    else:
        name = "timestamp"
        rec[name] = bad
    return REFUSED, (rec_label(rec), f"{name!r} must be")


def wrong_shape(rng, table, records):
    rec = rng.choice(records)
    name = rng.choice(["translation", "rotation"])
    old = list(rec[name])
    rec[name] = rng.choice([old[:-1], [*old, 0.0], [5e-13, 0, 0, 0] if name == "rotation" else old[:1],
                            [*old[:-1], "1"], [*old[:-1], True], [*old[:-1], None], {"x": old[0]}])
    return REFUSED, (rec_label(rec), f"{name!r} must be a list of {len(old)} finite numbers")


def bad_file_name(rng, table, records):
    rec = rng.choice(records)
    if rng.random() < 0.5:  # out of the dataset root
        rec["filename"] = rng.choice(["../" + rec["filename"], "samples/../../" + rec["filename"], "/etc/passwd"])
        return REFUSED, (rec_label(rec), "leads outside the dataset root")
    rec["filename"] = rng.choice(["", rec["filename"] + "\x00", 7, None])  # no file name
    return REFUSED, (rec_label(rec), "'filename' must be a non-empty file name")


def _chains(records):
    """The prev/next chains of the records, each as a list of records from its head."""
    by_token = {r["token"]: r for r in records}
    chains = []
    for r in records:
        if r["prev"] == "":
            chain = [r]
            while chain[-1]["next"]:
                chain.append(by_token[chain[-1]["next"]])
            chains.append(chain)
    return chains


def make_loop(rng, table, records):
    chain = rng.choice([c for c in _chains(records) if len(c) >= 2])
    how = rng.randrange(4)
    if how == 0:  # a closed loop whose links all agree: the head's prev names the tail, the tail's next the head
        chain[-1]["next"], chain[0]["prev"] = chain[0]["token"], chain[-1]["token"]
        return REFUSED, ("loops",)
    if how == 1:  # a record that follows itself
        rec = rng.choice(chain)
        rec["next"] = rec["token"]
        return REFUSED, ("chain is broken",)
    if how == 2:  # a record whose next goes back up its chain
        i = rng.randrange(1, len(chain))
        chain[i]["next"] = chain[rng.randrange(i)]["token"]
        return REFUSED, ("chain is broken",)
    i = rng.randrange(len(chain) - 1)  # a record whose prev goes down its chain: walking back from below never ends
    chain[i]["prev"] = chain[rng.randrange(i + 1, len(chain))]["token"]
    return REFUSED, ("chain is broken",)


def not_a_list(rng, table, records):
    return REFUSED, ("a table must be a JSON list",)


def rec_label(rec) -> str:
    return f"record {rec['token']}"


TABLE_DAMAGE: dict[str, Callable] = {
    "change_type": change_type,
    "delete_field": delete_field,
    "add_field": add_field,
    "duplicate_record": duplicate_record,
    "dangling_reference": dangling_reference,
    "not_an_object": not_an_object,
    "non_finite": non_finite,
    "wrong_shape": wrong_shape,
    "bad_file_name": bad_file_name,
    "make_loop": make_loop,
    "not_a_list": not_a_list,
}


def applies(damage: str, table: str) -> bool:
    if damage == "dangling_reference":
        return any(f.names for f in FIELDS[table])
    if damage == "non_finite":
        return table in ("ego_pose", "calibrated_sensor", "sample", "sample_data")
    if damage == "wrong_shape":
        return table in ("ego_pose", "calibrated_sensor")
    if damage == "bad_file_name":
        return table in ("sample_data", "panoptic", "lidarseg")
    if damage == "make_loop":
        return table in ("sample", "sample_data")
    return True


def table_case(rng: random.Random, pristine: Pristine, table: str, damage: str) -> Case:
    records = copy.deepcopy(pristine.tables[table])
    file = _table_file(table)
    if damage == "truncate":
        text = _dump(records)
        expect = REFUSED if table in READ_TABLES else LOADS
        return Case(file, text[: rng.randrange(len(text))], expect, ("not valid JSON",))
    if damage == "garbage":
        raw = rng.randbytes(rng.randrange(1, 200))
        try:
            json.loads(raw)
        except ValueError:  # the usual: not JSON at all
            return Case(file, raw, REFUSED, ("not valid JSON",))
        return Case(file, raw, EITHER)
    if damage == "delete_table":
        if table in ("panoptic", "lidarseg"):  # optional: the dataset then has no such labels
            return Case(file, None, LOADS_OTHERWISE)
        return Case(file, None, REFUSED, ("table missing",))
    expect, says = TABLE_DAMAGE[damage](rng, table, records)
    content = _dump({"records": records} if damage == "not_a_list" else records)
    return Case(file, content, expect, says)


# Scan and label files ---------------------------------------------------------------------------------------


def _scan_bytes(pristine: Pristine, scene: str, i: int, sweep: bool) -> tuple[str, bytes]:
    entry = pristine.index[scene]
    rec = entry["sweeps"][i][-1] if sweep else entry["keyframes"][i]
    return rec["filename"], (pristine.root / rec["filename"]).read_bytes()


def file_case(rng: random.Random, pristine: Pristine, kind: str, damage: str) -> Case:
    scene = rng.choice(sorted(pristine.index))
    entry = pristine.index[scene]
    sweep = kind == "sweep"
    i = rng.choice([k for k, g in enumerate(entry["sweeps"]) if g]) if sweep else rng.randrange(len(entry["keyframes"]))
    where = {"scan": (scene, i), "sweep": sweep}
    if kind in ("scan", "sweep"):
        name, raw = _scan_bytes(pristine, scene, i, sweep)
        n = len(raw) // 20
        if damage == "truncate":
            size = rng.choice([0, rng.randrange(1, len(raw)), 20 * rng.randrange(1, n)])
            expect = REFUSED if size % 20 or size == 0 else EITHER  # whole points: labels no longer fit
            return Case(name, raw[:size], expect, ("20",) if size % 20 else (), **where)
        if damage == "non_finite":
            points = np.frombuffer(raw, "<f4").reshape(n, 5).copy()
            rows = rng.sample(range(n), rng.randrange(1, 6))
            for r in rows:
                points[r, rng.randrange(4)] = rng.choice([np.nan, np.inf, -np.inf])
            return Case(name, points.tobytes(), LOADS, invalid_points=len(rows), **where)
        if damage == "wrong_size":
            extra = rng.choice([1, 7, 19, 20, 40])
            content = raw + bytes(extra) if rng.random() < 0.5 else raw[:-extra]
            return Case(name, content, REFUSED if extra % 20 else EITHER, **where)
        # garbage: random bytes, of the same length (a valid scan of random values) or of another
        size = len(raw) if rng.random() < 0.5 else rng.randrange(1, 4000)
        content = rng.randbytes(size)
        return Case(name, content, EITHER if size % 20 == 0 else REFUSED, **where)

    rec = entry["keyframes"][i]
    name = rec[kind]
    raw = (pristine.root / name).read_bytes()
    if kind == "lidarseg":
        labels = np.frombuffer(raw, np.uint8)
        if damage == "truncate":
            return Case(name, raw[: rng.randrange(len(raw))], REFUSED, ("labels for a scan of",), **where)
        if damage == "wrong_size":
            return Case(name, raw + bytes(rng.randrange(1, 30)), REFUSED, ("labels for a scan of",), **where)
        if damage == "non_finite":  # uint8 labels cannot be NaN; damage the values instead: still a valid file
            return Case(name, (labels ^ 0xFF).tobytes(), LOADS, **where)
        size = len(raw) if rng.random() < 0.5 else rng.randrange(1, 4000)
        content = rng.randbytes(size)
        return Case(name, content, LOADS if size == len(raw) else REFUSED, **where)

    # panoptic .npz
    labels = np.asarray(read_npz_array(pristine.root / name, "data"))

    def npz(**arrays) -> bytes:
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        return buf.getvalue()

    if damage == "truncate":
        return Case(name, raw[: rng.randrange(len(raw))], REFUSED, ("not a readable .npz file",), **where)
    if damage == "non_finite":
        data = labels.astype(np.float32)
        data[rng.randrange(len(data))] = rng.choice([np.nan, np.inf])
        return Case(name, npz(data=data), REFUSED, ("labels must be uint16",), **where)
    if damage == "wrong_size":
        content = rng.choice([npz(data=labels[:-1]), npz(data=np.concatenate([labels, labels[:3]])),
                              npz(data=labels.reshape(1, -1)), npz(other=labels), npz(data=labels.astype(np.int64)
                                                                                      - 70000)])
        return Case(name, content, REFUSED, **where)
    content = rng.randbytes(rng.randrange(1, 4000))
    return Case(name, content, REFUSED, ("not a readable .npz file",), **where)


FILE_DAMAGE = ("truncate", "non_finite", "wrong_size", "garbage")
PLAN: list[tuple[str, str]] = [
    *((t, d) for t in READ_TABLES for d in (*TABLE_DAMAGE, "truncate", "garbage", "delete_table") if applies(d, t)),
    *((t, "truncate") for t in UNREAD_TABLES),
    *((k, d) for k in ("scan", "sweep", "panoptic", "lidarseg") for d in FILE_DAMAGE),
]


def make_case(seed: int, pristine: Pristine) -> Case:
    target, damage = PLAN[seed % len(PLAN)]
    rng = random.Random(seed)
    if target in ("scan", "sweep", "panoptic", "lidarseg"):
        return file_case(rng, pristine, target, damage)
    return table_case(rng, pristine, target, damage)


# ------------------------------------------------------------------------------------------------------------
# Running a case


class CaseTimeout(Exception):
    pass


@contextmanager
def time_limit(seconds: float):
    def expire(signum, frame):
        raise CaseTimeout(f"the case took longer than {seconds} s: the reader hangs")

    old = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def damaged_copy(pristine: Pristine, case: Case, dst: Path) -> Path:
    """A fresh dataset folder: every file hard-linked to the pristine one's but the damaged file, written anew."""
    shutil.copytree(pristine.root, dst, copy_function=os.link)
    target = dst / case.file
    target.unlink()
    if case.content is not None:
        target.write_bytes(case.content)
    return dst


def outcome(call: Callable[[], Any]) -> tuple[Any, DatasetError | None]:
    """(result, None), or (None, the DatasetError): any other exception fails the case."""
    try:
        return call(), None
    except LptpipeError as e:
        assert isinstance(e, DatasetError), f"{type(e).__name__}, not a DatasetError: {e}"
        assert "\n" not in str(e), f"a message of more than one line: {e!r}"
        return None, e


def test_the_plan_covers_every_table_and_file(pristine):
    assert {t for t, _ in PLAN} >= {*READ_TABLES, "scan", "sweep", "panoptic", "lidarseg"}
    assert CASES >= 500 and CASES >= 5 * len(PLAN)  # every entry of the plan runs at least five times
    assert set(pristine.tables) >= {*READ_TABLES, *UNREAD_TABLES}


@pytest.mark.parametrize("seed", range(CASES), ids=lambda s: f"seed-{s:04d}")
def test_damaged_dataset(seed: int, pristine: Pristine, tmp_path: Path) -> None:
    case = make_case(seed, pristine)
    root = damaged_copy(pristine, case, tmp_path / "nuscenes")
    with time_limit(CASE_SECONDS):
        reader, error = outcome(lambda: NuScenesReader(root, VERSION, use_cache=False))
        results: list[tuple[Any, DatasetError | None]] = []
        if reader is not None:  # every scan's record of every scene, poses made: what the index holds is usable
            results.append(outcome(lambda: list(reader.scenes())))
        if reader is not None and case.scan is not None:
            scene = reader.scene(case.scan[0])
            scan = scene.sweeps[case.scan[1]][-1] if case.sweep else scene.keyframes[case.scan[1]]
            results.append(outcome(scan.load_points))
            if not case.sweep:
                results.append(outcome(scan.load_panoptic))
                results.append(outcome(scan.load_lidarseg))
    errors = [e for e in (error, *(e for _, e in results)) if e is not None]
    if case.expect == REFUSED:
        assert errors, f"{case.file}: damage ({PLAN[seed % len(PLAN)]}) not refused"
    elif case.expect in (LOADS, LOADS_OTHERWISE):
        assert not errors, f"{case.file}: harmless damage refused: {errors[0]}"
    for e in errors:
        assert str(e).startswith(str(root)), f"the message does not name the damaged dataset's file: {e}"
    if errors and case.expect == REFUSED:
        # The first refusal names the damaged file, and what the case says it must.
        assert errors[0].path == root / case.file, f"refused for another file than {case.file}: {errors[0]}"
        for words in case.says:
            assert words in str(errors[0]), f"{words!r} not in {errors[0]}"
    if reader is not None and case.scan is None and case.expect == LOADS:
        assert reader.index_entries() == pristine.index
    if case.invalid_points is not None:
        cloud, problem = results[1]
        assert problem is None and cloud.num_invalid == case.invalid_points

"""lptpipe's own nuScenes reader on the synthetic mini dataset, checked against the official devkit."""

import json
import os
import re

import numpy as np
import pytest
from conftest import cli

from lptpipe.data.nuscenes import NuScenesReader, read_points
from lptpipe.data.tables import FIELDS
from lptpipe.errors import DatasetError
from lptpipe.geometry.transforms import invert_transform, make_transform, matrix_to_quaternion, quaternion_to_matrix
from lptpipe.taxonomy import load_taxonomy


@pytest.fixture(scope="module")
def devkit(mini_root):
    from nuscenes import NuScenes

    return NuScenes(version="v1.0-mini", dataroot=str(mini_root), verbose=False)


def test_scenes_and_splits(mini_reader):
    assert set(mini_reader.scene_names) == {
        "scene-0061",
        "scene-0103",
        "scene-0553",
        "scene-0655",
        "scene-0757",
        "scene-0796",
        "scene-0916",
        "scene-1077",
        "scene-1094",
        "scene-1100",
    }
    assert mini_reader.split_scene_names("mini_val") == ["scene-0103", "scene-0916"]
    assert len(mini_reader.split_scene_names("mini_train")) == 8
    assert mini_reader.has_panoptic
    with pytest.raises(DatasetError, match="unknown split 'minival'"):
        mini_reader.split_scene_names("minival")
    # Mini scenes come from train and val; a split gives those the version holds, in official order.
    from lptpipe.config_files import split_scene_names

    val = mini_reader.split_scene_names("val")
    assert val == [s for s in split_scene_names("val") if s in set(mini_reader.scene_names)]
    assert {"scene-0103", "scene-0916"} <= set(val)
    with pytest.raises(DatasetError, match="holds no scene of split test"):
        mini_reader.split_scene_names("test")
    # A submission or an evaluation takes whole splits only: val is not whole in mini.
    assert mini_reader.whole_split_scene_names("mini_val") == ["scene-0103", "scene-0916"]
    missing = 150 - len(val)
    with pytest.raises(DatasetError, match=f"split val has 150 scenes; {missing} of them are not in version v1.0-mini"):
        mini_reader.whole_split_scene_names("val")


def test_keyframes_in_order_match_the_devkit(mini_reader, devkit):
    for record in devkit.scene:
        scene = mini_reader.scene(record["name"])
        tokens, tok = [], record["first_sample_token"]
        while tok:
            sample = devkit.get("sample", tok)
            tokens.append(sample["data"]["LIDAR_TOP"])
            tok = sample["next"]
        assert [k.token for k in scene.keyframes] == tokens
        stamps = [k.timestamp for k in scene.keyframes]
        assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
        assert all(k.is_key_frame for k in scene.keyframes)


def test_poses_match_the_devkit_and_invert(mini_reader, devkit):
    scene = mini_reader.scene("scene-0103")
    for scan in scene.keyframes:
        sd = devkit.get("sample_data", scan.token)
        cs = devkit.get("calibrated_sensor", sd["calibrated_sensor_token"])
        ep = devkit.get("ego_pose", sd["ego_pose_token"])
        from pyquaternion import Quaternion

        ref_cs = np.eye(4)
        ref_cs[:3, :3] = Quaternion(cs["rotation"]).rotation_matrix
        ref_cs[:3, 3] = cs["translation"]
        ref_ep = np.eye(4)
        ref_ep[:3, :3] = Quaternion(ep["rotation"]).rotation_matrix
        ref_ep[:3, 3] = ep["translation"]
        np.testing.assert_allclose(scan.sensor_to_ego, ref_cs, atol=1e-12)
        np.testing.assert_allclose(scan.ego_to_global, ref_ep, atol=1e-12)
        np.testing.assert_allclose(
            invert_transform(scan.sensor_to_global) @ scan.sensor_to_global, np.eye(4), atol=1e-12
        )
        assert abs(scan.ego_to_global[2, 3]) < 1e-12  # nuScenes poses are 2-D
        # The sensor frame differs from the ego frame (LIDAR_TOP is yawed by about -90 degrees).
        assert not np.allclose(scan.sensor_to_ego[:3, :3], np.eye(3), atol=0.1)


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(50, 4)):
        q = q / np.linalg.norm(q)
        q = q if q[0] >= 0 else -q
        np.testing.assert_allclose(matrix_to_quaternion(quaternion_to_matrix(q)), q, atol=1e-12)
    t = make_transform([1.0, -2.0, 0.5], [0.7071067811865476, 0.0, 0.0, -0.7071067811865476])
    np.testing.assert_allclose(t @ np.array([1.0, 0.0, 0.0, 1.0]), [1.0, -3.0, 0.5, 1.0], atol=1e-12)


def test_points_and_labels_agree_with_the_devkit(mini_reader, devkit, mini_root):
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.data_io import load_bin_file

    taxonomy = load_taxonomy()
    for name in mini_reader.split_scene_names("mini_val"):
        for scan in mini_reader.scene(name).keyframes:
            cloud = scan.load_points()
            ref = LidarPointCloud.from_file(str(scan.path)).points.T
            np.testing.assert_array_equal(cloud.points[:, :4], ref)
            assert cloud.valid.all()
            labels = scan.load_panoptic()
            assert labels.dtype == np.uint16 and labels.shape == (cloud.num_points,)
            panoptic = devkit.get("panoptic", scan.token)
            np.testing.assert_array_equal(labels, load_bin_file(str(mini_root / panoptic["filename"]), "panoptic"))
            general = labels // 1000
            assert general.max() < 32
            stuff = general >= taxonomy.stuff_start_general_index
            assert (labels[stuff] % 1000 == 0).all()


def _index_counts() -> tuple[int, int]:
    return NuScenesReader.index_builds, NuScenesReader.index_cache_loads


def test_index_cache_spares_the_second_open_the_build(mini_root, tmp_path, monkeypatch):
    monkeypatch.setenv("LPTPIPE_CACHE", str(tmp_path / "cache"))
    builds, loads = _index_counts()
    first = NuScenesReader(mini_root, "v1.0-mini")
    assert _index_counts() == (builds + 1, loads)  # an empty cache: built once, and written
    assert list((tmp_path / "cache").glob("index-*/index.json"))
    second = NuScenesReader(mini_root, "v1.0-mini")
    assert _index_counts() == (builds + 1, loads + 1)  # read from the cache, not built again
    assert second.scene_names == first.scene_names
    assert [s.token for s in second.scene("scene-0916").keyframes] == [
        s.token for s in first.scene("scene-0916").keyframes
    ]
    NuScenesReader(mini_root, "v1.0-mini", use_cache=False)
    assert _index_counts() == (builds + 2, loads + 1)


# ------------------------------------------------------------------------------------------------
# Broken copies: every error names the file and the problem


def _table(root, name):
    return root / "v1.0-mini" / f"{name}.json"


def _edit_table(root, name, edit):
    path = _table(root, name)
    records = json.loads(path.read_text())
    edit(records)
    path.write_text(json.dumps(records))


def test_missing_table(broken_copy):
    root = broken_copy()
    _table(root, "ego_pose").unlink()
    with pytest.raises(DatasetError, match=r"ego_pose\.json: table missing"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def test_no_lidar_sensor_is_named_as_such(broken_copy):
    root = broken_copy()
    _edit_table(root, "sensor", lambda r: [rec.__setitem__("channel", "CAM_FRONT") for rec in r])
    with pytest.raises(DatasetError, match=r"sensor\.json: no LIDAR_TOP sensor with a calibrated_sensor record"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def test_malformed_table(broken_copy):
    root = broken_copy()
    _table(root, "sample").write_text('[{"token": "a", ')
    with pytest.raises(DatasetError, match=r"sample\.json: not valid JSON"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def test_record_without_a_field(broken_copy):
    root = broken_copy()
    token = json.loads(_table(root, "sample_data").read_text())[3]["token"]
    _edit_table(root, "sample_data", lambda r: r[3].pop("filename"))
    with pytest.raises(DatasetError, match=rf"sample_data\.json: record {token}: 'filename' is missing \(it must be "
                                           r"a non-empty file name without NUL\)$"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def test_token_that_points_nowhere(broken_copy):
    root = broken_copy()

    def edit(records):
        records[0]["ego_pose_token"] = "f" * 32

    _edit_table(root, "sample_data", edit)
    with pytest.raises(DatasetError, match=r"sample_data\.json: record \w+: 'ego_pose_token' names ego_pose f{32}, "
                                           r"which is not a record of ego_pose\.json$"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def test_keyframe_without_lidar_record(broken_copy):
    root = broken_copy()
    reader = NuScenesReader(root, "v1.0-mini", use_cache=False)
    victim = reader.scene("scene-0103").keyframes[2].token

    def edit(records):
        for rec in records:
            if rec["token"] == victim:
                rec["is_key_frame"] = False

    _edit_table(root, "sample_data", edit)
    with pytest.raises(
        DatasetError, match=r"sample_data\.json: scene scene-0103: keyframe 2 .* has no LIDAR_TOP keyframe"
    ):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


@pytest.mark.parametrize("name", ["../../etc/passwd", "samples/../../x.pcd.bin", "/etc/passwd"])
@pytest.mark.parametrize("allow", [False, True])
def test_path_outside_the_dataset_is_refused_whatever_the_option(broken_copy, name, allow):
    root = broken_copy()
    _edit_table(root, "sample_data", lambda records: records[0].__setitem__("filename", name))
    with pytest.raises(DatasetError, match=r"leads outside the dataset root \(an absolute path or '\.\.'\); refused: "
                                           r"a table may only name files inside the root, whatever "
                                           r"--allow-symlinks-outside says$"):
        NuScenesReader(root, "v1.0-mini", use_cache=False, allow_symlinks_outside=allow)


def test_scan_size_not_a_multiple_of_20(broken_copy):
    root = broken_copy()
    reader = NuScenesReader(root, "v1.0-mini", use_cache=False)
    scan = reader.scene("scene-0916").keyframes[1]
    data = scan.path.read_bytes()
    os.unlink(scan.path)  # the copy may hardlink the shared dataset's scans
    scan.path.write_bytes(data[:-7])
    with pytest.raises(DatasetError, match=rf"{re.escape(scan.path.name)}: size \d+ bytes is not a multiple of 20"):
        scan.load_points()


def test_an_empty_scan_is_refused(broken_copy):
    root = broken_copy()
    scan = NuScenesReader(root, "v1.0-mini", use_cache=False).scene("scene-0916").keyframes[1]
    os.unlink(scan.path)
    scan.path.write_bytes(b"")
    with pytest.raises(DatasetError, match=rf"{re.escape(scan.path.name)}: scan file is empty \(no points\)"):
        scan.load_points()


# A malformed field is refused when the reader opens, in one line naming the table, the record and the field


def _records(root, table):
    return json.loads(_table(root, table).read_text())


QUATERNION_SHAPE = "a list of 4 finite numbers [w, x, y, z] of norm 1e-12 or more"


@pytest.mark.parametrize("table, field, value, says", [
    ("sample", "timestamp", "1532402927647951", 'must be an integer, got "1532402927647951"'),
    ("sample_data", "timestamp", 1.5e15, "must be an integer, got 1500000000000000.0"),
    ("ego_pose", "translation", None, "must be a list of 3 finite numbers, got null"),
    ("ego_pose", "translation", ["a", 0, 0], 'must be a list of 3 finite numbers, got ["a", 0, 0]'),
    ("ego_pose", "translation", [float("nan"), 0, 0], "must be a list of 3 finite numbers, got [NaN, 0, 0]"),
    ("ego_pose", "translation", [0, float("-inf"), 0], "must be a list of 3 finite numbers, got [0, -Infinity, 0]"),
    ("ego_pose", "translation", [10**400, 0, 0], "must be a list of 3 finite numbers, got [1000000000000000000"),
    ("ego_pose", "translation", [True, 0, 0], "must be a list of 3 finite numbers, got [true, 0, 0]"),
    ("ego_pose", "rotation", [1, 0, 0], f"must be {QUATERNION_SHAPE}, got [1, 0, 0]"),
    ("ego_pose", "rotation", [5e-13, 0, 0, 0], f"must be {QUATERNION_SHAPE}, got [5e-13, 0, 0, 0]"),
    ("calibrated_sensor", "rotation", [0, 0, 0, 0], f"must be {QUATERNION_SHAPE}, got [0, 0, 0, 0]"),
    ("calibrated_sensor", "translation", {"x": 0, "y": 0, "z": 0},
     'must be a list of 3 finite numbers, got {"x": 0, "y": 0, "z": 0}'),
    ("sample_data", "filename", 7, "must be a non-empty file name without NUL, got 7"),
    ("sample_data", "is_key_frame", 1, "must be true or false, got 1"),
    ("sample_data", "prev", None, 'must be a token (a string of printable characters), or "" at the end of a chain, '
                                  "got null"),
    ("sample", "next", "a\nb", 'must be a token (a string of printable characters), or "" at the end of a chain, '
                               'got "a\\nb"'),
    ("scene", "name", "../x", "must be a non-empty printable name without '/' or '\\', not '.' or '..', got \"../x\""),
    ("scene", "nbr_samples", -1, "must be a non-negative integer, got -1"),
    ("sensor", "channel", ["LIDAR_TOP"], 'must be a non-empty string of printable characters, got ["LIDAR_TOP"]'),
    ("category", "index", "3", 'must be a non-negative integer or null, got "3"'),
    ("panoptic", "filename", "", 'must be a non-empty file name without NUL, got ""'),
    ("lidarseg", "sample_data_token", ["x"], 'must be a non-empty string of printable characters, got ["x"]'),
    ("sample_data", "ego_pose_token", "\t", 'must be a non-empty string of printable characters, got "\\t"'),
])
def test_a_malformed_field_is_refused_at_opening(broken_copy, table, field, value, says):
    root = broken_copy()
    token = _records(root, table)[0]["token"]  # the first record: the synthetic dataset uses every one
    _edit_table(root, table, lambda r: r[0].__setitem__(field, value))
    with pytest.raises(DatasetError) as e:
        NuScenesReader(root, "v1.0-mini", use_cache=False)
    assert str(e.value).startswith(f"{_table(root, table)}: record {token}: {field!r} {says}")
    assert "\n" not in str(e.value)


def test_a_record_or_a_table_of_another_shape_is_refused(broken_copy):
    root = broken_copy()
    _edit_table(root, "ego_pose", lambda r: r.__setitem__(2, [r[2]]))
    with pytest.raises(DatasetError, match=r"ego_pose\.json: record 2: must be a JSON object, got \[\{"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)
    _table(root, "ego_pose").write_text(json.dumps({"records": []}))
    with pytest.raises(DatasetError, match=r"ego_pose\.json: a table must be a JSON list of records, got dict$"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)
    _table(root, "ego_pose").write_text("[" * 100_000)
    with pytest.raises(DatasetError, match=r"ego_pose\.json: not valid JSON"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def test_a_field_the_reader_does_not_use_may_be_anything(broken_copy, mini_reader):
    root = broken_copy()
    _edit_table(root, "scene", lambda r: [rec.update(description=None, log_token=7, fuzz=[1]) for rec in r])
    _edit_table(root, "sample_data", lambda r: [rec.pop("fileformat") for rec in r])
    reader = NuScenesReader(root, "v1.0-mini", use_cache=False)
    assert reader.index_entries() == mini_reader.index_entries()


@pytest.mark.parametrize("table", sorted(FIELDS))
def test_a_token_twice_is_refused_in_every_table(broken_copy, table):
    root = broken_copy()
    records = _records(root, table)
    _edit_table(root, table, lambda r: r.append(dict(r[0])))
    with pytest.raises(DatasetError, match=rf"{table}\.json: record {records[0]['token']}: token appears twice in "
                                           rf"the table \(records 0 and {len(records)}\); tokens must be unique$"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


REFERENCES = [(table, f.name, f.names) for table, fields in FIELDS.items() for f in fields if f.names]


@pytest.mark.parametrize("table, field, into", REFERENCES, ids=[f"{t}.{f}" for t, f, _ in REFERENCES])
def test_a_token_that_names_nothing_is_refused(broken_copy, table, field, into):
    root = broken_copy()
    token = _records(root, table)[1]["token"]
    _edit_table(root, table, lambda r: r[1].__setitem__(field, "f" * 32))
    what = "a LIDAR_TOP record" if into == "sample_data" else "a record"
    with pytest.raises(DatasetError, match=rf"{table}\.json: record {token}: '{field}' names {into} f{{32}}, which "
                                           rf"is not {what} of {into}\.json$"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def _chain(records, first):
    by_token = {r["token"]: r for r in records}
    chain = [by_token[first]]
    while chain[-1]["next"]:
        chain.append(by_token[chain[-1]["next"]])
    return chain


@pytest.mark.parametrize("table", ["sample", "sample_data"])
def test_a_chain_closed_into_a_loop_is_refused(broken_copy, table):
    """Every link agrees (a.next is b where b.prev is a), but the chain has no end: the reader must not go round."""
    root = broken_copy()
    records = _records(root, table)
    chain = _chain(records, next(r["token"] for r in records if r["prev"] == ""))

    def edit(r):
        by_token = {rec["token"]: rec for rec in r}
        by_token[chain[-1]["token"]]["next"] = chain[0]["token"]
        by_token[chain[0]["token"]]["prev"] = chain[-1]["token"]

    _edit_table(root, table, edit)
    with pytest.raises(DatasetError, match=rf"{table}\.json: record \w+: its prev/next chain loops: following 'next' "
                                           r"from it comes back to it"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


@pytest.mark.parametrize("table", ["sample", "sample_data"])
def test_a_link_that_goes_back_is_refused(broken_copy, table):
    root = broken_copy()
    records = _records(root, table)
    chain = _chain(records, next(r["token"] for r in records if r["prev"] == ""))
    _edit_table(root, table, lambda r: next(rec for rec in r if rec["token"] == chain[0]["token"]).__setitem__(
        "prev", chain[2]["token"]))
    with pytest.raises(DatasetError, match=rf"{table}\.json: record {chain[0]['token']}: 'prev' names "
                                           rf"{chain[2]['token']}, whose 'next' is \"{chain[3]['token']}\", not this "
                                           r"record: the prev/next chain is broken$"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def test_a_sample_on_no_scene_chain_is_refused(broken_copy):
    root = broken_copy()
    scene = _records(root, "scene")[0]
    last = scene["last_sample_token"]
    before = next(s for s in _records(root, "sample") if s["next"] == last)["token"]
    _edit_table(root, "scene", lambda r: r[0].__setitem__("last_sample_token", before))

    def cut(records):
        for rec in records:
            if rec["token"] == before:
                rec["next"] = ""
            if rec["token"] == last:
                rec["prev"] = ""

    _edit_table(root, "sample", cut)
    with pytest.raises(DatasetError, match=rf"sample\.json: record {last}: is on no scene's chain"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def test_a_scan_with_two_panoptic_records_is_refused(broken_copy):
    root = broken_copy()
    first = _records(root, "panoptic")[0]
    _edit_table(root, "panoptic", lambda r: r.append({**r[0], "token": "f" * 32}))
    with pytest.raises(DatasetError, match=rf"panoptic\.json: record f{{32}}: sample_data {first['sample_data_token']} "
                                           rf"has a second panoptic record \(the first is {first['token']}\)$"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def test_the_index_cache_follows_the_tables(broken_copy, tmp_path, monkeypatch):
    """A table changed after its index was cached is read again (and refused); fixed, it is read again too."""
    monkeypatch.setenv("LPTPIPE_CACHE", str(tmp_path / "cache"))
    root = broken_copy()
    NuScenesReader(root, "v1.0-mini")
    good = _table(root, "ego_pose").read_text()
    _edit_table(root, "ego_pose", lambda r: r[0].__setitem__("translation", None))
    with pytest.raises(DatasetError, match="'translation' must be a list of 3 finite numbers, got null"):
        NuScenesReader(root, "v1.0-mini")
    _table(root, "ego_pose").write_text(good)
    builds, loads = _index_counts()
    NuScenesReader(root, "v1.0-mini")
    assert _index_counts() == (builds + 1, loads)
    NuScenesReader(root, "v1.0-mini")
    assert _index_counts() == (builds + 1, loads + 1)
    # An index built with symbolic links allowed out of the root is its own: it never serves a reader without.
    NuScenesReader(root, "v1.0-mini", allow_symlinks_outside=True)
    assert _index_counts() == (builds + 2, loads + 1)



def test_the_index_cache_holds_a_file_per_scene_and_a_reader_reads_only_its_scenes(mini_root, tmp_path, caplog):
    cache = tmp_path / "elsewhere"  # where the caller puts it (a work dir every Ray node sees), not $LPTPIPE_CACHE
    built = NuScenesReader(mini_root, "v1.0-mini", cache_root=cache)
    folder = next(cache.glob("index-*"))
    names = built.scene_names
    scene_files = [f"scene-{i:05d}.json" for i in range(len(names))]
    assert sorted(p.name for p in folder.iterdir()) == ["index.json", *scene_files]
    assert not list(cache.glob("*.tmp*"))
    builds, loads = _index_counts()
    worker = NuScenesReader(mini_root, "v1.0-mini", cache_root=cache)
    assert _index_counts() == (builds, loads + 1) and worker._entries == {}  # the names only, until a scene is asked
    scene = worker.scene("scene-0916")
    assert list(worker._entries) == ["scene-0916"]
    assert [s.token for s in scene.keyframes] == [s.token for s in built.scene("scene-0916").keyframes]
    assert worker.index_entries() == built.index_entries()
    # A scene's file damaged after the names were read: rebuilt from the tables, with a warning, never a wrong scene.
    (folder / f"scene-{names.index('scene-0103'):05d}.json").write_text('{"name": "scene-0103", "token": "x"')
    late = NuScenesReader(mini_root, "v1.0-mini", cache_root=cache)
    with caplog.at_level("WARNING", logger="lptpipe.data"):
        assert late.scene("scene-0103").token == built.scene("scene-0103").token
    assert _index_counts()[0] == builds + 1 and "lacks or garbles scene scene-0103" in caplog.text
    assert NuScenesReader(mini_root, "v1.0-mini", cache_root=cache).index_entries() == built.index_entries()
    (folder / "index.json").write_text("[]")  # the names damaged: rebuilt, and the next reader loads the new one
    builds, loads = _index_counts()
    assert NuScenesReader(mini_root, "v1.0-mini", cache_root=cache).scene_names == names
    assert NuScenesReader(mini_root, "v1.0-mini", cache_root=cache).scene_names == names
    assert _index_counts() == (builds + 1, loads + 1)



def test_share_index_copies_the_users_cache_where_other_machines_read_it(mini_root, tmp_path, monkeypatch):
    from lptpipe.data.nuscenes import share_index

    monkeypatch.setenv("LPTPIPE_CACHE", str(tmp_path / "mine"))
    mine = NuScenesReader(mini_root, "v1.0-mini")  # builds the user's cache
    builds, loads = _index_counts()
    folder = share_index(mini_root, "v1.0-mini", tmp_path / "work" / ".lptpipe-index")
    assert _index_counts() == (builds, loads + 1)  # copied, then opened to check it: not built again
    assert sorted(p.name for p in folder.iterdir()) == sorted(p.name for p in next((tmp_path / "mine").glob(
        "index-*")).iterdir())
    worker = NuScenesReader(mini_root, "v1.0-mini", cache_root=folder.parent)
    assert worker.index_entries() == mine.index_entries()
    assert share_index(mini_root, "v1.0-mini", folder.parent) == folder  # there already: left as it is
    assert not list(folder.parent.glob("*.tmp*"))


# ------------------------------------------------------------------------------------------------
# Symbolic links out of the dataset root: refused, saying why and what allows them


def _move_samples_out(root, tmp_path):
    """root/samples becomes a symbolic link to a folder outside the root (a dataset spread over two disks)."""
    disk = tmp_path / "other-disk"
    disk.mkdir()
    (root / "samples").rename(disk / "samples")
    (root / "samples").symlink_to(disk / "samples", target_is_directory=True)
    return disk / "samples"


def test_a_symlink_out_of_the_root_is_refused_unless_allowed(broken_copy, tmp_path):
    root = broken_copy()
    moved = _move_samples_out(root, tmp_path)
    with pytest.raises(DatasetError) as e:
        NuScenesReader(root, "v1.0-mini", use_cache=False)
    message = str(e.value)
    assert re.fullmatch(
        rf"{re.escape(str(_table(root, 'sample_data')))}: record \w+: file name 'samples/LIDAR_TOP/[^']+' resolves "
        rf"outside the dataset root, to {re.escape(str(moved.resolve()))}/LIDAR_TOP/\S+, through the symbolic link "
        rf"{re.escape(str(root / 'samples'))} -> {re.escape(str(moved))}; refused: paths must stay inside the root "
        r"so that a table cannot make lptpipe read arbitrary files\. If the link is yours \(part of the dataset kept "
        r"on another disk\), pass --allow-symlinks-outside", message), message

    reader = NuScenesReader(root, "v1.0-mini", use_cache=False, allow_symlinks_outside=True)
    scan = reader.scene("scene-0916").keyframes[0]
    assert scan.path.parent == root / "samples" / "LIDAR_TOP"
    assert scan.load_points().num_points == len(scan.load_panoptic())


# ------------------------------------------------------------------------------------------------
# Through the command line: every command that opens the reader says the refusal in one line


def _break_a_pose(root) -> str:
    token = _records(root, "ego_pose")[0]["token"]
    _edit_table(root, "ego_pose", lambda r: r[0].__setitem__("translation", None))
    return (f"error: {_table(root, 'ego_pose')}: record {token}: 'translation' must be a list of 3 finite numbers, "
            "got null")


def _record_a_run(work, root, **settings):
    from lptpipe.pipeline.run_config import RunSettings, save_run_config

    save_run_config(work, RunSettings(str(root), "v1.0-mini", ("scene-0103", "scene-0916"), **settings).to_json())


COMMANDS = {
    "run": lambda root, tmp: ["run", "--data", root, "--version", "v1.0-mini", "--work", tmp / "work", "--scene",
                              "scene-0103", "--backend", "oracle", "--quiet"],
    "eval --results": lambda root, tmp: ["eval", "--results", tmp / "results", "--data", root, "--version",
                                         "v1.0-mini", "--split", "mini_val", "--out", tmp / "m.json", "--no-progress"],
    "eval --work": lambda root, tmp: ["eval", "--work", tmp / "work", "--split", "mini_val", "--no-progress"],
    "validate-submission": lambda root, tmp: ["validate-submission", tmp / "results", "--data", root, "--version",
                                              "v1.0-mini", "--split", "mini_val"],
    "train": lambda root, tmp: ["train", "--out", tmp / "train", "--data", root, "--version", "v1.0-mini",
                                "--config", "efficientlpt-lite", "--split", "mini_train"],
}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_a_malformed_table_reaches_every_command_in_one_line(broken_copy, tmp_path, command):
    root = broken_copy()
    expected = _break_a_pose(root)
    _record_a_run(tmp_path / "work", root)
    code, out = cli(*COMMANDS[command](root, tmp_path))
    assert code == 2 and out.strip().splitlines()[-1] == expected, out


@pytest.mark.parametrize("command", ["eval --results", "validate-submission"])
def test_the_option_lets_eval_and_validate_read_a_symlinked_dataset(broken_copy, tmp_path, command):
    root = broken_copy()
    _move_samples_out(root, tmp_path)
    code, out = cli(*COMMANDS[command](root, tmp_path))
    assert code == 2 and out.strip().endswith("pass --allow-symlinks-outside"), out
    code, out = cli(*COMMANDS[command](root, tmp_path), "--allow-symlinks-outside")
    # The dataset opens; what stops the command now is the submission folder, which does not exist.
    assert code in (1, 2) and "results folder not found" in out and "symbolic link" not in out, out


def test_a_run_records_the_option_for_the_commands_that_read_its_work_dir(broken_copy, tmp_path):
    root = broken_copy()
    _move_samples_out(root, tmp_path)
    work = tmp_path / "work"
    args = COMMANDS["run"](root, tmp_path)
    code, out = cli(*args)
    assert code == 2 and out.strip().endswith("pass --allow-symlinks-outside") and not work.exists(), out
    code, out = cli(*args, "--allow-symlinks-outside")
    assert code == 0, out
    assert json.loads((work / "run.json").read_text())["config"]["allow_symlinks_outside"] is True
    code, out = cli("status", "--work", work)
    assert code == 0 and "6 done" in out, out
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "0 failed" in out, out
    # eval --work opens the dataset as the run did: what it refuses here is the scene of mini_val never run.
    code, out = cli("eval", "--work", work, "--split", "mini_val", "--no-progress")
    assert code == 2 and "scene-0916" in out and "never run here" in out, out
    # A work dir recorded without the option reads the dataset without it.
    _record_a_run(work, root)
    code, out = cli("eval", "--work", work, "--split", "mini_val", "--no-progress")
    assert code == 2 and out.strip().endswith("pass --allow-symlinks-outside"), out
    code, out = cli("eval", "--work", work, "--split", "mini_val", "--no-progress", "--allow-symlinks-outside")
    assert code == 2 and "did not allow symbolic links out of the dataset root" in out, out
    _record_a_run(work, root, allow_symlinks_outside="yes")
    code, out = cli("status", "--work", work)
    assert code == 2 and "'allow_symlinks_outside' must be true or false, got 'yes'" in out, out


def test_label_file_length_differs_from_its_scan(broken_copy):
    root = broken_copy()
    reader = NuScenesReader(root, "v1.0-mini", use_cache=False)
    scan = reader.scene("scene-0916").keyframes[0]
    labels = scan.load_panoptic()
    os.unlink(scan.panoptic_path)
    np.savez_compressed(scan.panoptic_path, data=labels[:-3])
    with pytest.raises(
        DatasetError,
        match=rf"{re.escape(scan.panoptic_path.name)}: {len(labels) - 3} labels for a scan of {len(labels)} points",
    ):
        scan.load_panoptic()


def test_a_label_file_that_is_no_npz_says_so(broken_copy):
    root = broken_copy()
    scan = NuScenesReader(root, "v1.0-mini", use_cache=False).scene("scene-0916").keyframes[0]
    os.unlink(scan.panoptic_path)
    scan.panoptic_path.write_bytes(b"garbage, not an archive" * 10)
    with pytest.raises(DatasetError, match=r"not a readable \.npz file \(neither a zip archive nor an \.npy array\)"):
        scan.load_panoptic()


def test_nan_and_infinite_points_are_reported_and_invalid(broken_copy, caplog):
    root = broken_copy()
    reader = NuScenesReader(root, "v1.0-mini", use_cache=False)
    scan = reader.scene("scene-0103").keyframes[0]
    points = np.fromfile(scan.path, dtype="<f4").reshape(-1, 5)
    points[5, 0] = np.nan
    points[9, 2] = np.inf
    os.unlink(scan.path)
    points.tofile(scan.path)
    with caplog.at_level("WARNING", logger="lptpipe.data"):
        cloud = read_points(scan.path)
    assert cloud.num_invalid == 2
    assert not cloud.valid[5] and not cloud.valid[9] and cloud.valid[[0, 6, 10]].all()
    assert f"{scan.path}: 2 of {cloud.num_points} points have NaN or infinite values" in caplog.text


def test_missing_dataset_and_version(tmp_path, mini_root):
    with pytest.raises(DatasetError, match="dataset root not found"):
        NuScenesReader(tmp_path / "nowhere", "v1.0-mini")
    (tmp_path / "afile").write_text("")
    with pytest.raises(DatasetError, match="afile: is a file, not a dataset root"):
        NuScenesReader(tmp_path / "afile", "v1.0-mini")
    with pytest.raises(DatasetError, match=r"table folder of version v1\.0-trainval not found"):
        NuScenesReader(mini_root, "v1.0-trainval")
    with pytest.raises(DatasetError, match="no scene named 'scene-9999'"):
        NuScenesReader(mini_root, "v1.0-mini").scene("scene-9999")

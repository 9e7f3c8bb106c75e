"""lptpipe's own nuScenes reader on the synthetic mini dataset, checked against the official devkit."""

import json
import os
import re

import numpy as np
import pytest

from lptpipe.data.nuscenes import NuScenesReader, read_points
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
    assert list((tmp_path / "cache").glob("index-*.json"))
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
    _edit_table(root, "sample_data", lambda r: r[3].pop("filename"))
    with pytest.raises(DatasetError, match=r"sample_data\.json: record 3 .* lacks field\(s\) filename"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


def test_token_that_points_nowhere(broken_copy):
    root = broken_copy()

    def edit(records):
        records[0]["ego_pose_token"] = "f" * 32

    _edit_table(root, "sample_data", edit)
    with pytest.raises(DatasetError, match=r"sample_data\.json: record .* points to ego_pose f{32} that is not in"):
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


def test_path_outside_the_dataset_is_refused(broken_copy):
    root = broken_copy()

    def edit(records):
        records[0]["filename"] = "../../etc/passwd"

    _edit_table(root, "sample_data", edit)
    with pytest.raises(DatasetError, match="leads outside the dataset root; refused"):
        NuScenesReader(root, "v1.0-mini", use_cache=False)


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


@pytest.mark.parametrize("table, field, value", [
    ("ego_pose", "rotation", [1, 0, 0]),
    ("ego_pose", "translation", ["a", 0, 0]),
    ("calibrated_sensor", "rotation", [0, 0, 0, 0]),
    ("ego_pose", "translation", [float("nan"), 0, 0]),
])
def test_a_pose_that_is_none_names_its_table_and_scan(broken_copy, table, field, value):
    root = broken_copy()
    records = json.loads(_table(root, table).read_text())
    token = records[0]["token"]
    _edit_table(root, table, lambda r: r[0].__setitem__(field, value))
    reader = NuScenesReader(root, "v1.0-mini", use_cache=False)
    key = f"{table}_token"
    victim = next(r["token"] for r in json.loads(_table(root, "sample_data").read_text()) if r[key] == token)
    scene = next(name for name in reader.scene_names if victim in {
        s["token"] for s in reader._index["scenes"][name]["keyframes"]})
    with pytest.raises(DatasetError, match=rf"{table}\.json: the record of sample_data \w+ has no usable pose"):
        reader.scene(scene)
    del victim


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

"""The synthetic Panoptic nuScenes generator: determinism, layout, labels, motion, sweeps and the CLI.

Most checks run on the shared `mini_root` fixture (10 mini scenes x 5 keyframes, seed 0); a few make
their own tiny datasets (1-2 scenes, 1-3 keyframes).
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lptpipe.cli import app
from lptpipe.config_files import official_splits
from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.data.synth import MARKER, make_dataset
from lptpipe.errors import ConfigError, DatasetError
from lptpipe.geometry.transforms import make_transform, quaternion_to_matrix, transform_points
from lptpipe.taxonomy import load_taxonomy

VERSION = "v1.0-mini"
TABLES = (
    "attribute",
    "calibrated_sensor",
    "category",
    "ego_pose",
    "instance",
    "log",
    "map",
    "sample",
    "sample_annotation",
    "sample_data",
    "scene",
    "sensor",
    "visibility",
)
HDL32E_ELEVATION = np.linspace(-30.67, 10.67, 32)
REAL_LIDAR_ROTATION = (0.70780, -0.00649, 0.01065, -0.70631)


def table(root: Path, name: str, version: str = VERSION) -> list[dict]:
    return json.loads((root / version / f"{name}.json").read_text())


def all_files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def tables(mini_root: Path) -> dict[str, list[dict]]:
    return {name: table(mini_root, name) for name in (*TABLES, "panoptic", "lidarseg")}


@pytest.fixture(scope="module")
def keyframes(mini_root: Path, tables) -> dict[str, list[dict]]:
    """Per scene, its keyframes in order: sample, LIDAR_TOP sample_data, points, panoptic, lidarseg, poses."""
    samples = {s["token"]: s for s in tables["sample"]}
    sd_of = {sd["sample_token"]: sd for sd in tables["sample_data"] if sd["is_key_frame"]}
    ep = {e["token"]: e for e in tables["ego_pose"]}
    cs = {c["token"]: c for c in tables["calibrated_sensor"]}
    pan = {p["sample_data_token"]: p for p in tables["panoptic"]}
    seg = {p["sample_data_token"]: p for p in tables["lidarseg"]}
    out = {}
    for scene in tables["scene"]:
        frames, tok = [], scene["first_sample_token"]
        while tok:
            sd = sd_of[tok]
            pose, calib = ep[sd["ego_pose_token"]], cs[sd["calibrated_sensor_token"]]
            s2g = make_transform(pose["translation"], pose["rotation"]) @ make_transform(
                calib["translation"], calib["rotation"]
            )
            points = np.fromfile(mini_root / sd["filename"], dtype="<f4").reshape(-1, 5)
            with np.load(mini_root / pan[sd["token"]]["filename"]) as npz:
                panoptic = npz["data"]
            frames.append(
                {
                    "sample": samples[tok],
                    "sd": sd,
                    "points": points,
                    "panoptic": panoptic,
                    "ego": transform_points(make_transform(calib["translation"], calib["rotation"]), points[:, :3]),
                    "lidarseg": np.fromfile(mini_root / seg[sd["token"]]["filename"], dtype=np.uint8),
                    "global": transform_points(s2g, points[:, :3].astype(np.float64)),
                }
            )
            tok = samples[tok]["next"]
        out[scene["name"]] = frames
    return out


# ---------------------------------------------------------------------------------------------
# Determinism


def test_same_seed_gives_identical_bytes_and_another_seed_another_world(tmp_path):
    args = {"version": VERSION, "scenes": 2, "keyframes": 2}
    a = all_files(make_dataset(tmp_path / "a", seed=3, **args))
    b = all_files(make_dataset(tmp_path / "b", seed=3, **args))
    c = all_files(make_dataset(tmp_path / "c", seed=4, **args))
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    assert len(a) == 2 * 2 * 3 + 2 + 16  # scans + labels, maps, 15 tables and the marker
    # another seed: other tokens (so other label file names), other points
    assert a.keys() != c.keys()
    scans_a = sorted(k for k in a if k.startswith("samples/"))
    scans_c = sorted(k for k in c if k.startswith("samples/"))
    # the timestamps are fixed, the place (log name) and what the LiDAR sees change
    assert [k.split("__")[-1] for k in scans_a] == [k.split("__")[-1] for k in scans_c]
    assert {a[k] for k in scans_a}.isdisjoint(c[k] for k in scans_c)
    with np.load(tmp_path / "a" / next(k for k in a if k.endswith(".npz"))) as npz:  # plain np.load works
        assert npz.files == ["data"] and npz["data"].dtype == np.uint16


def test_scenes_made_by_worker_processes_give_the_same_dataset_byte_for_byte(tmp_path):
    args = {"version": "v1.0-trainval", "seed": 5, "scenes": 3, "keyframes": 2, "sweeps": True}
    order = []
    one = all_files(make_dataset(tmp_path / "one", **args))
    three = all_files(make_dataset(tmp_path / "three", jobs=3, progress=lambda name, stats: order.append(name),
                                   **args))
    assert one.keys() == three.keys() and [k for k in one if one[k] != three[k]] == []
    scenes = json.loads((tmp_path / "three" / "v1.0-trainval" / "scene.json").read_text())
    assert len(order) == 3 and order == [s["name"] for s in scenes]  # reported in scene order


def test_a_scene_failing_in_a_worker_stops_synth_and_leaves_no_dataset(tmp_path, monkeypatch):
    import lptpipe.data.synth as synth
    from lptpipe.data.synth.scene import SceneSpec
    from lptpipe.data.synth.writer import DatasetWriter

    with pytest.raises(ConfigError, match="jobs must be a positive integer"):
        make_dataset(tmp_path / "x", keyframes=1, jobs=0)
    # The error of a scene made in a worker process reaches the caller: here the worker's world planning is given
    # a seed it cannot take (make_dataset refuses such a seed before any worker starts).
    writer = DatasetWriter(tmp_path / "tables", VERSION, labelled=True)
    specs = [SceneSpec("scene-0061", 0, 1, "normal", False, True),
             SceneSpec("scene-0103", -1, 1, "normal", False, True)]
    try:
        made = synth._made_scenes(specs, writer, jobs=2)
        assert next(made)[0].name == "scene-0061"
        with pytest.raises(ValueError):
            next(made)
    finally:
        writer.close()
    # Through make_dataset, the failure removes the half-made dataset: nothing is left beside --out.
    real = synth._made_scenes

    def failing_after_the_first(specs, writer, jobs):
        made = real(specs, writer, jobs)
        yield next(made)
        raise RuntimeError("scene 2 failed")

    monkeypatch.setattr(synth, "_made_scenes", failing_after_the_first)
    with pytest.raises(RuntimeError, match="scene 2 failed"):
        make_dataset(tmp_path / "out", scenes=2, keyframes=1, jobs=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tables"]


def test_a_scene_does_not_depend_on_how_many_scenes_are_made(tmp_path, mini_root):
    one = make_dataset(tmp_path / "one", version=VERSION, seed=0, scenes=1, keyframes=5)
    first = table(one, "scene")[0]["name"]
    assert first == "scene-0061"
    for rel in sorted((one / "samples" / "LIDAR_TOP").iterdir()):
        assert rel.read_bytes() == (mini_root / "samples" / "LIDAR_TOP" / rel.name).read_bytes()


# ---------------------------------------------------------------------------------------------
# Layout


def test_every_table_and_file_is_there(mini_root, tables):
    for name in (*TABLES, "panoptic", "lidarseg"):
        assert (mini_root / VERSION / f"{name}.json").is_file(), name
    assert len(tables["scene"]) == 10 and len(tables["sample"]) == 50
    assert len(tables["sample_data"]) == len(tables["ego_pose"]) == 50
    assert len(list((mini_root / "samples" / "LIDAR_TOP").iterdir())) == 50
    assert list((mini_root / "sweeps" / "LIDAR_TOP").iterdir()) == []
    assert len(list((mini_root / "panoptic" / VERSION).glob("*_panoptic.npz"))) == 50
    assert len(list((mini_root / "lidarseg" / VERSION).glob("*_lidarseg.bin"))) == 50
    assert [s["channel"] for s in tables["sensor"]] == ["LIDAR_TOP"]
    taxonomy = load_taxonomy()
    assert [(c["index"], c["name"]) for c in tables["category"]] == list(enumerate(taxonomy.general_names))
    assert len({a["name"] for a in tables["attribute"]}) == 8
    assert [v["token"] for v in tables["visibility"]] == ["1", "2", "3", "4"]
    for m in tables["map"]:
        png = (mini_root / m["filename"]).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and m["category"] == "semantic_prior"
    assert {lg["token"] for lg in tables["log"]} == {t for m in tables["map"] for t in m["log_tokens"]}
    names = [s["name"] for s in tables["scene"]]
    splits = official_splits()
    assert names == sorted(splits["mini_train"] + splits["mini_val"])
    for rec in tables["sample_data"]:
        log = next(
            lg
            for lg in tables["log"]
            if lg["token"]
            == next(
                s["log_token"]
                for s in tables["scene"]
                if s["token"] == next(x["scene_token"] for x in tables["sample"] if x["token"] == rec["sample_token"])
            )
        )
        assert rec["filename"] == f"samples/LIDAR_TOP/{log['logfile']}__LIDAR_TOP__{rec['timestamp']}.pcd.bin"
    for rec in tables["panoptic"]:
        assert rec["token"] == rec["sample_data_token"]
        assert rec["filename"] == f"panoptic/{VERSION}/{rec['token']}_panoptic.npz"


def test_chains_and_timestamps(tables, keyframes):
    by_token = {sd["token"]: sd for sd in tables["sample_data"]}
    for scene in tables["scene"]:
        frames = keyframes[scene["name"]]
        assert len(frames) == scene["nbr_samples"] == 5
        assert frames[0]["sample"]["token"] == scene["first_sample_token"]
        assert frames[-1]["sample"]["token"] == scene["last_sample_token"]
        stamps = [f["sample"]["timestamp"] for f in frames]
        assert np.all(np.diff(stamps) == 500_000)
        assert [f["sd"]["timestamp"] for f in frames] == stamps
        # keyframes only: the sensor chain links the keyframes directly
        assert frames[0]["sd"]["prev"] == "" and frames[-1]["sd"]["next"] == ""
        for a, b in pairwise(frames):
            assert a["sd"]["next"] == b["sd"]["token"] and by_token[b["sd"]["token"]]["prev"] == a["sd"]["token"]


def test_scans_labels_and_sensor(tables, keyframes):
    taxonomy = load_taxonomy()
    for frames in keyframes.values():
        for f in frames:
            pts, pan, seg = f["points"], f["panoptic"], f["lidarseg"]
            assert pts.dtype == np.float32 and pan.dtype == np.uint16 and seg.dtype == np.uint8
            assert pan.shape == seg.shape == (pts.shape[0],)
            assert 26_000 < pts.shape[0] < 34_688  # 32 beams x 1,084 firings, minus sky and dropout
            assert np.isfinite(pts).all()
            ring = pts[:, 4]
            assert np.array_equal(ring, np.round(ring)) and ring.min() == 0 and ring.max() == 31
            intensity = pts[:, 3]
            assert np.array_equal(intensity, np.round(intensity)) and intensity.min() >= 0 and intensity.max() <= 255
            assert intensity.max() > 150  # retro-reflective signs, plates and cones
            # the ring is the beam number from the bottom: each point lies on its beam's elevation
            elevation = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
            assert np.abs(elevation - HDL32E_ELEVATION[ring.astype(int)]).max() < 1e-3
            rng = np.linalg.norm(pts[:, :3], axis=1)
            assert rng.min() >= 0.9 and rng.max() < 81.0
            # lidarseg is the panoptic class wherever the panoptic label keeps one
            kept = pan > 0
            assert np.array_equal(pan[kept] // 1000, seg[kept])
            thing = (seg > 0) & (seg < taxonomy.stuff_start_general_index)
            assert np.all(pan[~thing] % 1000 == 0) and np.all(pan[thing & kept] % 1000 > 0)
    for calib in tables["calibrated_sensor"]:
        assert np.allclose(calib["translation"], (0.943713, 0.0, 1.84023), atol=0.01)
        r = quaternion_to_matrix(calib["rotation"]) @ quaternion_to_matrix(REAL_LIDAR_ROTATION).T
        assert np.degrees(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1))) < 0.5
        assert calib["camera_intrinsic"] == []
    for pose in tables["ego_pose"]:
        w, x, y, z = pose["rotation"]
        assert pose["translation"][2] == 0.0 and x == 0.0 and y == 0.0
        assert abs(w * w + z * z - 1.0) < 1e-7


def test_the_road_is_at_z_0_under_the_sensor_mount(keyframes):
    """Road points near the car are 1.84 m below the sensor; in the ego and global frames they lie at z = 0.
    The mount transform the tables give is the one the points were made with."""
    road = load_taxonomy().general_index("flat.driveable_surface")
    for frames in keyframes.values():
        for f in frames:
            near = (f["lidarseg"] == road) & (np.linalg.norm(f["points"][:, :2], axis=1) < 10)
            assert abs(np.median(f["points"][near, 2]) + 1.84) < 0.15  # the mount is tilted by about 1.4 deg
            assert np.abs(f["ego"][near, 2]).max() < 0.08  # 2 cm range noise
            assert np.abs(f["global"][near, 2]).max() < 0.08


# ---------------------------------------------------------------------------------------------
# Classes, instances and motion


def test_every_mini_scene_has_all_16_challenge_classes(keyframes):
    taxonomy = load_taxonomy()
    for name, frames in keyframes.items():
        present = set()
        for f in frames:
            challenge = taxonomy.general_label_to_challenge_label(f["panoptic"])
            sem, inst = challenge // 1000, challenge % 1000
            present |= {int(c) for c in np.unique(sem[(sem >= 11) | ((sem >= 1) & (inst > 0))])}
        assert present == set(range(1, 17)), (name, sorted(set(range(1, 17)) - present))


def _instance_of_annotation(frame: dict, ann: dict, category_index: int) -> set[int]:
    """Instance ids of the frame's points of the annotation's class that lie in its box."""
    w, length, h = ann["size"]
    yaw = 2 * np.arctan2(ann["rotation"][3], ann["rotation"][0])
    d = frame["global"] - np.asarray(ann["translation"])
    lx = np.cos(yaw) * d[:, 0] + np.sin(yaw) * d[:, 1]
    ly = -np.sin(yaw) * d[:, 0] + np.cos(yaw) * d[:, 1]
    inside = (np.abs(lx) <= length / 2) & (np.abs(ly) <= w / 2) & (np.abs(d[:, 2]) <= h / 2)
    inside &= frame["panoptic"] // 1000 == category_index
    return {int(i) for i in np.unique(frame["panoptic"][inside] % 1000)} - {0}


def test_instance_ids_count_from_1_in_order_of_first_appearance_and_stay(tables, keyframes):
    category = {c["token"]: c["index"] for c in tables["category"]}
    instance_cat = {i["token"]: category[i["category_token"]] for i in tables["instance"]}
    anns_of = defaultdict(list)
    for ann in tables["sample_annotation"]:  # table order is the order the devkit counts in
        anns_of[ann["sample_token"]].append(ann)
    for name, frames in keyframes.items():
        expected: dict[str, int] = {}
        seen_ids = set()
        for f in frames:
            for ann in anns_of[f["sample"]["token"]]:
                expected.setdefault(ann["instance_token"], len(expected) + 1)
                ids = _instance_of_annotation(f, ann, instance_cat[ann["instance_token"]])
                assert ids <= {expected[ann["instance_token"]]}, (name, ann["token"], ids)
                assert len(ids) == (1 if ann["num_lidar_pts"] > 0 else 0)
            frame_ids = {int(i) for i in np.unique(f["panoptic"] % 1000)} - {0}
            assert frame_ids <= set(expected.values())
            seen_ids |= frame_ids
        assert set(expected.values()) == set(range(1, len(expected) + 1))
        assert len(seen_ids) > 0.9 * len(expected)  # nearly every annotated object has points somewhere


def test_annotations_match_the_points(tables, keyframes):
    by_sample = defaultdict(list)
    for ann in tables["sample_annotation"]:
        by_sample[ann["sample_token"]].append(ann)
    ann_by_token = {a["token"]: a for a in tables["sample_annotation"]}
    for frames in keyframes.values():
        for f in frames:
            inst = f["panoptic"].astype(np.int64) % 1000
            counts = np.bincount(inst, minlength=1000)
            anns = by_sample[f["sample"]["token"]]
            assert sum(a["num_lidar_pts"] for a in anns) == int((inst > 0).sum())
            for a in anns:
                assert a["num_radar_pts"] == 0 and len(a["size"]) == 3 and min(a["size"]) > 0
                if a["next"]:
                    assert ann_by_token[a["next"]]["prev"] == a["token"]
                    assert ann_by_token[a["next"]]["instance_token"] == a["instance_token"]
            assert sorted(a["num_lidar_pts"] for a in anns if a["num_lidar_pts"]) == sorted(c for c in counts[1:] if c)
    for inst in tables["instance"]:
        chain, tok = [], inst["first_annotation_token"]
        while tok:
            chain.append(tok)
            tok = ann_by_token[tok]["next"]
        assert len(chain) == inst["nbr_annotations"] and chain[-1] == inst["last_annotation_token"]


def test_things_have_plausible_point_counts(tables):
    category = {c["token"]: c["name"] for c in tables["category"]}
    cat_of = {i["token"]: category[i["category_token"]] for i in tables["instance"]}
    peak = defaultdict(int)
    for ann in tables["sample_annotation"]:
        peak[ann["instance_token"]] = max(peak[ann["instance_token"]], ann["num_lidar_pts"])
    counts = np.array(list(peak.values()))
    assert np.mean(counts > 15) > 0.5  # most objects are real instances at their best keyframe
    assert np.median(counts) >= 10 and counts.max() < 15_000
    by_class = defaultdict(list)
    for tok, n in peak.items():
        by_class[cat_of[tok]].append(n)
    for name in (
        "vehicle.car",
        "vehicle.truck",
        "vehicle.bus.rigid",
        "vehicle.trailer",
        "vehicle.construction",
        "movable_object.barrier",
    ):
        assert np.median(by_class[name]) > 15, name
    assert np.max(by_class["human.pedestrian.adult"]) > 40


def test_moving_objects_move_and_parked_ones_stay(tables):
    attr = {a["token"]: a["name"] for a in tables["attribute"]}
    by_token = {a["token"]: a for a in tables["sample_annotation"]}
    stamp = {s["token"]: s["timestamp"] for s in tables["sample"]}
    speeds = defaultdict(list)
    for a in tables["sample_annotation"]:
        if not a["next"]:
            continue
        b = by_token[a["next"]]  # the next annotation of the object (a short occlusion may lie between)
        dt = (stamp[b["sample_token"]] - stamp[a["sample_token"]]) / 1e6
        names = frozenset(attr[t] for t in a["attribute_tokens"])
        dist = np.hypot(b["translation"][0] - a["translation"][0], b["translation"][1] - a["translation"][1])
        speeds[names].append(dist / dt)
    moving = np.array(speeds[frozenset({"vehicle.moving"})])
    walking = np.array(speeds[frozenset({"pedestrian.moving"})])
    parked = np.array(speeds[frozenset({"vehicle.parked"})])
    assert moving.size > 20 and walking.size > 20 and parked.size > 20
    assert np.all(moving > 4.5) and np.all(moving < 13.5)  # lanes drive at 5-13 m/s
    assert np.all(walking > 0.8) and np.all(walking < 1.7)
    assert np.all(parked < 1e-6)


def test_the_ego_drives_on_the_road(tables):
    steps = []
    for scene in tables["scene"]:
        poses = [
            p
            for p in tables["ego_pose"]
            if p["token"]
            in {
                sd["ego_pose_token"]
                for sd in tables["sample_data"]
                if sd["sample_token"] in {s["token"] for s in tables["sample"] if s["scene_token"] == scene["token"]}
            }
        ]
        poses.sort(key=lambda p: p["timestamp"])
        xy = np.array([p["translation"][:2] for p in poses])
        steps.extend(np.linalg.norm(np.diff(xy, axis=0), axis=1))
    speed = np.array(steps) / 0.5
    assert speed.min() > 4.5 and speed.max() < 12.5


# ---------------------------------------------------------------------------------------------
# Sweeps, other versions


def test_sweeps(tmp_path):
    root = make_dataset(tmp_path / "sweeps", version=VERSION, seed=1, scenes=1, keyframes=3, sweeps=True)
    sd = table(root, "sample_data")
    assert len(sd) == 21 and sum(r["is_key_frame"] for r in sd) == 3
    assert len(list((root / "sweeps" / "LIDAR_TOP").iterdir())) == 18
    samples = table(root, "sample")
    order = [r["token"] for r in sorted(sd, key=lambda r: r["timestamp"])]
    by_token = {r["token"]: r for r in sd}
    assert np.all(np.diff([by_token[t]["timestamp"] for t in order]) == 50_000)
    for a, b in pairwise(order):
        assert by_token[a]["next"] == b and by_token[b]["prev"] == a
    stamp = {s["token"]: s["timestamp"] for s in samples}
    for r in sd:  # a sweep belongs to the sample of the next keyframe
        assert stamp[r["sample_token"]] == min(t for t in stamp.values() if t >= r["timestamp"])
        assert r["filename"].startswith("samples/" if r["is_key_frame"] else "sweeps/")
    assert len(table(root, "panoptic")) == 3  # labels for keyframes only
    scene = NuScenesReader(root, VERSION).scene("scene-0061")
    assert [len(g) for g in scene.sweeps] == [0, 9, 9]
    # 20 Hz poses: the ego moves 0.05 s worth of its 5-12 m/s from scan to scan
    scans = [scene.keyframes[0], *scene.sweeps[1], scene.keyframes[1], *scene.sweeps[2], scene.keyframes[2]]
    xy = np.array([s.ego_to_global[:2, 3] for s in scans])
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert np.all(step > 0.2) and np.all(step < 0.65)
    assert all(25_000 < s.load_points().num_points < 34_688 for s in scans[1:10])


def test_test_split_has_no_labels_and_trainval_takes_train_then_val(tmp_path):
    test = make_dataset(tmp_path / "test", version="v1.0-test", seed=0, scenes=1, keyframes=2)
    assert not (test / "v1.0-test" / "panoptic.json").exists() and not (test / "panoptic").exists()
    assert table(test, "sample_annotation", "v1.0-test") == [] and table(test, "instance", "v1.0-test") == []
    assert table(test, "scene", "v1.0-test")[0]["name"] == official_splits()["test"][0]
    trainval = make_dataset(tmp_path / "trainval", version="v1.0-trainval", seed=0, scenes=5, keyframes=1)
    names = [s["name"] for s in table(trainval, "scene", "v1.0-trainval")]
    splits = official_splits()
    assert names == sorted([*splits["train"][:4], splits["val"][0]])


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ConfigError, match="scenes must be between 1 and 10"):
        make_dataset(tmp_path / "x", scenes=11, keyframes=1)
    with pytest.raises(ConfigError, match="traffic"):
        make_dataset(tmp_path / "x", traffic="heavy", keyframes=1)
    with pytest.raises(ConfigError, match="version"):
        make_dataset(tmp_path / "x", version="v2.0", keyframes=1)
    with pytest.raises(ConfigError, match="keyframes"):
        make_dataset(tmp_path / "x", keyframes=0)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError, match="not empty"):
        make_dataset(tmp_path / "full", scenes=1, keyframes=1)
    assert not any(p.name.startswith(".full.synth") for p in tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------
# The command line


def test_cli_help_explains_every_option():
    # rich sizes the help from COLUMNS, not from terminal_width: wide enough that no choice is wrapped
    result = CliRunner().invoke(app, ["synth", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    for option in ("--out", "--version", "--seed", "--scenes", "--keyframes", "--traffic", "--sweeps", "--overwrite",
                   "--jobs"):
        assert option in result.output
    assert "v1.0-trainval" in result.output and "dense" in result.output


def test_cli_makes_refuses_and_overwrites(tmp_path):
    runner = CliRunner()
    out = tmp_path / "ds"
    args = ["synth", "--out", str(out), "--scenes", "1", "--keyframes", "1", "--seed", "2"]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    assert "scene-0061: 1 keyframes" in first.output
    meta = json.loads((out / MARKER).read_text())
    assert meta["version"] == VERSION and meta["seed"] == 2 and meta["scenes"] == ["scene-0061"]
    before = all_files(out)

    again = runner.invoke(app, args)
    assert isinstance(again.exception, DatasetError) and "--overwrite" in str(again.exception)
    other = runner.invoke(app, [*args[:3], "--version", "v1.0-test", *args[3:]])
    assert isinstance(other.exception, DatasetError) and "mix" in str(other.exception)
    assert all_files(out) == before

    replaced = runner.invoke(app, [*args[:-1], "5", "--overwrite"])
    assert replaced.exit_code == 0, replaced.output
    assert json.loads((out / MARKER).read_text())["seed"] == 5 and all_files(out) != before

    bad = runner.invoke(app, ["synth", "--out", str(tmp_path / "b"), "--traffic", "heavy"])
    assert bad.exit_code == 2 and "heavy" in bad.output
    assert runner.invoke(app, ["synth", "--out", str(tmp_path / "b"), "--keyframes", "0"]).exit_code == 2
    assert not (tmp_path / "b").exists()


def test_out_as_dot_or_a_symlink_and_a_failed_overwrite_leave_things_as_they_were(tmp_path, monkeypatch):
    from lptpipe.data.synth import make_dataset

    real = tmp_path / "real"
    real.mkdir()
    (tmp_path / "link").symlink_to(real)
    make_dataset(tmp_path / "link", scenes=1, keyframes=1, seed=2)
    assert (real / MARKER).is_file() and (tmp_path / "link").is_symlink()
    before = all_files(real)
    monkeypatch.chdir(real)
    make_dataset(Path("."), scenes=1, keyframes=1, seed=2, overwrite=True)
    assert all_files(real) == before
    # The swap fails half-way: the earlier dataset is back in place and nothing hidden is left beside it.
    replace = os.replace

    def fail_on_the_new_one(src, dst):
        if ".synth-" in str(src):
            raise OSError(16, "Device or resource busy")
        replace(src, dst)

    monkeypatch.setattr(os, "replace", fail_on_the_new_one)
    with pytest.raises(DatasetError, match="writing the dataset failed"):
        make_dataset(real, scenes=1, keyframes=1, seed=3, overwrite=True)
    monkeypatch.setattr(os, "replace", replace)
    assert all_files(real) == before and sorted(p.name for p in tmp_path.iterdir()) == ["link", "real"]


def test_trainval_scene_names_are_as_many_as_asked_up_to_the_whole_of_train_and_val():
    from lptpipe.config_files import official_splits
    from lptpipe.data.synth.naming import scene_names

    splits = official_splits()
    for count in (2, 80, 750, 751, 850):
        names = scene_names("v1.0-trainval", count)
        assert len(names) == len(set(names)) == count
        in_val = sum(name in set(splits["val"]) for name in names)
        assert in_val == min(150, max(1, count // 5))  # a fifth from val (one at least), no more than val holds
    assert scene_names("v1.0-trainval", 850) == sorted(splits["train"] + splits["val"])

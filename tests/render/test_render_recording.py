"""`lptpipe view`: a Rerun recording of one scene, read back with Rerun's own reader (rerun.chunk.RrdReader)."""

from __future__ import annotations

import errno
import importlib.util
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import cli

from lptpipe.geometry.transforms import transform_points
from lptpipe.taxonomy import LABEL_DIVISOR, load_taxonomy

# The viewer is an optional extra (pip install -e '.[viewer]'); only the test of its absence runs without it.
needs_rerun = pytest.mark.skipif(importlib.util.find_spec("rerun") is None, reason="rerun-sdk (the viewer extra) "
                                 "is not installed")

SCENE = "scene-0103"


@pytest.fixture(scope="module")
def work(oracle_work: Path) -> Path:
    return oracle_work


@pytest.fixture(scope="module")
def recording(work: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    path = tmp_path_factory.mktemp("view-out") / "new" / f"{SCENE}.rrd"
    code, out = cli("view", "--work", work, "--scene", SCENE, "--out", path)
    assert code == 0, out
    return path, out


def read_entities(path: Path) -> dict[str, list[dict[str, list]]]:
    """Entity path -> its chunks, each as column name -> values (one per row)."""
    from rerun.chunk import RrdReader

    found: dict[str, list[dict[str, list]]] = {}
    for chunk in RrdReader(path).store().stream():
        batch = chunk.to_record_batch()
        found.setdefault(chunk.entity_path, []).append({name: batch.column(name).to_pylist()
                                                        for name in batch.schema.names})
    return found


def rows(entities: dict, entity: str, column: str) -> dict[int, object]:
    """keyframe index -> the column's value at that keyframe, over every chunk of the entity."""
    out = {}
    for chunk in entities[entity]:
        for keyframe, value in zip(chunk["keyframe"], chunk[column], strict=True):
            assert keyframe not in out, f"{entity}: keyframe {keyframe} logged twice"
            out[keyframe] = value
    return out


@needs_rerun
def test_the_recording_has_the_entities_and_one_frame_per_keyframe(recording, mini_scene):
    path, out = recording
    assert f"`rerun {path}`" in out and "5 keyframes, prediction and ground truth" in out
    entities = read_entities(path)
    for entity in ("/world", "/world/ego", "/world/ego/vehicle", "/world/prediction/points",
                   "/world/prediction/tracks", "/world/ground_truth/points", "/world/ground_truth/tracks",
                   "/world/ground_truth/boxes"):
        assert entity in entities, sorted(entities)
    keyframes = list(range(len(mini_scene.keyframes)))
    timestamps = [np.datetime64(scan.timestamp, "us") for scan in mini_scene.keyframes]
    for entity in ("/world/ego", "/world/prediction/points", "/world/ground_truth/points",
                   "/world/ground_truth/boxes"):
        times = rows(entities, entity, "time")
        assert sorted(times) == keyframes, entity
        assert [np.datetime64(times[k], "us") for k in keyframes] == timestamps, entity
    assert not any("log_time" in chunk for chunks in entities.values() for chunk in chunks)


@needs_rerun
def test_a_frame_holds_its_scan_in_the_world_frame_with_both_labellings(recording, work, mini_reader, mini_scene):
    from lptpipe.workdir import iter_scene_labels

    entities = read_entities(recording[0])
    k = 2
    scan = mini_scene.keyframes[k]
    cloud = scan.load_points()
    expected = transform_points(scan.sensor_to_global, cloud.points[cloud.valid, :3])
    predicted = dict(iter_scene_labels(work, mini_reader, SCENE))[scan.token][cloud.valid]
    truth = load_taxonomy().general_label_to_challenge_label(scan.load_panoptic())[cloud.valid]
    for source, labels in (("prediction", predicted), ("ground_truth", truth)):
        positions = np.array(rows(entities, f"/world/{source}/points", "Points3D:positions")[k])
        assert positions.shape == (cloud.num_points, 3)  # the synthetic scans have no invalid point
        np.testing.assert_allclose(positions, expected, atol=1e-4)
        classes = rows(entities, f"/world/{source}/points", "Points3D:class_ids")[k]
        tracks = rows(entities, f"/world/{source}/points", "Points3D:keypoint_ids")[k]
        assert classes == (labels // LABEL_DIVISOR).tolist() and tracks == (labels % LABEL_DIVISOR).tolist()
    pose = rows(entities, "/world/ego", "Transform3D:translation")[k]
    np.testing.assert_allclose(pose[0], scan.ego_to_global[:3, 3], rtol=1e-6)


@needs_rerun
def test_track_markers_name_each_predicted_track(recording, work, mini_reader, mini_scene):
    from lptpipe.workdir import iter_scene_labels

    names = load_taxonomy().challenge_names
    entities = read_entities(recording[0])
    labels = dict(iter_scene_labels(work, mini_reader, SCENE))[mini_scene.keyframes[0].token]
    things = np.unique(labels[(labels % LABEL_DIVISOR > 0) & (labels // LABEL_DIVISOR <= 10)])
    shown = rows(entities, "/world/prediction/tracks", "Points3D:labels")[0]
    assert shown == [f"{names[t // LABEL_DIVISOR]} {t % LABEL_DIVISOR}" for t in things.tolist()]


@needs_rerun
def test_the_boxes_are_those_of_the_sample_annotations(recording, mini_root, mini_scene):
    entities = read_entities(recording[0])
    records = json.loads((mini_root / "v1.0-mini" / "sample_annotation.json").read_text())
    k = 1
    mine = [r for r in records if r["sample_token"] == mini_scene.keyframes[k].sample_token]
    assert mine
    centers = np.array(rows(entities, "/world/ground_truth/boxes", "Boxes3D:centers")[k])
    half = np.array(rows(entities, "/world/ground_truth/boxes", "Boxes3D:half_sizes")[k])
    quats = np.array(rows(entities, "/world/ground_truth/boxes", "Boxes3D:quaternions")[k])
    np.testing.assert_allclose(centers, [r["translation"] for r in mine], rtol=1e-6)
    # nuScenes gives width, length, height and w, x, y, z; Rerun takes half sizes along x, y, z and x, y, z, w.
    np.testing.assert_allclose(half, [[r["size"][1] / 2, r["size"][0] / 2, r["size"][2] / 2] for r in mine], rtol=1e-6)
    wxyz = np.array([r["rotation"] for r in mine])
    np.testing.assert_allclose(quats, (wxyz / np.linalg.norm(wxyz, axis=1, keepdims=True))[:, [1, 2, 3, 0]],
                               atol=1e-6)


@needs_rerun
def test_the_class_names_and_colours_are_the_taxonomys(recording):
    from lptpipe.render.palette import CLASS_COLOURS

    (chunk,) = [c for c in read_entities(recording[0])["/world"] if "AnnotationContext:context" in c]
    (context,) = chunk["AnnotationContext:context"][0]  # the one row, a batch of one context
    infos = [entry["class_description"]["info"] for entry in context]
    assert [i["label"] for i in infos] == list(load_taxonomy().challenge_names)
    rgba = [((i["color"] >> 24) & 255, (i["color"] >> 16) & 255, (i["color"] >> 8) & 255) for i in infos]
    assert rgba == [tuple(int(v) for v in c) for c in CLASS_COLOURS]


def _fails_cleanly(out_dir: Path, *args: object) -> str:
    before = sorted(out_dir.rglob("*")) if out_dir.exists() else []
    code, output = cli("view", *args)
    assert code == 2 and output.strip().count("\n") == 0 and "Traceback" not in output, output
    assert (sorted(out_dir.rglob("*")) if out_dir.exists() else []) == before
    return output


@needs_rerun
def test_bad_scenes_are_one_line_each_and_write_nothing(work, tmp_path):
    out = tmp_path / "s.rrd"
    output = _fails_cleanly(tmp_path, "--work", work, "--scene", "scene-9999", "--out", out)
    assert "no scene named 'scene-9999'" in output
    output = _fails_cleanly(tmp_path, "--work", work, "--scene", "scene-0061", "--out", out)
    assert f"{work}: scene scene-0061 was never run here" in output

    unfinished = tmp_path / "unfinished"
    shutil.copytree(work, unfinished)
    (unfinished / SCENE / "stitch.parquet").unlink()
    output = _fails_cleanly(tmp_path, "--work", unfinished, "--scene", SCENE, "--out", out)
    assert f"{unfinished}: 1 scene(s) of the scene to view ({SCENE}) have not finished" in output
    assert "stitch" in output and "lptpipe resume" in output


@needs_rerun
def test_outputs_that_cannot_be_written_are_refused_before_any_work(work, tmp_path):
    (tmp_path / "a-file").write_text("x")
    for out, says in ((tmp_path / "a-file" / "s.rrd", "is a file, not a folder"),
                      (tmp_path, "is a folder"),
                      (tmp_path / "s.png", "ending in .rrd"),
                      (work / "s.rrd", "lies inside the work dir")):
        output = _fails_cleanly(tmp_path, "--work", work, "--scene", SCENE, "--out", out)
        assert f"--out {out}" in output and says in output, output


@needs_rerun
def test_a_write_that_fails_half_way_leaves_nothing(work, tmp_path, monkeypatch):
    from lptpipe.render import recording

    logged = recording.log_frame

    def full_disk(rec, index, frame, taxonomy):
        if index == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        logged(rec, index, frame, taxonomy)

    monkeypatch.setattr(recording, "log_frame", full_disk)
    out = tmp_path / "s.rrd"
    output = _fails_cleanly(tmp_path, "--work", work, "--scene", SCENE, "--out", out)
    assert output.strip() == f"error: {out}: cannot write: No space left on device"


@needs_rerun
def test_a_malformed_box_is_one_line_naming_the_table_and_the_record(work, mini_scene, broken_copy, tmp_path):
    root = broken_copy()
    table = root / "v1.0-mini" / "sample_annotation.json"
    records = json.loads(table.read_text())
    bad = next(r for r in records if r["sample_token"] == mini_scene.keyframes[3].sample_token)
    bad["size"] = [1.0, "wide", 2.0]
    table.write_text(json.dumps(records))  # a copy of its own (broken_copy copies the tables)
    output = _fails_cleanly(tmp_path, "--work", work, "--scene", SCENE, "--out", tmp_path / "s.rrd", "--data", root)
    assert f"{table}: record {bad['token']}: 'size' must be a list of 3 finite numbers" in output


@needs_rerun
def test_a_moved_dataset_is_found_with_data(work, mini_root, tmp_path):
    moved = tmp_path / "work"
    shutil.copytree(work, moved)
    config = json.loads((moved / "run.json").read_text())
    config["config"]["dataroot"] = str(tmp_path / "gone")
    (moved / "run.json").write_text(json.dumps(config))
    out = tmp_path / "s.rrd"
    output = _fails_cleanly(tmp_path, "--work", moved, "--scene", SCENE, "--out", out)
    assert "is not there any more" in output and "pass --data" in output
    code, output = cli("view", "--work", moved, "--scene", SCENE, "--out", out, "--data", mini_root)
    assert code == 0, output
    assert sorted(rows(read_entities(out), "/world/prediction/points", "keyframe")) == list(range(5))


def test_without_the_extra_view_says_how_to_install_it(work, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    output = _fails_cleanly(tmp_path, "--work", work, "--scene", SCENE, "--out", tmp_path / "s.rrd")
    assert "pip install -e '.[viewer]'" in output

"""Submission writer (layout, byte identity), validator (every problem at once) and the CLI."""

from __future__ import annotations

import io
import json
import os
import time
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from lptpipe.cli import app
from lptpipe.config_files import dotted_items
from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.errors import ConfigError, DatasetError
from lptpipe.submission.layout import npz_path, parse_meta_overrides, submission_json_path, submission_meta
from lptpipe.submission.validator import (
    DecodeCounts,
    Problem,
    check_submission_json,
    decode_counts,
    validate_submission,
)
from lptpipe.submission.writer import SubmissionError, SubmissionWriter, encode_npz

# ----------------------------------------------------------------------------------------------
# A tiny dataset in the nuScenes layout, only as much as the reader needs: mini_val's two scenes
# (20 and 3 keyframes) and one mini_train scene, scans of a few dozen points.

VAL_KEYFRAMES = {"scene-0103": 20, "scene-0916": 3}
TRAIN_KEYFRAMES = {"scene-0061": 2}


def _write_tables(root: Path, version: str, scenes: dict[str, int], points: int) -> None:
    tables: dict[str, list] = {k: [] for k in ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor")}
    tables["sensor"] = [{"token": "sensor-lidar", "channel": "LIDAR_TOP", "modality": "lidar"}]
    tables["category"] = [{"token": "cat-0", "name": "noise", "description": "", "index": 0}]
    tables["calibrated_sensor"] = [{
        "token": "cs-lidar", "sensor_token": "sensor-lidar", "translation": [0.9, 0.0, 1.8],
        "rotation": [1.0, 0.0, 0.0, 0.0], "camera_intrinsic": [],
    }]
    (root / "samples" / "LIDAR_TOP").mkdir(parents=True, exist_ok=True)
    for s, (name, count) in enumerate(scenes.items()):
        scene_token = f"scene{s}"
        tokens = [f"{scene_token}smp{i:02d}" for i in range(count)]
        for i, tok in enumerate(tokens):
            t = 1_500_000_000_000_000 + s * 10**8 + i * 500_000
            tables["sample"].append({
                "token": tok, "timestamp": t, "scene_token": scene_token,
                "prev": tokens[i - 1] if i else "", "next": tokens[i + 1] if i + 1 < count else "",
            })
            sd = f"{scene_token}lidar{i:02d}"
            filename = f"samples/LIDAR_TOP/{sd}.pcd.bin"
            np.zeros((points + i, 5), dtype="<f4").tofile(root / filename)  # lengths differ per keyframe
            tables["ego_pose"].append({"token": f"ep-{sd}", "translation": [i, 0.0, 0.0],
                                       "rotation": [1.0, 0.0, 0.0, 0.0], "timestamp": t})
            tables["sample_data"].append({
                "token": sd, "sample_token": tok, "ego_pose_token": f"ep-{sd}", "calibrated_sensor_token": "cs-lidar",
                "filename": filename, "fileformat": "pcd", "timestamp": t, "is_key_frame": True,
                "prev": f"{scene_token}lidar{i - 1:02d}" if i else "",
                "next": f"{scene_token}lidar{i + 1:02d}" if i + 1 < count else "",
            })
        tables["scene"].append({"token": scene_token, "name": name, "first_sample_token": tokens[0],
                                "last_sample_token": tokens[-1], "nbr_samples": count, "log_token": "log"})
    (root / version).mkdir(parents=True, exist_ok=True)
    for name, records in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(records))


@pytest.fixture(scope="module")
def tiny_reader(tmp_path_factory) -> NuScenesReader:
    root = tmp_path_factory.mktemp("tiny_nuscenes")
    _write_tables(root, "v1.0-mini", {**VAL_KEYFRAMES, **TRAIN_KEYFRAMES}, points=40)
    return NuScenesReader(root, "v1.0-mini", use_cache=False)


def keyframes(reader: NuScenesReader, split: str = "mini_val"):
    return [kf for name in reader.split_scene_names(split) for kf in reader.scene(name).keyframes]


def valid_labels(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    cls = rng.integers(0, 17, size=n)
    inst = np.where((cls >= 1) & (cls <= 10), rng.integers(1, 999, size=n), 0)
    return (cls * 1000 + inst).astype(np.uint16)


def write_valid(reader: NuScenesReader, results: Path, task: str = "tracking") -> list:
    writer = SubmissionWriter(results, "mini_val", task)
    kfs = keyframes(reader)
    for i, kf in enumerate(kfs):
        writer.add(kf.token, valid_labels(40 + int(kf.token[-2:]), i))
    writer.finish()
    return kfs


# ----------------------------------------------------------------------------------------------
# Meta


def test_meta_defaults_and_overrides():
    assert submission_meta("tracking") == {
        "task": "tracking", "use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
        "use_external": False,
    }
    flags = parse_meta_overrides(["use_camera=true", "use_map = YES", "use_lidar=1"])
    assert flags == {"use_camera": True, "use_map": True, "use_lidar": True}
    assert submission_meta("segmentation", flags) == {
        "task": "segmentation", "use_camera": True, "use_lidar": True, "use_radar": False, "use_map": True,
        "use_external": False,
    }


def test_meta_refuses_to_say_the_lidar_was_not_used():
    flags = parse_meta_overrides(["use_lidar=0"])
    assert flags == {"use_lidar": False}
    with pytest.raises(ConfigError, match=r"use_lidar=false, but lptpipe's method reads the LiDAR"):
        submission_meta("tracking", flags)


def test_meta_override_errors_name_every_bad_item():
    with pytest.raises(ConfigError) as e:
        parse_meta_overrides(["use_gps=true", "use_map=maybe", "use_radar", "task=tracking"])
    text = str(e.value)
    assert "unknown key 'use_gps'" in text
    assert "use_map='maybe' is not a boolean" in text
    assert "'use_radar' is not key=value" in text
    assert "the task is set with --task" in text
    with pytest.raises(ConfigError, match="task must be one of segmentation, tracking"):
        submission_meta("tracking-lidar")


# ----------------------------------------------------------------------------------------------
# Writer


def test_writer_layout_json_and_np_load(tmp_path):
    labels = {"tokA": valid_labels(50, 0), "tokB": valid_labels(7, 1)}
    writer = SubmissionWriter(tmp_path, "mini_val", "tracking", {"use_map": True})
    for token, lab in labels.items():
        assert writer.add(token, lab) == tmp_path / "panoptic" / "mini_val" / f"{token}_panoptic.npz"
    summary = writer.finish()
    assert summary.files == 2 and summary.stale == ()
    files = sorted(str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*") if p.is_file())
    assert files == ["mini_val/submission.json", "panoptic/mini_val/tokA_panoptic.npz",
                     "panoptic/mini_val/tokB_panoptic.npz"]
    meta = json.loads(submission_json_path(tmp_path, "mini_val").read_text())
    assert meta == {"meta": {"task": "tracking", "use_camera": False, "use_lidar": True, "use_radar": False,
                             "use_map": True, "use_external": False}}
    for token, lab in labels.items():
        with np.load(npz_path(tmp_path, "mini_val", token)) as npz:
            assert npz.files == ["data"]
            assert npz["data"].dtype == np.uint16
            np.testing.assert_array_equal(npz["data"], lab)


def test_identical_inputs_give_identical_bytes_at_any_time(tmp_path, monkeypatch):
    lab = valid_labels(3000, 4)
    first = encode_npz(lab)
    # A zip member records the wall-clock time unless it is fixed: move the clock by a day.
    real = time.time
    monkeypatch.setattr(time, "time", lambda: real() + 86_400 * 3)
    for d in ("a", "b"):
        writer = SubmissionWriter(tmp_path / d, "val", "segmentation")
        writer.add("tok", lab.astype(np.int64))  # any integer dtype, same file
        writer.finish()
    a = npz_path(tmp_path / "a", "val", "tok").read_bytes()
    assert a == npz_path(tmp_path / "b", "val", "tok").read_bytes() == first
    info = zipfile.ZipFile(io.BytesIO(a)).infolist()
    assert [(i.filename, i.date_time, i.compress_type) for i in info] == [
        ("data.npy", (1980, 1, 1, 0, 0, 0), zipfile.ZIP_DEFLATED)
    ]
    assert len(a) < lab.nbytes  # compressed
    assert submission_json_path(tmp_path / "a", "val").read_bytes() == submission_json_path(
        tmp_path / "b", "val").read_bytes()


def test_writer_refuses_what_the_validator_would_reject(tmp_path):
    writer = SubmissionWriter(tmp_path, "val", "tracking")
    cases = {
        "class >= 17": np.array([17000, 4001]),
        "stuff labels carry an instance id": np.array([11003]),
        "void labels": np.array([5]),
        "negative labels": np.array([-1, 4001]),
        "must be 1-D": np.zeros((2, 2), dtype=np.uint16),
        "must be integers": np.array([4001.0]),
        "no labels": np.zeros(0, dtype=np.uint16),
    }
    for text, lab in cases.items():
        with pytest.raises(SubmissionError, match=text):
            writer.add("tok", lab)
    with pytest.raises(SubmissionError, match="not a sample_data token"):
        writer.add("../escape", np.array([4001]))
    writer.add("tok", np.array([4001]))
    with pytest.raises(SubmissionError, match="already added"):
        writer.add("tok", np.array([4001]))
    with pytest.raises(ConfigError, match="unknown key"):
        SubmissionWriter(tmp_path / "x", "val", "tracking", {"use_gps": True})
    assert sorted(p.name for p in (tmp_path / "panoptic" / "val").iterdir()) == ["tok_panoptic.npz"]


def test_an_interrupted_write_leaves_no_file_under_a_real_name(tmp_path, monkeypatch):
    writer = SubmissionWriter(tmp_path, "val", "tracking")

    def fail(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError, match="disk full"):
        writer.add("tok", np.array([4001]))
    assert list((tmp_path / "panoptic" / "val").iterdir()) == []


def test_finish_lists_and_optionally_removes_stale_files(tmp_path):
    old = SubmissionWriter(tmp_path, "val", "tracking")
    old.add("old1", np.array([4001]))
    old.add("keep", np.array([4001]))
    old.finish()
    new = SubmissionWriter(tmp_path, "val", "tracking")
    new.add("keep", np.array([4002]))
    summary = new.finish()
    assert summary.stale == (npz_path(tmp_path, "val", "old1"),)
    assert npz_path(tmp_path, "val", "old1").exists()
    assert new.finish(remove_stale=True).stale == (npz_path(tmp_path, "val", "old1"),)
    assert not npz_path(tmp_path, "val", "old1").exists()


# ----------------------------------------------------------------------------------------------
# Validator


def test_a_valid_submission_has_no_problem(tiny_reader, tmp_path):
    write_valid(tiny_reader, tmp_path)
    assert validate_submission(tmp_path, tiny_reader, "mini_val") == []
    assert validate_submission(tmp_path, tiny_reader, "mini_val", task="tracking") == []


def _save(path: Path, **arrays) -> None:
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def test_every_problem_is_reported_together(tiny_reader, tmp_path):
    kfs = write_valid(tiny_reader, tmp_path)
    folder = tmp_path / "panoptic" / "mini_val"
    n = {kf.token: 40 + int(kf.token[-2:]) for kf in kfs}
    p = {i: folder / f"{kf.token}_panoptic.npz" for i, kf in enumerate(kfs)}
    t = {i: kf.token for i, kf in enumerate(kfs)}
    good = {i: valid_labels(n[t[i]], i) for i in p}

    p[0].unlink()                                                          # missing
    (folder / f"{keyframes(tiny_reader, 'mini_train')[0].token}_panoptic.npz").write_bytes(encode_npz(good[1]))
    (folder / "notatoken_panoptic.npz").write_bytes(encode_npz(good[1]))   # extra, unknown token
    (folder / "readme.txt").write_text("hi")                               # extra, wrong name
    (folder / ".x_panoptic.npz.tmp123").write_bytes(b"")                   # leftover of a write
    (folder / ".x_panoptic.npz.tmp").write_bytes(b"")                      # not a name the writer makes
    (folder / "sub").mkdir()                                               # extra folder
    with open(p[1], "wb") as f:
        np.save(f, good[1])                                                # bare .npy
    p[2].write_text("not a zip")
    _save(p[3], labels=good[3])                                            # wrong key
    _save(p[4], data=good[4], extra=good[4])                               # extra key
    _save(p[5], data=good[5].astype(np.int32))                             # int32: accepted by the devkit
    _save(p[6], data=good[6].astype(np.float32))                           # float: devkit crash
    _save(p[7], data=good[7].reshape(-1, 1))                               # 2-D
    _save(p[8], data=good[8][:-3])                                         # short
    _save(p[9], data=np.zeros(0, dtype=np.uint16))                         # empty
    bad = good[10].copy()
    bad[:4] = [17000, 17001, 20000, 65535]
    _save(p[10], data=bad)                                                 # class >= 17
    bad = good[11].copy()
    bad[:2] = [11001, 16999]
    _save(p[11], data=bad)                                                 # stuff with an instance
    bad = good[12].copy()
    bad[:3] = [1, 2, 999]
    _save(p[12], data=bad)                                                 # void with an instance
    bad = good[13].astype(np.int32)
    bad[:2] = [-1, -5000]
    _save(p[13], data=bad)                                                 # negative (and int32)
    with open(p[14], "wb") as f:
        np.savez(f, data=np.array([object()] * n[t[14]], dtype=object))    # pickled objects
    p[15].write_bytes(p[15].read_bytes()[:60])                             # truncated zip
    _save(p[16], data=good[16].astype(np.uint64))                          # uint64: devkit crash
    _save(p[17], data=good[17].astype(">u2"))                              # big-endian uint16: fine
    submission_json_path(tmp_path, "mini_val").write_text(json.dumps(
        {"meta": {"task": "tracking-lidar", "use_camera": False, "use_lidar": "yes", "use_radar": False,
                  "use_map": False, "colour": 1}, "version": 2}))

    problems = validate_submission(tmp_path, tiny_reader, "mini_val")
    assert all(isinstance(x, Problem) for x in problems)
    found = {(x.path.name, x.kind) for x in problems}
    js = "submission.json"
    expected = {
        (p[0].name, "missing file"),
        (f"{keyframes(tiny_reader, 'mini_train')[0].token}_panoptic.npz", "extra file"),
        ("notatoken_panoptic.npz", "extra file"), ("readme.txt", "extra file"),
        (".x_panoptic.npz.tmp123", "extra file"), (".x_panoptic.npz.tmp", "extra file"), ("sub", "extra file"),
        (p[1].name, "unreadable file"), (p[2].name, "unreadable file"),
        (p[3].name, "wrong key"), (p[4].name, "wrong key"),
        (p[5].name, "wrong dtype"), (p[6].name, "wrong dtype"),
        (p[7].name, "wrong shape"), (p[8].name, "wrong length"), (p[9].name, "wrong length"),
        (p[10].name, "class out of range"), (p[11].name, "instance on stuff"), (p[12].name, "instance on void"),
        (p[13].name, "negative value"), (p[13].name, "wrong dtype"),
        (p[14].name, "unreadable file"), (p[15].name, "unreadable file"), (p[16].name, "wrong dtype"),
        (js, "submission.json"),
    }
    assert found == expected
    by = {(x.path.name, x.kind, x.message) for x in problems}

    def message(name, kind):
        return " | ".join(m for a, k, m in by if a == name and k == kind)

    assert "keyframe 0 of scene-0103" in message(p[0].name, "missing file")
    assert "keyframe of scene-0061, which is not in split mini_val" in message(
        f"{keyframes(tiny_reader, 'mini_train')[0].token}_panoptic.npz", "extra file")
    assert "leftover temporary file" in message(".x_panoptic.npz.tmp123", "extra file")
    assert message(".x_panoptic.npz.tmp", "extra file").startswith("not a keyframe file")
    assert "bare .npy" in message(p[1].name, "unreadable file")
    assert "keys: 'labels'" in message(p[3].name, "wrong key")
    assert "extra arrays 'extra'" in message(p[4].name, "wrong key")
    assert "int32, must be uint16; the devkit still accepts it" in message(p[5].name, "wrong dtype")
    assert "float32" in message(p[6].name, "wrong dtype") and "fails" in message(p[6].name, "wrong dtype")
    assert f"shape ({n[t[7]]}, 1)" in message(p[7].name, "wrong shape")
    assert f"{n[t[8]] - 3} labels for a scan of {n[t[8]]} points" in message(p[8].name, "wrong length")
    assert "4 labels of class >= 17" in message(p[10].name, "class out of range")
    assert "classes 11, 16" in message(p[11].name, "instance on stuff")
    assert "3 void labels" in message(p[12].name, "instance on void")
    assert "2 negative labels (lowest -5000)" in message(p[13].name, "negative value")
    assert "Object arrays" in message(p[14].name, "unreadable file")
    assert "uint64" in message(p[16].name, "wrong dtype")
    js_text = message(js, "submission.json")
    for part in ("'version'", "'colour'", "'tracking-lidar'", "use_lidar must be true or false", "no 'use_external'"):
        assert part in js_text
    # The order is stable: submission.json first, then the folder, then keyframes in scene order.
    assert problems == validate_submission(tmp_path, tiny_reader, "mini_val")
    assert problems[0].path.name == js


def test_submission_json_problems(tmp_path):
    path = tmp_path / "submission.json"
    assert "missing" in check_submission_json(path)[0].message
    path.write_text("{nope")
    assert "not valid JSON" in check_submission_json(path)[0].message
    path.write_text("[]")
    assert "must be a JSON object" in check_submission_json(path)[0].message
    path.write_text("{}")
    assert "no 'meta'" in check_submission_json(path)[0].message
    path.write_text(json.dumps({"meta": submission_meta("segmentation")}))
    assert check_submission_json(path) == []
    [mismatch] = check_submission_json(path, "tracking")
    assert mismatch.kind == "task mismatch" and "'segmentation' but 'tracking'" in mismatch.message
    path.write_text(json.dumps({"meta": {"task": "tracking", "use_lidar": 1}}))
    messages = [x.message for x in check_submission_json(path)]
    assert "meta use_lidar must be true or false, got 1" in messages
    assert sum("meta has no" in m for m in messages) == 4


def test_missing_folders(tiny_reader, tmp_path):
    [only] = validate_submission(tmp_path / "nowhere", tiny_reader, "mini_val")
    assert only.kind == "missing folder"
    from lptpipe.submission.report import render_problems

    assert f"  {tmp_path / 'nowhere'}: results folder not found" in render_problems([only], tmp_path / "nowhere",
                                                                                     "mini_val")
    (tmp_path / "mini_val").mkdir()
    submission_json_path(tmp_path, "mini_val").write_text(json.dumps({"meta": submission_meta("tracking")}))
    [only] = validate_submission(tmp_path, tiny_reader, "mini_val")
    assert "all 23 keyframe files of the 2 scenes of mini_val are missing" in only.message


def _decode_counts_since(before: DecodeCounts) -> tuple[int, int, int]:
    return (decode_counts.files_read - before.files_read, decode_counts.bytes_read - before.bytes_read,
            decode_counts.np_load_decodes - before.np_load_decodes)


def test_hundreds_of_full_size_files_are_decoded_without_np_load(tmp_path):
    # Decoding cost only: 300 files of 34,720 points, checked with the same function the validator maps.
    from lptpipe.submission.validator import check_panoptic_file

    lab = valid_labels(34_720, 0)
    blob = encode_npz(lab)
    paths = []
    for i in range(300):
        path = tmp_path / f"t{i:03d}_panoptic.npz"
        path.write_bytes(blob)
        paths.append(path)
    before = replace(decode_counts)
    results = [check_panoptic_file(path, 34_720) for path in paths]
    assert results == [[]] * 300
    assert _decode_counts_since(before) == (300, 300 * len(blob), 0)
    # An uncompressed archive is valid too, but only np.load decodes it.
    stored = tmp_path / "stored_panoptic.npz"
    np.savez(stored, data=lab)
    before = replace(decode_counts)
    assert check_panoptic_file(stored, 34_720) == []
    assert _decode_counts_since(before) == (1, stored.stat().st_size, 1)


# ----------------------------------------------------------------------------------------------
# CLI


def _invoke(*args: str):
    assert "validate-submission" in [c.name for c in app.registered_commands]
    # typer runs a lone command without its name (cli.py may register only this one so far).
    name = ["validate-submission"] if len(app.registered_commands) > 1 else []
    return CliRunner().invoke(app, [*name, *args])


def test_cli_valid_and_invalid(tiny_reader, tmp_path):
    write_valid(tiny_reader, tmp_path)
    args = [str(tmp_path), "--data", str(tiny_reader.dataroot), "--version", "v1.0-mini", "--split", "mini_val"]
    ok = _invoke(*args, "--task", "tracking")
    assert ok.exit_code == 0, ok.output
    assert "submission valid: 23 keyframes of 2 scenes" in ok.output

    kfs = keyframes(tiny_reader)
    (tmp_path / "panoptic" / "mini_val" / f"{kfs[0].token}_panoptic.npz").unlink()
    (tmp_path / "panoptic" / "mini_val" / f"{kfs[1].token}_panoptic.npz").unlink()
    _save(tmp_path / "panoptic" / "mini_val" / f"{kfs[2].token}_panoptic.npz", data=np.array([17000], dtype=np.uint16))
    bad = _invoke(*args, "--task", "segmentation")
    assert bad.exit_code == 1
    out = bad.output
    assert "submission invalid: 5 problems in 4 files" in out
    assert "missing file (2):" in out and "wrong length (1):" in out and "class out of range (1):" in out
    assert "task mismatch (1):" in out
    assert f"panoptic/mini_val/{kfs[0].token}_panoptic.npz: missing: keyframe 0 of scene-0103" in out


# ----------------------------------------------------------------------------------------------
# With the official devkit on the synthetic mini dataset (fixtures mini_root / mini_reader)

MINI_SPLIT = "mini_val"


@pytest.fixture(scope="module")
def devkit_nusc(mini_root):
    import warnings

    nuscenes = pytest.importorskip("nuscenes.nuscenes")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return nuscenes.NuScenes(version="v1.0-mini", dataroot=str(mini_root), verbose=False)


def devkit_score(nusc, results: Path, out: Path, task: str) -> dict:
    import warnings

    from nuscenes.eval.panoptic.evaluate import NuScenesPanopticEval

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        NuScenesPanopticEval(nusc, results_folder=str(results), eval_set=MINI_SPLIT, task=task,
                             min_inst_points=15, out_dir=str(out)).evaluate()
    return json.loads((out / f"{task}-result.json").read_text())


@pytest.fixture(scope="module")
def mini_truth(mini_reader):
    """Per scene, in order: (lidar token, challenge labels of the ground truth)."""
    from lptpipe.taxonomy import load_taxonomy

    tax = load_taxonomy()
    return [
        [(scan.token, tax.general_label_to_challenge_label(scan.load_panoptic()))
         for scan in mini_reader.scene(name).keyframes]
        for name in mini_reader.split_scene_names(MINI_SPLIT)
    ]


def write_labels(results: Path, labels: dict[str, np.ndarray], task: str = "tracking") -> None:
    writer = SubmissionWriter(results, MINI_SPLIT, task)
    for token, lab in labels.items():
        writer.add(token, lab)
    writer.finish()


def test_devkit_scores_the_written_ground_truth_perfectly(mini_reader, devkit_nusc, mini_truth, tmp_path):
    write_labels(tmp_path / "res", {tok: lab for frames in mini_truth for tok, lab in frames})
    assert validate_submission(tmp_path / "res", mini_reader, MINI_SPLIT, task="tracking") == []
    result = devkit_score(devkit_nusc, tmp_path / "res", tmp_path / "out", "tracking")
    present = {int(c) for frames in mini_truth for _, lab in frames for c in np.unique(lab // 1000) if c}
    assert present == set(range(1, 17))  # the fixture holds every challenge class
    seg, trk = result["segmentation"]["all"], result["tracking"]["all"]
    assert seg["PQ"] == pytest.approx(1.0) and seg["mIoU"] == pytest.approx(1.0)
    for metric in ("PAT", "PQ", "TQ", "PTQ", "LSTQ", "mIoU"):
        assert trk[metric] == pytest.approx(1.0), metric


def test_stitched_triplets_score_like_the_ground_truth(mini_reader, devkit_nusc, mini_truth, tmp_path):
    """Ground truth cut into triplets with fresh random local ids each time, stitched, scored by the devkit."""
    from lptpipe.tracking.stitch import TrackStitcher

    rng = np.random.default_rng(0)
    stitched: dict[str, np.ndarray] = {}
    for frames in mini_truth:
        labels = [lab.astype(np.int64) for _, lab in frames]
        stitcher = TrackStitcher()
        for k, (token, _) in enumerate(frames):
            scans = range(max(0, k - 2), k + 1)
            is_thing = [(labels[s] >= 1000) & (labels[s] < 11000) & (labels[s] % 1000 > 0) for s in scans]
            tracks = np.unique(np.concatenate([labels[s][m] for s, m in zip(scans, is_thing, strict=True)]))
            local_of = rng.permutation(tracks.shape[0]) * 3 + 1  # a fresh local numbering per triplet
            members = []
            for s, m in zip(scans, is_thing, strict=True):
                local = np.zeros(labels[s].shape[0], dtype=np.int64)
                local[m] = local_of[np.searchsorted(tracks, labels[s][m])]
                members.append((s, (labels[s] // 1000).astype(np.uint8), local))
            stitched[token] = stitcher.push(members).panoptic
        assert stitcher.summary().ids_reused == 0
    write_labels(tmp_path / "truth", {tok: lab for frames in mini_truth for tok, lab in frames})
    write_labels(tmp_path / "stitched", stitched)
    assert validate_submission(tmp_path / "stitched", mini_reader, MINI_SPLIT, task="tracking") == []
    truth = devkit_score(devkit_nusc, tmp_path / "truth", tmp_path / "o1", "tracking")
    ours = devkit_score(devkit_nusc, tmp_path / "stitched", tmp_path / "o2", "tracking")
    assert dotted_items(ours) == pytest.approx(dotted_items(truth))
    assert ours["tracking"]["all"]["TQ"] == pytest.approx(1.0)
    # The ids really were renumbered: per class from 1, not the ground truth's scene-wide counter.
    assert any(not np.array_equal(stitched[tok], lab) for frames in mini_truth for tok, lab in frames)


def test_a_submission_called_valid_runs_through_the_devkit(mini_reader, devkit_nusc, mini_truth, tmp_path):
    labels = {tok: valid_labels(lab.shape[0], i) for i, (tok, lab) in
              enumerate(x for frames in mini_truth for x in frames)}
    write_labels(tmp_path / "res", labels)
    assert validate_submission(tmp_path / "res", mini_reader, MINI_SPLIT) == []
    result = devkit_score(devkit_nusc, tmp_path / "res", tmp_path / "out", "tracking")
    assert 0.0 <= result["tracking"]["all"]["PQ"] < 0.2
    assert all(np.isfinite(v) for v in result["segmentation"]["all"].values())


def _npy_bytes(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, array)
    return buf.getvalue()


def _npz_of_npy_header(header: str, payload: bytes = b"") -> bytes:
    """An uncompressed .npz whose data.npy has the given header text (version 1.0), then payload."""
    text = header.encode("latin1")
    text += b" " * (-(10 + len(text) + 1) % 64) + b"\n"
    npy = b"\x93NUMPY\x01\x00" + len(text).to_bytes(2, "little") + text + payload
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as archive:
        archive.writestr("data.npy", npy)
    return buf.getvalue()


BROKEN_FILES = {
    # name: (how the first keyframe's file is replaced, problem kind, does the devkit still run?)
    "float32": (lambda p, lab: _save(p, data=lab.astype(np.float32)), "wrong dtype", False),
    "uint64": (lambda p, lab: _save(p, data=lab.astype(np.uint64)), "wrong dtype", False),
    "int8": (lambda p, lab: _save(p, data=(lab // 1000).astype(np.int8)), "wrong dtype", False),
    "int32": (lambda p, lab: _save(p, data=lab.astype(np.int32)), "wrong dtype", True),
    "class 17": (lambda p, lab: _save(p, data=np.where(np.arange(lab.size) == 0, 17000, lab).astype(np.uint16)),
                 "class out of range", False),
    "negative": (lambda p, lab: _save(p, data=np.where(np.arange(lab.size) == 0, -20000, lab.astype(np.int32))),
                 "negative value", False),
    "short": (lambda p, lab: _save(p, data=lab[:-1]), "wrong length", False),
    "long": (lambda p, lab: _save(p, data=np.concatenate([lab, lab[:1]])), "wrong length", False),
    "2-D": (lambda p, lab: _save(p, data=lab.reshape(-1, 1)), "wrong shape", False),
    "empty": (lambda p, lab: _save(p, data=lab[:0]), "wrong length", False),
    "wrong key": (lambda p, lab: _save(p, labels=lab), "wrong key", False),
    "bare npy": (lambda p, lab: p.write_bytes(_npy_bytes(lab)), "unreadable file", False),
    "missing": (lambda p, lab: p.unlink(), "missing file", False),
    # np.load raises a tokenize error on the first, and tries to allocate 20 TB for the second.
    "garbled header": (lambda p, lab: p.write_bytes(_npz_of_npy_header("{'descr': '<u2', 'shape': (")),
                       "unreadable file", False),
    "huge shape": (lambda p, lab: p.write_bytes(_npz_of_npy_header(
        "{'descr': '<u2', 'fortran_order': False, 'shape': (10000000000000,), }", b"\0" * 64)),
                   "unreadable file", False),
    "stuff instance": (lambda p, lab: _save(p, data=np.where(lab // 1000 >= 11, lab + 1, lab).astype(np.uint16)),
                       "instance on stuff", True),
}


@pytest.mark.parametrize("name", list(BROKEN_FILES))
def test_the_validator_flags_what_the_devkit_crashes_on(name, mini_reader, devkit_nusc, mini_truth, tmp_path):
    labels = {tok: lab for frames in mini_truth for tok, lab in frames}
    write_labels(tmp_path / "res", labels, task="segmentation")
    token, lab = mini_truth[0][0]
    breaker, kind, devkit_runs = BROKEN_FILES[name]
    breaker(npz_path(tmp_path / "res", MINI_SPLIT, token), lab)
    problems = validate_submission(tmp_path / "res", mini_reader, MINI_SPLIT)
    assert kind in {p.kind for p in problems}
    assert {p.path.name for p in problems} == {f"{token}_panoptic.npz"}
    if devkit_runs:
        devkit_score(devkit_nusc, tmp_path / "res", tmp_path / "out", "segmentation")
    else:
        with pytest.raises(Exception):  # noqa: B017 - the devkit fails with assorted built-in errors
            devkit_score(devkit_nusc, tmp_path / "res", tmp_path / "out", "segmentation")


def test_a_split_the_dataset_holds_only_in_part_is_refused(mini_reader, mini_truth, tmp_path):
    # mini holds 4 of val's 150 scenes: a submission of those 4 validated as val would crash the devkit (KeyError on
    # the first missing scene) and be refused by the server.
    labels = {tok: lab for frames in mini_truth for tok, lab in frames}
    write_labels(tmp_path / "res", labels)
    with pytest.raises(DatasetError, match="submissions and the devkit take whole splits only"):
        validate_submission(tmp_path / "res", mini_reader, "val")


def test_cli_user_errors_are_lptpipe_errors(tiny_reader, tmp_path):
    from lptpipe.errors import LptpipeError

    base = [str(tmp_path), "--data", str(tiny_reader.dataroot), "--version", "v1.0-mini"]
    for extra, text in ((["--split", "nosuch"], "unknown split 'nosuch'"),
                        (["--split", "mini_val", "--task", "tracking-lidar"], "task must be one of")):
        result = _invoke(*base, *extra)
        assert isinstance(result.exception, LptpipeError) and text in str(result.exception)

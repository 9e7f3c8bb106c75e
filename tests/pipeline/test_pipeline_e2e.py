"""The whole pipeline on the synthetic mini dataset, as a user runs it: lptpipe run / resume / status / submit."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import cli

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.pipeline.manifest import SceneManifest
from lptpipe.submission.labels import label_value_problems
from lptpipe.workdir import iter_scene_labels

VAL = ("scene-0103", "scene-0916")
STAGES = ("accumulate", "project", "infer", "backproject", "segregate", "stitch")


def val_args(data: Path, work: Path) -> list[str]:
    """`lptpipe run` on the mini_val scenes with the oracle backend, quietly."""
    run = ["run", "--data", data, "--version", "v1.0-mini", "--split", "mini_val", "--work", work]
    return [*run, "--backend", "oracle", "--quiet"]


def run_val(data: Path, work: Path, *extra: str) -> tuple[int, str]:
    return cli(*val_args(data, work), *extra)


def devkit_scores(data: Path, results: Path, out: Path) -> dict:
    from nuscenes import NuScenes
    from nuscenes.eval.panoptic.evaluate import NuScenesPanopticEval

    nusc = NuScenes(version="v1.0-mini", dataroot=str(data), verbose=False)
    NuScenesPanopticEval(
        nusc,
        results_folder=str(results),
        eval_set="mini_val",
        task="tracking",
        min_inst_points=15,
        out_dir=str(out),
        verbose=False,
    ).evaluate()
    return json.loads((out / "tracking-result.json").read_text())["tracking"]["all"]


def stage_runs(work: Path, scene: str) -> dict[str, str]:
    manifest = SceneManifest.load(work / scene, scene)
    return {name: rec.started for name, rec in manifest.stages.items()}


def rerun_stages(data: Path, work: Path, summary: str, *extra: str) -> set[tuple[str, ...]]:
    """`lptpipe run` with `extra` on a finished work dir: the stages each scene reran, as one set."""
    before = {s: stage_runs(work, s) for s in VAL}
    code, out = run_val(data, work, *extra)
    assert code == 0 and summary in out, out
    after = {s: stage_runs(work, s) for s in VAL}
    return {tuple(stage for stage in STAGES if after[s][stage] != before[s][stage]) for s in VAL}


def file_bytes(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def oracle_run(mini_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("oracle") / "work"
    code, out = run_val(mini_root, work)
    assert code == 0, out
    return work


def test_oracle_run_submits_a_valid_submission_the_devkit_scores_high(oracle_run, mini_root, tmp_path):
    results = tmp_path / "results"
    code, out = cli("submit", "--work", oracle_run, "--split", "mini_val", "--out", results)
    assert code == 0, out
    assert "submission written and valid: 10 keyframes of 2 scenes" in out
    code, out = cli(
        "validate-submission",
        results,
        "--data",
        mini_root,
        "--version",
        "v1.0-mini",
        "--split",
        "mini_val",
        "--task",
        "tracking",
    )
    assert code == 0 and "submission valid" in out
    meta = json.loads((results / "mini_val" / "submission.json").read_text())["meta"]
    assert meta == {
        "task": "tracking",
        "use_camera": False,
        "use_lidar": True,
        "use_radar": False,
        "use_map": False,
        "use_external": False,
    }
    scores = devkit_scores(mini_root, results, tmp_path / "devkit")
    # The ceiling of the non-learned parts on 5-keyframe scenes; the 40-keyframe figures of the issue
    # (PQ >= 0.97, TQ >= 0.95, PAT >= 0.95 at every traffic level) are in the slow test below.
    assert scores["PQ"] >= 0.95 and scores["TQ"] >= 0.93 and scores["PAT"] >= 0.94, scores


def test_eval_of_the_work_dir_equals_the_devkit_on_its_submission(oracle_run, mini_root, tmp_path):
    results = tmp_path / "results"
    assert cli("submit", "--work", oracle_run, "--split", "mini_val", "--out", results)[0] == 0
    code, out = cli("eval", "--work", oracle_run, "--split", "mini_val", "--out", tmp_path / "work.json",
                    "--no-progress")
    assert code == 0, out
    ours = json.loads((tmp_path / "work.json").read_text())
    code, out = cli("eval", "--results", results, "--data", mini_root, "--version", "v1.0-mini", "--split",
                    "mini_val", "--out", tmp_path / "results.json", "--no-progress")
    assert code == 0, out
    assert json.loads((tmp_path / "results.json").read_text()) == ours
    reference = devkit_scores(mini_root, results, tmp_path / "devkit")
    for key, value in reference.items():
        assert ours["tracking"]["all"][key] == pytest.approx(value, abs=1e-9), key
    code, out = cli("eval", "--work", oracle_run, "--split", "mini_train", "--no-progress")
    assert code == 2 and "never run here" in out


def test_labels_are_full_length_and_encode_classes_and_tracks(oracle_run, mini_reader):
    for scene in VAL:
        tokens = []
        for token, labels in iter_scene_labels(oracle_run, mini_reader, scene):
            assert labels.dtype == np.uint16
            assert not label_value_problems(labels)
            tokens.append(token)
        assert tokens == [k.token for k in mini_reader.scene(scene).keyframes]


def test_second_run_skips_everything_and_a_parameter_reruns_only_downstream(oracle_run, mini_root):
    before = {s: stage_runs(oracle_run, s) for s in VAL}
    code, out = run_val(mini_root, oracle_run)
    assert code == 0 and "0 stage run(s), 12 up to date" in out, out
    assert {s: stage_runs(oracle_run, s) for s in VAL} == before
    code, out = run_val(mini_root, oracle_run, "--set", "backproject.k=5")
    assert code == 0 and "6 stage run(s), 6 up to date" in out, out
    for scene in VAL:
        after = stage_runs(oracle_run, scene)
        assert [s for s in STAGES if after[s] != before[scene][s]] == ["backproject", "segregate", "stitch"]
        manifest = SceneManifest.load(oracle_run / scene, scene)
        assert manifest.get("backproject").params["k"] == 5
    # Back to the defaults: the same three stages rerun, and the labels come back byte for byte.
    code, out = run_val(mini_root, oracle_run)
    assert code == 0 and "6 stage run(s), 6 up to date" in out, out


def test_the_oracle_at_the_lite_input_size_reruns_infer_on_and_scores_below_the_native_oracle(
    oracle_run, mini_root, tmp_path
):
    def tracking() -> dict:
        out = tmp_path / "metrics.json"
        code, text = cli("eval", "--work", oracle_run, "--split", "mini_val", "--out", out, "--no-progress")
        assert code == 0, text
        return json.loads(out.read_text())["tracking"]["all"]

    native = tracking()
    lite_size = ("--set", "infer.oracle_input_size=[64,1024]")
    rerun = rerun_stages(mini_root, oracle_run, "8 stage run(s), 4 up to date", *lite_size)
    assert rerun == {("infer", "backproject", "segregate", "stitch")}
    lite = tracking()
    # What 64 x 1024 costs a perfect network: small objects and object borders (RESULTS: PAT 0.98 -> 0.87 on
    # 40-keyframe scenes).
    assert 0.9 < lite["PQ"] < native["PQ"] and 0.85 < lite["PAT"] < native["PAT"], (lite, native)
    code, out = run_val(mini_root, oracle_run, "--set", "infer.oracle_input_size=64")
    assert code == 2 and "infer.oracle_input_size must be [] (the native size) or [height, width]" in out, out
    code, out = run_val(mini_root, oracle_run)
    assert code == 0 and "8 stage run(s), 4 up to date" in out, out
    assert tracking() == native


def test_the_later_view_vote_reruns_only_stitch_and_never_changes_stuff(oracle_run, mini_root, mini_reader,
                                                                          tmp_path):
    def labels() -> dict[str, list[np.ndarray]]:
        return {s: [lab for _, lab in iter_scene_labels(oracle_run, mini_reader, s)] for s in VAL}

    plain = labels()
    rerun = rerun_stages(mini_root, oracle_run, "2 stage run(s), 10 up to date", "--set", "stitch.later_view_vote=true")
    assert rerun == {("stitch",)}
    voted = labels()
    changed = not_stuff = 0
    for scene in VAL:
        assert len(voted[scene]) == len(plain[scene])
        for p, v in zip(plain[scene], voted[scene], strict=True):
            assert v.shape == p.shape and not label_value_problems(v)
            stuff = p // 1000 >= 11
            np.testing.assert_array_equal(v[stuff], p[stuff])
            not_stuff += int(np.count_nonzero(~stuff))
            changed += int(np.count_nonzero(v != p))
    # The oracle's triplets agree on almost every point; the few that change are points another scan hides
    # in their pixel in one triplet (void there, or the neighbour's label from the KNN). 86 of 65,941 when
    # this was written, 29 of them void.
    assert 0 < changed < 0.01 * not_stuff
    # The vote reads later scans, which the challenge forbids: submit refuses unless told it is for offline use.
    results = tmp_path / "results"
    submit = ["submit", "--work", oracle_run, "--split", "mini_val", "--out", results]
    code, out = cli(*submit)
    assert code == 2 and "stitch.later_view_vote" in out and "forbids future data" in out, out
    assert "--set stitch.later_view_vote=false" in out and not results.exists()
    code, out = cli(*submit, "--allow-future-data")
    assert code == 0 and "warning:" in out and "submission written and valid" in out, out
    code, out = cli("eval", "--work", oracle_run, "--split", "mini_val", "--out", tmp_path / "m.json", "--no-progress")
    assert code == 0 and "note: offline figures" in out and "PAT" in out, out
    code, out = run_val(mini_root, oracle_run)
    assert code == 0 and "2 stage run(s), 10 up to date" in out, out
    assert all(np.array_equal(a, b) for s in VAL for a, b in zip(labels()[s], plain[s], strict=True))


def test_submit_and_eval_refuse_stale_labels_until_resume(oracle_run, mini_root, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(oracle_run, work)
    results = tmp_path / "results"
    assert cli("submit", "--work", work, "--split", "mini_val", "--out", results)[0] == 0
    submitted = file_bytes(results)
    # backproject alone reruns with k = 5: segregate and stitch still hold the labels of k = 3, which the
    # recorded settings no longer give.
    code, out = run_val(mini_root, work, "--set", "backproject.k=5", "--only", "backproject")
    assert code == 0, out
    code, out = cli("submit", "--work", work, "--split", "mini_val", "--out", results)
    assert code == 2 and "2 scene(s) of mini_val have not finished" in out, out
    assert "stitch stale" in out and "upstream segregate changed" in out and "lptpipe resume" in out
    assert file_bytes(results) == submitted
    code, out = cli("eval", "--work", work, "--split", "mini_val", "--out", tmp_path / "m.json", "--no-progress")
    assert code == 2 and "stitch stale" in out and not (tmp_path / "m.json").exists(), out
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "4 stage run(s), 8 up to date" in out, out
    code, out = cli("submit", "--work", work, "--split", "mini_val", "--out", results)
    assert code == 0 and "submission written and valid" in out, out
    assert file_bytes(results) != submitted
    # The intermediates may go to free disk: stitch's fingerprint still says its labels are current.
    resubmitted = file_bytes(results)
    for scene in VAL:
        for stage in ("accumulate", "project", "infer"):
            (work / scene / f"{stage}.parquet").unlink()
    code, out = cli("submit", "--work", work, "--split", "mini_val", "--out", results)
    assert code == 0 and file_bytes(results) == resubmitted, out


def test_submit_names_every_bad_argument_at_once(oracle_run, tmp_path):
    code, out = cli("submit", "--work", oracle_run, "--split", "mini_val", "--out", tmp_path / "r", "--task",
                    "tracking-lidar", "--meta", "use_lidar=maybe")
    assert code == 2 and "task must be one of" in out and "use_lidar" in out and not (tmp_path / "r").exists(), out
    code, out = cli("submit", "--work", oracle_run, "--split", "mini_val", "--out", tmp_path / "r", "--meta",
                    "use_lidar=false")
    assert code == 2 and "use_lidar=false, but lptpipe's method reads the LiDAR" in out, out
    assert not (tmp_path / "r").exists()
    blocker = tmp_path / "notes.txt"
    blocker.write_text("a file")
    code, out = cli("submit", "--work", oracle_run, "--split", "mini_val", "--out", blocker / "r")
    assert code == 2 and f"--out {blocker / 'r'}: {blocker} is a file, not a folder" in out, out


def test_a_second_submit_into_a_folder_being_written_is_refused_and_writes_nothing(oracle_run, tmp_path):
    from lptpipe.locks import FolderItselfLock

    results = tmp_path / "results"
    submit = ["submit", "--work", oracle_run, "--split", "mini_val", "--out", results]
    assert cli(*submit)[0] == 0
    submitted = file_bytes(results)
    with FolderItselfLock(results, "a submit"):  # as a submit in another process holds it
        code, out = cli(*submit)
        assert code == 2 and f"{results} is in use: another `lptpipe submit` is writing it now" in out, out
        assert file_bytes(results) == submitted
        assert sorted(p.name for p in results.iterdir()) == ["mini_val", "panoptic"]  # no lock file in it
    assert cli(*submit)[0] == 0 and file_bytes(results) == submitted


def test_a_submit_that_fails_leaves_the_earlier_submission_as_it_was(oracle_run, tmp_path, monkeypatch):
    from lptpipe.submission.writer import SubmissionWriter, encode_npz

    results = tmp_path / "results"
    submit = ["submit", "--work", oracle_run, "--split", "mini_val", "--out", results]
    assert cli(*submit)[0] == 0
    # An earlier submission of other labels (every track id one higher), with a keyframe file this run lacks.
    for path in sorted((results / "panoptic" / "mini_val").iterdir()):
        labels = np.load(path)["data"]
        path.write_bytes(encode_npz(np.where((labels // 1000 <= 10) & (labels % 1000 > 0), labels + 1, labels)))
    old = results / "panoptic" / "mini_val" / "0123456789abcdef0123456789abcdef_panoptic.npz"
    old.write_bytes(path.read_bytes())
    submitted = file_bytes(results)
    add = SubmissionWriter.add
    written = []

    def add_until_the_disk_is_full(self, token, labels):
        if len(written) == 7:
            raise OSError(28, "No space left on device")
        written.append(token)
        return add(self, token, labels)

    monkeypatch.setattr(SubmissionWriter, "add", add_until_the_disk_is_full)
    code, out = cli(*submit)  # one line naming --out, not the staging folder it was writing in
    assert code == 2 and out.endswith(f"error: {results}: cannot write: No space left on device"), out
    # Neither some keyframes of the new run beside those of the old, nor the staging folder.
    assert file_bytes(results) == submitted and sorted(p.name for p in results.iterdir()) == ["mini_val", "panoptic"]
    monkeypatch.setattr(SubmissionWriter, "add", add)
    # What no submission writes is never replaced: the command stops before writing, naming it.
    notes = results / "panoptic" / "mini_val" / "NOTES.txt"
    notes.write_text("mine")
    code, out = cli(*submit)
    assert code == 2 and "NOTES.txt" in out and "move it away" in out, out
    assert file_bytes(results) == {**submitted, "panoptic/mini_val/NOTES.txt": b"mine"}
    notes.unlink()
    # Interrupted while the new folders move in: the earlier submission is put back whole.
    import lptpipe.submission.writer as writer

    replace, moves, stop_at = os.replace, [], [3]

    def replace_until_interrupted(src, dst):
        if ".replaced" in str(dst) or Path(dst) in (results / "panoptic" / "mini_val", results / "mini_val"):
            moves.append(dst)
            if len(moves) == stop_at[0]:  # the earlier keyframe folder out, the new one in, the earlier meta not
                raise OSError(5, "Input/output error")
        replace(src, dst)

    monkeypatch.setattr(writer.os, "replace", replace_until_interrupted)
    with pytest.raises(OSError, match="Input/output error"):
        cli(*submit)
    # Into a folder that did not exist: nothing of it is left (the keyframe folder had moved in).
    fresh, results = results, tmp_path / "fresh"
    moves.clear()
    stop_at[0] = 2  # no earlier folders to move out: the new keyframe folder in, not its meta folder
    with pytest.raises(OSError, match="Input/output error"):
        cli("submit", "--work", oracle_run, "--split", "mini_val", "--out", results)
    assert not results.exists()
    results = fresh
    monkeypatch.setattr(writer.os, "replace", replace)
    assert file_bytes(results) == submitted and sorted(p.name for p in results.iterdir()) == ["mini_val", "panoptic"]
    # Killed (SIGKILL) with the earlier keyframe folder moved out: the next submit puts it back first, even one that
    # then stops (here at a file it would not replace).
    killed = results / f".lptpipe-submit-mini_val-{socket.gethostname()}-99999999"
    (killed / ".replaced").mkdir(parents=True)
    os.replace(results / "panoptic" / "mini_val", killed / ".replaced" / "0")
    (results / "mini_val" / "NOTES.txt").write_text("mine")
    assert cli(*submit)[0] == 2
    (results / "mini_val" / "NOTES.txt").unlink()
    assert file_bytes(results) == submitted and sorted(p.name for p in results.iterdir()) == ["mini_val", "panoptic"]
    # What a killed submit leaves (a staging folder, a temporary file) goes with the next one.
    (killed / "panoptic").mkdir(parents=True)
    (results / "panoptic" / "mini_val" / f".{old.name}.tmp4242").write_bytes(b"half")
    (results / "mini_val" / ".submission.json.tmp4242").write_bytes(b"half")
    code, out = cli(*submit)
    assert code == 0 and "removed 1 file(s) of an earlier submission" in out, out
    assert not old.exists() and len(list(old.parent.iterdir())) == len(submitted) - 2
    assert [p.name for p in (results / "mini_val").iterdir()] == ["submission.json"]
    assert sorted(p.name for p in results.iterdir()) == ["mini_val", "panoptic"]
    assert all(file_bytes(results)[name] != content for name, content in submitted.items() if name.endswith(".npz")
               and name in file_bytes(results))


def test_status_shows_done_then_stale_after_a_scan_changes(broken_copy, tmp_path):
    root = broken_copy()
    work = tmp_path / "work"
    assert (
        cli(
            "run",
            "--data",
            root,
            "--version",
            "v1.0-mini",
            "--scene",
            "scene-0103",
            "--work",
            work,
            "--backend",
            "oracle",
            "--quiet",
        )[0]
        == 0
    )
    code, out = cli("status", "--work", work)
    assert code == 0 and "1 scene(s) x 6 stage(s): 6 done" in out, out
    scan = NuScenesReader(root, "v1.0-mini", use_cache=False).scene("scene-0103").keyframes[1]
    points = np.fromfile(scan.path, dtype="<f4").reshape(-1, 5)
    points[:, 3] = np.clip(points[:, 3] + 1, 0, 255)  # another intensity: the same file name, new content
    os.unlink(scan.path)
    points.tofile(scan.path)
    code, out = cli("status", "--work", work)
    assert code == 1 and "6 stale" in out, out
    code, out = cli("status", "--work", work, "--fast")
    assert "6 done" in out
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "6 stage run(s), 0 up to date" in out, out


def test_two_runs_are_byte_identical(oracle_run, mini_root, tmp_path):
    work = tmp_path / "again"
    assert run_val(mini_root, work)[0] == 0
    for scene in VAL:
        for stage in STAGES:
            assert (work / scene / f"{stage}.parquet").read_bytes() == (
                oracle_run / scene / f"{stage}.parquet"
            ).read_bytes()
    a, b = tmp_path / "a", tmp_path / "b"
    assert cli("submit", "--work", oracle_run, "--split", "mini_val", "--out", a)[0] == 0
    assert cli("submit", "--work", work, "--split", "mini_val", "--out", b)[0] == 0
    assert file_bytes(a) == file_bytes(b)


def test_jobs_2_gives_the_same_outputs(oracle_run, mini_root, tmp_path):
    work = tmp_path / "parallel"
    code, out = run_val(mini_root, work, "--jobs", "2")
    assert code == 0, out
    for scene in VAL:
        assert (work / scene / "stitch.parquet").read_bytes() == (oracle_run / scene / "stitch.parquet").read_bytes()


def test_a_broken_scan_fails_its_scene_only(broken_copy, tmp_path):
    root = broken_copy()
    reader = NuScenesReader(root, "v1.0-mini", use_cache=False)
    scan = reader.scene("scene-0916").keyframes[2]
    data = scan.path.read_bytes()
    os.unlink(scan.path)
    scan.path.write_bytes(data[:-13])
    work = tmp_path / "work"
    code, out = run_val(root, work)
    assert code == 1
    assert "scene-0916" in out and scan.path.name in out and "not a multiple of 20" in out
    assert SceneManifest.load(work / "scene-0916", "scene-0916").get("accumulate").status == "failed"
    done = dict(iter_scene_labels(work, reader, "scene-0103"))
    assert len(done) == len(reader.scene("scene-0103").keyframes)
    assert all(not label_value_problems(labels) for labels in done.values())
    # The submission refuses the unfinished split, and says which scene.
    code, out = cli("submit", "--work", work, "--split", "mini_val", "--out", tmp_path / "r")
    assert code == 2 and "scene-0916" in out and "not finished" in out
    # Fix the scan and resume: only the broken scene runs.
    os.unlink(scan.path)
    scan.path.write_bytes(data)
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "6 stage run(s), 6 up to date" in out, out


def test_bad_command_lines_are_clear_errors(mini_root, tmp_path):
    code, out = run_val(mini_root, tmp_path / "w", "--set", "backproject.kk=3")
    assert code == 2 and "kk" in out
    code, out = cli(
        "run", "--data", mini_root, "--version", "v1.0-mini", "--scene", "scene-9999", "--work", tmp_path / "w"
    )
    assert code == 2 and "no scene named 'scene-9999'" in out
    code, out = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--scene", "", "--work", tmp_path / "w")
    assert code == 2 and "no scene named ''" in out
    code, out = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--scene", "scene-0103", "--work", mini_root)
    assert code == 2 and "is the dataset root" in out
    code, out = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--work", tmp_path / "w")
    assert code == 2 and "either --scene" in out
    code, out = cli("resume", "--work", tmp_path / "nowhere")
    assert code == 2 and "run.json" in out


def test_a_parameter_out_of_range_stops_the_command_before_any_work_and_keeps_the_run(oracle_run, mini_root):
    # Each stage's check runs before anything is recorded or computed: the finished run in the work
    # dir, its run.json and every stage output stay as they were.
    before = file_bytes(oracle_run)
    for override, message in [
        ("stitch.iou_threshold=1.5", "stitch.iou_threshold must lie in [0, 1), got 1.5"),
        ("project.height=0", "project.height must be a positive integer, got 0"),
        ("backproject.window=4", "backproject.window must be a positive odd integer, got 4"),
        ("infer.seed=-1", "infer.seed must be an integer >= 0, got -1"),
    ]:
        code, out = run_val(mini_root, oracle_run, "--set", override)
        assert code == 2 and message in out, out
        assert "stage run(s)" not in out, out
    # So do a bad --from, an --only whose inputs the new value makes stale, and a checkpoint that is none.
    (oracle_run.parent / "notes.txt").write_text("not a checkpoint")
    for extra, message in [
        (("--set", "backproject.k=7", "--from", "bogus"), "--from: unknown stage 'bogus'"),
        (("--set", "backproject.k=5", "--only", "stitch"),
         "--only stitch needs the stages before it done and current with these settings, and they are not: "
         "scene-0103: backproject stale (parameters k: 3 -> 5)"),
        (("--backend", "model", "--checkpoint", oracle_run.parent / "none.safetensors"), "model checkpoint not found"),
        (("--backend", "model", "--checkpoint", oracle_run.parent / "notes.txt"), "notes.txt"),
        (("--backend", "model", "--checkpoint", oracle_run.parent), "is a folder, not a model checkpoint"),
    ]:
        code, out = run_val(mini_root, oracle_run, *extra)
        assert code == 2 and message in out and "stage run(s)" not in out, out
    (oracle_run.parent / "notes.txt").unlink()
    assert file_bytes(oracle_run) == before


def test_a_run_of_some_scenes_with_new_settings_says_what_it_does_to_the_others(broken_copy, tmp_path):
    root, work = broken_copy(), tmp_path / "work"
    one = ["run", "--data", root, "--version", "v1.0-mini", "--work", work, "--backend", "oracle", "--quiet"]
    assert cli(*one, "--scene", "scene-0103")[0] == 0
    code, out = cli(*one, "--scene", "scene-0916", "--set", "stitch.iou_threshold=0.2")
    assert code == 0 and "note: the settings of" in out and "stitch.iou_threshold: 0.3 -> 0.2" in out, out
    assert "the 1 scene(s) this run does not cover (scene-0103) keep their labels, now stale" in out
    code, out = cli("status", "--work", work)
    assert "scene-0103  stitch: stale: parameters iou_threshold: 0.3 -> 0.2" in out, out
    # The dataset moves: the same scenes elsewhere are the same inputs, so nothing but scene-0103's stitch reruns.
    moved = broken_copy()
    code, out = cli(*one[:2], moved, *one[3:], "--scene", "scene-0916", "--set", "stitch.iou_threshold=0.2")
    assert code == 0 and f"now reads {moved}" in out and "6 up to date" in out, out
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "1 stage run(s), 11 up to date" in out, out
    # A dataset without the work dir's scenes is another one.
    other = tmp_path / "other"
    assert cli("synth", "--out", other, "--version", "v1.0-mini", "--keyframes", "3", "--scenes", "1")[0] == 0
    code, out = cli(*one[:2], other, *one[3:], "--scene", NuScenesReader(other, "v1.0-mini").scene_names[0])
    assert code == 2 and "so it is another dataset" in out, out
    # A file where the work dir should be.
    (tmp_path / "afile").write_text("")
    for args in ([*one[:5], "--work", tmp_path / "afile", "--scene", "scene-0103"],
                 ["status", "--work", tmp_path / "afile"], ["resume", "--work", tmp_path / "afile" / "w"]):
        code, out = cli(*args)
        assert code == 2 and "afile is a file, not a folder" in out, out


def test_oracle_on_a_split_without_ground_truth_stops_at_once(tmp_path):
    from lptpipe.data.synth import make_dataset

    root = make_dataset(tmp_path / "test", version="v1.0-test", seed=3, scenes=1, keyframes=2)
    scene = NuScenesReader(root, "v1.0-test").scene_names[0]
    code, out = cli(
        "run",
        "--data",
        root,
        "--version",
        "v1.0-test",
        "--scene",
        scene,
        "--work",
        tmp_path / "w",
        "--backend",
        "oracle",
    )
    assert code == 2 and "no panoptic ground truth" in out and "--backend model" in out
    assert not (tmp_path / "w").exists()


# ------------------------------------------------------------------------------------------------
# Killed at any moment, then resumed: the same submission, byte for byte

_RUNNER = """
import sys
from lptpipe.cli import main
sys.argv = ["lptpipe"] + sys.argv[1:]
main()
"""


def _lptpipe(*args: str, env: dict) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", _RUNNER, *map(str, args)], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT
    )


@pytest.mark.parametrize(
    "kill_after", ["accumulate.parquet.tmp", "infer.parquet.tmp", "stitch.parquet.tmp", "scene-0916/project.parquet"]
)
def test_sigkill_then_resume_gives_the_same_submission(kill_after, oracle_run, mini_root, tmp_path):
    env = dict(os.environ)
    work = tmp_path / "work"
    proc = _lptpipe(*val_args(mini_root, work), env=env)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if any(str(p).endswith(kill_after) for p in work.rglob("*")):
            break
        time.sleep(0.005)
    killed = proc.poll() is None
    if killed:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert killed, f"the run ended before {kill_after} appeared"
    resumed = _lptpipe("resume", "--work", work, "--quiet", env=env)
    output = resumed.communicate(timeout=300)[0].decode()
    assert resumed.returncode == 0, output
    assert not list(work.rglob("*.tmp"))
    a, b = tmp_path / "a", tmp_path / "b"
    assert cli("submit", "--work", oracle_run, "--split", "mini_val", "--out", a)[0] == 0
    assert cli("submit", "--work", work, "--split", "mini_val", "--out", b)[0] == 0
    assert file_bytes(a) == file_bytes(b)


# ------------------------------------------------------------------------------------------------
# The oracle ceiling at every traffic level (longer scenes)


@pytest.mark.slow
@pytest.mark.parametrize("traffic", ["sparse", "normal", "dense"])
def test_oracle_ceiling_at_each_traffic_level(traffic, tmp_path):
    from lptpipe.data.synth import make_dataset

    root = make_dataset(tmp_path / "data", version="v1.0-mini", seed=1, keyframes=20, traffic=traffic)
    work = tmp_path / "work"
    code, out = run_val(root, work, "--jobs", "2")
    assert code == 0, out
    assert cli("submit", "--work", work, "--split", "mini_val", "--out", tmp_path / "r")[0] == 0
    scores = devkit_scores(root, tmp_path / "r", tmp_path / "devkit")
    assert scores["PQ"] >= 0.97 and scores["TQ"] >= 0.95 and scores["PAT"] >= 0.95, scores


def test_a_zombie_holds_no_lock():
    from lptpipe.locks import pid_alive

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    deadline = time.monotonic() + 30
    while Path(f"/proc/{child.pid}/stat").read_bytes().rpartition(b")")[2].split()[0] != b"Z":
        assert time.monotonic() < deadline
        time.sleep(0.01)
    assert not pid_alive(child.pid)  # exited, not yet reaped: a killed run's pid looks like this
    child.wait()
    assert not pid_alive(child.pid) and pid_alive(os.getpid())


def test_ctrl_c_says_what_is_kept(oracle_run, monkeypatch, capsys):
    import lptpipe.cli
    import lptpipe.pipeline.run_config

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    # Ctrl-C inside a command, through typer
    monkeypatch.setattr(lptpipe.pipeline.run_config, "load_settings", interrupted)
    monkeypatch.setattr(sys, "argv", ["lptpipe", "status", "--work", str(oracle_run)])
    with pytest.raises(SystemExit) as exit_info:
        lptpipe.cli.main()
    assert exit_info.value.code == 130 and "interrupted: what had finished is kept" in capsys.readouterr().err

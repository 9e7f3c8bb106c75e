"""Damaged work files under a real run (oracle backend, one 5-keyframe scene of the synthetic mini dataset):
a truncated or replaced output, a corrupt page, a planning failure over a finished run, an unreadable
manifest or scene dir, an output this process may not open. Each test breaks its own copy of one finished work
dir."""

from __future__ import annotations

import ctypes
import json
import os
import pickle
import re
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from conftest import cli

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.manifest import SceneManifest
from lptpipe.pipeline.parquet_io import RowGroupReader, parquet_row_count
from lptpipe_stages import accumulate, project

SCENE = "scene-0103"
STAGES = ("accumulate", "project", "infer", "backproject", "segregate", "stitch")


def run_args(data: Path, work: Path, *extra: str, scene: str = SCENE) -> list[str]:
    return ["run", "--data", data, "--version", "v1.0-mini", "--scene", scene, "--work", work, "--backend", "oracle",
            "--quiet", *extra]


def stage_runs(work: Path, scene: str = SCENE) -> dict[str, str]:
    return {name: rec.started for name, rec in SceneManifest.load(work / scene, scene).stages.items()}


def rerun(work: Path, before: dict[str, str]) -> list[str]:
    after = stage_runs(work)
    return [s for s in STAGES if after[s] != before[s]]


@pytest.fixture(scope="module")
def finished(mini_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("damaged") / "work"
    code, out = cli(*run_args(mini_root, work))
    assert code == 0, out
    return work


@pytest.fixture
def work(finished: Path, tmp_path: Path) -> Path:
    """A copy of the finished work dir (its own files, not links) to break."""
    return Path(shutil.copytree(finished, tmp_path / "work"))


def test_a_truncated_output_is_missing_in_status_and_resume_rebuilds_only_it(work, finished):
    output = work / SCENE / "project.parquet"
    os.truncate(output, 1000)
    code, out = cli("status", "--work", work)
    assert code == 1 and "1 scene(s) x 6 stage(s): 5 done, 1 missing" in out, out
    assert f"{SCENE}  project: missing: output project.parquet is damaged (Parquet magic bytes not found" in out
    before = stage_runs(work)
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "1 stage run(s), 5 up to date" in out, out
    # Rebuilt with the same fingerprint, so what follows it stays as it was: the new file is the old one.
    assert rerun(work, before) == ["project"]
    assert output.read_bytes() == (finished / SCENE / "project.parquet").read_bytes()
    assert "6 done" in cli("status", "--work", work, "--fast")[1]


def test_an_output_replaced_by_a_file_of_other_rows_is_damaged(work, finished):
    scene_dir = work / SCENE
    recorded = SceneManifest.load(scene_dir, SCENE).get("segregate").rows
    other = parquet_row_count(scene_dir / "stitch.parquet")
    assert other != recorded
    shutil.copyfile(scene_dir / "stitch.parquet", scene_dir / "segregate.parquet")  # a readable footer
    code, out = cli("status", "--work", work, "--fast")
    assert code == 1 and (f"segregate: missing: output segregate.parquet is damaged (its footer says {other} rows, "
                          f"the manifest recorded {recorded})") in out, out
    before = stage_runs(work)
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "1 stage run(s), 5 up to date" in out, out
    assert rerun(work, before) == ["segregate"]
    assert (scene_dir / "segregate.parquet").read_bytes() == (finished / SCENE / "segregate.parquet").read_bytes()


def test_a_corrupt_page_fails_the_reading_stage_naming_the_file_and_the_stage_to_rerun(work, mini_root):
    # As an older lptpipe wrote it, without the outputs' sha256 (which a run checks before a stage reads them,
    # tests/pipeline/test_pipeline_digests.py): the page CRCs are what catches the damage then.
    manifest = work / SCENE / "manifest.json"
    data = json.loads(manifest.read_text())
    for record in data["stages"].values():
        del record["output_sha256"]
    manifest.write_text(json.dumps(data))
    path = work / SCENE / "infer.parquet"
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    path.write_bytes(bytes(data))
    # The footer is intact, so only reading the pages can tell.
    assert "6 done" in cli("status", "--work", work, "--fast")[1]
    code, out = cli(*run_args(mini_root, work, "--set", "backproject.k=5"))
    assert code == 1, out
    line = re.escape(f"{SCENE}  backproject: {path}: corrupt Parquet in row group ")
    assert re.search(line + r"\d+ \(.+\); rerun with --from infer \[not run: segregate, stitch\]", out), out
    assert "(traceback in" not in out  # the message says it all
    code, out = cli(*run_args(mini_root, work, "--set", "backproject.k=5", "--from", "infer"))
    assert code == 0 and "4 stage run(s), 2 up to date" in out, out


def test_the_metadata_of_a_broken_output_is_a_work_file_error(work):
    project_file, accumulate_file = work / SCENE / "project.parquet", work / SCENE / "accumulate.parquet"
    assert project.image_size(project_file)[0] > 0 and accumulate.num_scans_of(accumulate_file) == 3
    for path, stage, read in [(project_file, "project", project.image_size),
                              (accumulate_file, "accumulate", accumulate.num_scans_of)]:
        os.truncate(path, 1000)
        pattern = re.escape(f"{path}: corrupt Parquet (Parquet magic bytes not found") + r".*" + re.escape(
            f"); rerun with --from {stage}")
        with pytest.raises(WorkFileError, match=pattern):
            read(path)


def test_a_planning_failure_keeps_the_done_entries_whose_outputs_are_intact(broken_copy, tmp_path):
    root = broken_copy()
    work = tmp_path / "work"
    code, out = cli(*run_args(root, work))
    assert code == 0, out
    manifest = work / SCENE / "manifest.json"
    recorded = manifest.read_bytes()
    scan = NuScenesReader(root, "v1.0-mini", use_cache=False).scene(SCENE).keyframes[1].path
    content = scan.read_bytes()
    scan.unlink()  # a hard link to the shared dataset: unlinking it leaves the original alone
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 1, out
    assert (f"{SCENE}  accumulate: {scan}: raw input file not found "
            "[not run: project, infer, backproject, segregate, stitch]") in out, out
    assert manifest.read_bytes() == recorded
    scan.write_bytes(content)
    away = root.rename(root.with_name("away"))  # the whole dataset moved away
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 1 and f"{SCENE}  accumulate: {root}" in out and "not found" in out, out
    assert manifest.read_bytes() == recorded
    code, out = cli("status", "--work", work)
    assert code == 1 and f"{SCENE}  accumulate: stale: cannot be fingerprinted now: {root}" in out, out
    away.rename(root)
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "0 stage run(s), 6 up to date" in out, out


def test_status_shows_an_unreadable_manifest_or_scene_dir_and_lists_the_other_scenes(work, mini_root):
    other = "scene-0916"
    code, out = cli(*run_args(mini_root, work, "--only", "accumulate", scene=other))  # now run.json lists both
    assert code == 0, out
    manifest = work / SCENE / "manifest.json"
    manifest.write_text(manifest.read_text()[:100])
    code, out = cli("status", "--work", work)
    assert code == 1, out
    lines = out.splitlines()
    assert lines[1].split() == [SCENE, *["unreadable"] * 6]
    assert lines[2].split() == [other, "done", *["missing"] * 5]
    assert "2 scene(s) x 6 stage(s): 1 done, 5 missing, 6 unreadable" in out
    assert f"  {SCENE}  (scene): unreadable: {manifest}: not valid JSON (" in out
    assert out.count("unreadable:") == 1 and "never ran" not in out
    shutil.rmtree(work / other)
    (work / other).write_text("not a scene dir")
    code, out = cli("status", "--work", work, "--fast")
    assert code == 1 and f"  {other}  (scene): unreadable: {work / other}: is not a directory" in out, out
    # resume fails both scenes with the same one-line messages, and no traceback.
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 1 and f"{other}  (scene): {work / other}: is not a directory; move it away to run" in out, out
    assert f"{SCENE}  (scene): {manifest}: not valid JSON" in out and "Traceback" not in out, out


def without_permission_bypass(call: Callable[[], object]) -> object:
    """call() in a forked child that file permissions bind: as root (CI), the child first drops every capability,
    CAP_DAC_OVERRIDE included, as an ordinary user never had them. Returns what call returned, or, if it raised,
    the exception's type name and message (lptpipe's errors do not pickle)."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: never returns into pytest
        try:
            if os.geteuid() == 0:
                class Header(ctypes.Structure):
                    _fields_ = [("version", ctypes.c_uint32), ("pid", ctypes.c_int)]

                class Sets(ctypes.Structure):
                    _fields_ = [("effective", ctypes.c_uint32), ("permitted", ctypes.c_uint32),
                                ("inheritable", ctypes.c_uint32)]

                libc = ctypes.CDLL(None, use_errno=True)
                if libc.capset(ctypes.byref(Header(0x20080522, 0)), (Sets * 2)()) != 0:  # _LINUX_CAPABILITY_VERSION_3
                    raise OSError(ctypes.get_errno(), "capset")
            try:
                result: object = call()
            except Exception as e:
                result = (type(e).__name__, str(e))
            os.write(write_end, pickle.dumps(result))
        finally:
            os._exit(0)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as pipe:
        data = pipe.read()
    os.waitpid(pid, 0)
    assert data, "the child process died before it answered"
    return pickle.loads(data)


def test_an_output_this_process_may_not_open_is_named_and_never_rebuilt(work):
    scene_dir = work / SCENE
    path = scene_dir / "project.parquet"
    content, manifest = path.read_bytes(), (scene_dir / "manifest.json").read_bytes()
    path.chmod(0)
    try:
        kind, error = without_permission_bypass(lambda: RowGroupReader(path, project.SCHEMA))
        assert kind == WorkFileError.__name__, error
        assert error.startswith(f"{path}: cannot be read ([Errno 13] ") and "Permission denied" in error, error
        assert error.endswith("); fix its permissions, or those of the work dir, and run again"), error
        code, out = without_permission_bypass(lambda: cli("status", "--work", work, "--fast"))
        assert code == 1 and "1 scene(s) x 6 stage(s): 5 done, 1 unreadable" in out, out
        assert f"  {SCENE}  project: unreadable: {path}: cannot be read (" in out and "(scene)" not in out, out
        # Not damage: a resume stops on it, naming it, rather than rebuild over what may be good work.
        code, out = without_permission_bypass(lambda: cli("resume", "--work", work, "--quiet"))
        assert code == 1 and f"{SCENE}  (scene): {path}: cannot be read (" in out and "Traceback" not in out, out
    finally:
        path.chmod(0o644)
    assert path.read_bytes() == content and (scene_dir / "manifest.json").read_bytes() == manifest
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "0 stage run(s), 6 up to date" in out, out

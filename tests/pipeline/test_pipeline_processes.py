"""The runner across processes: SIGKILL at the dangerous instants, then resume; two runs on one scene."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from test_pipeline_toys import (
    SCENES,
    STAGES,
    ToyResources,
    every,
    make_toy_data,
    manifest,
    outputs,
    statuses,
    toy_params,
)

from lptpipe.locks import FolderLock
from lptpipe.pipeline.runner import run_pipeline
from lptpipe.pipeline.status import work_status

TESTS_DIR = Path(__file__).resolve().parent
DRIVER = (f"import sys; sys.path.insert(0, {str(TESTS_DIR)!r}); import test_pipeline_toys as toys; "
          "sys.exit(toys.main(sys.argv[1:]))")


@pytest.fixture
def toy(tmp_path):
    data = make_toy_data(tmp_path / "data")
    (tmp_path / "hold").mkdir()
    return tmp_path, ToyResources(data)


def driver(tmp_path: Path, *args: str) -> subprocess.Popen:
    command = [sys.executable, "-c", DRIVER, "--work", str(tmp_path / "work"), "--data", str(tmp_path / "data"),
               "--params-dir", str(tmp_path), "--hold-dir", str(tmp_path / "hold"), *args]
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for(path: Path, process: subprocess.Popen, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        if process.poll() is not None:
            raise AssertionError(f"driver exited early ({process.returncode}): {process.communicate()}")
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError(f"{path} did not appear")
        time.sleep(0.01)


def run_here(tmp_path, res, work="work", overrides=()):
    return run_pipeline(STAGES, list(SCENES), tmp_path / work, toy_params(tmp_path, overrides), resources=res,
                        show_progress=False)


def test_sigkill_mid_stage_leaves_nothing_done_looking_and_resume_is_byte_identical(toy):
    tmp_path, res = toy
    reference = run_here(tmp_path, res, work="reference")
    assert reference.ok
    process = driver(tmp_path, "--hold", "scene-0002", "square")
    wait_for(tmp_path / "hold" / "started", process)  # square of scene-0002 has written one row group
    process.kill()
    assert process.wait(timeout=10) == -9
    scene_dir = tmp_path / "work" / "scene-0002"
    assert (scene_dir / "square.parquet.tmp").stat().st_size > 0  # half written ...
    assert not (scene_dir / "square.parquet").exists()  # ... and never under the real name
    entries = manifest(tmp_path / "work", "scene-0002")["stages"]
    assert entries["numbers"]["status"] == "done" and entries["square"]["status"] == "running"
    assert "total" not in entries
    assert not (tmp_path / "work" / "scene-0003").exists()
    table = work_status(tmp_path / "work", scenes=SCENES, stages=STAGES, params=toy_params(tmp_path), resources=res)
    assert table.cell("scene-0002", "square").state == "interrupted"
    assert [table.cell("scene-0001", s).state for s in ("numbers", "square", "total")] == ["done"] * 3

    resumed = run_here(tmp_path, res)
    assert resumed.ok
    assert statuses(resumed) == {
        "scene-0001": dict.fromkeys(("numbers", "square", "total"), "skipped"),
        "scene-0002": {"numbers": "skipped", "square": "ran", "total": "ran"},
        "scene-0003": dict.fromkeys(("numbers", "square", "total"), "ran"),
    }
    assert not list((tmp_path / "work").glob("*/*.tmp"))
    assert outputs(tmp_path / "work") == outputs(tmp_path / "reference")


def test_sigkill_after_the_rename_before_the_manifest_says_done(toy):
    """The dangerous instant: square.parquet holds offset=5 output while the manifest still has the
    offset=1 entry it had before. A later run with offset=1 must not take that file for its own."""
    tmp_path, res = toy
    run_here(tmp_path, res, work="reference")
    run_here(tmp_path, res)
    process = driver(tmp_path, "--scene", "scene-0001", "--set", "square.offset=5", "--kill-before-done", "square")
    assert process.wait(timeout=60) == -9, process.communicate()
    scene_dir = tmp_path / "work" / "scene-0001"
    assert (scene_dir / "square.parquet").read_bytes() != (tmp_path / "reference" / "scene-0001" /
                                                           "square.parquet").read_bytes()
    assert manifest(tmp_path / "work", "scene-0001")["stages"]["square"]["status"] == "running"
    result = run_here(tmp_path, res)
    assert statuses(result)["scene-0001"] == {"numbers": "skipped", "square": "ran", "total": "skipped"}
    assert statuses(result)["scene-0002"] == dict.fromkeys(("numbers", "square", "total"), "skipped")
    assert outputs(tmp_path / "work") == outputs(tmp_path / "reference")


def test_a_second_run_on_a_held_scene_fails_it_at_once(toy):
    tmp_path, res = toy
    process = driver(tmp_path, "--scene", "scene-0001", "--hold", "scene-0001", "numbers")
    wait_for(tmp_path / "hold" / "started", process)
    refused = FolderLock.attempts_refused
    try:
        second = run_here(tmp_path, res)
        holder_still_running = process.poll() is None
        table = work_status(tmp_path / "work", scenes=["scene-0001"])
    finally:
        (tmp_path / "hold" / "release").touch()
    out, err = process.communicate(timeout=60)
    # The second run ended while the first still held the scene, so it did not wait for it; and it tried the
    # lock once, so it did not poll.
    assert holder_still_running
    assert FolderLock.attempts_refused == refused + 1
    assert second.scene("scene-0001").error.startswith(
        f"scene scene-0001 is being processed by another lptpipe run (pid {process.pid}, started ")
    assert second.scene("scene-0002").ok and second.scene("scene-0003").ok
    assert table.cell("scene-0001", "numbers").state == "running"
    assert table.cell("scene-0001", "numbers").detail.startswith(f"pid {process.pid}")
    # The first run finished undisturbed, and its scene is whole.
    assert process.returncode == 0, err
    assert json.loads(out)["statuses"]["scene-0001"] == dict.fromkeys(("numbers", "square", "total"), "ran")
    assert statuses(run_here(tmp_path, res)) == every("skipped")
    run_here(tmp_path, res, work="reference")
    assert outputs(tmp_path / "work") == outputs(tmp_path / "reference")

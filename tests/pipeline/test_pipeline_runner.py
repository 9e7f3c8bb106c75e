"""The stage runner in-process (jobs=1, and jobs=2 against it) on the toy stages of test_pipeline_toys."""

from __future__ import annotations

import os
import shutil
from dataclasses import replace

import numpy as np
import pytest
from test_pipeline_toys import (
    NUMBERS,
    NUMBERS_SCHEMA,
    POINTS,
    SCENES,
    SQUARE,
    STAGES,
    TOTAL,
    TOTAL_SCHEMA,
    TRIPLETS,
    ToyResources,
    every,
    make_toy_data,
    manifest,
    mtimes,
    outputs,
    read_scan,
    statuses,
    toy_params,
    write_scan,
)

from lptpipe.errors import ConfigError
from lptpipe.locks import FolderLock
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.fingerprint import DigestCache
from lptpipe.pipeline.lock import SceneLock
from lptpipe.pipeline.manifest import SceneManifest
from lptpipe.pipeline.parquet_io import RowGroupReader, RowGroupWriter, column_numpy
from lptpipe.pipeline.run_config import load_run_config, save_run_config
from lptpipe.pipeline.runner import run_pipeline
from lptpipe.pipeline.stage import Stage
from lptpipe.pipeline.status import work_status


@pytest.fixture
def toy(tmp_path):
    data = make_toy_data(tmp_path / "data")
    return tmp_path, ToyResources(data)


def run(tmp_path, resources, work="work", overrides=(), stages=STAGES, scenes=SCENES, **kwargs):
    return run_pipeline(stages, list(scenes), tmp_path / work, toy_params(tmp_path, overrides),
                        resources=resources, show_progress=False, **kwargs)


def test_first_run_computes_real_values_and_records_them(toy):
    tmp_path, res = toy
    result = run(tmp_path, res)
    assert result.ok and statuses(result) == every("ran")
    work = tmp_path / "work"
    table = np.fromfile(res.data_dir / "table.bin", dtype=np.float32)
    for scene in SCENES:
        with RowGroupReader(work / scene / "total.parquet", TOTAL_SCHEMA) as total:
            assert total.num_row_groups == TRIPLETS
            for i, group in enumerate(total.iter_row_groups()):
                points = read_scan(res.data_dir / scene / f"scan_{i}.bin")[:30]
                value = (points[:, 3] * np.float32(2.0) + table[i]).astype(np.float32).astype(np.float64)
                assert column_numpy(group, "count")[0] == 30
                assert column_numpy(group, "sum_value")[0] == pytest.approx(value.sum(), rel=1e-12)
                assert column_numpy(group, "sum_squared")[0] == pytest.approx((value**2 + 1.0).sum(), rel=1e-12)
        entry = manifest(work, scene)["stages"]
        assert [entry[s]["status"] for s in ("numbers", "square", "total")] == ["done"] * 3
        assert entry["numbers"]["params"] == {"scale": 2.0, "count": 30}
        assert entry["total"]["params"] == {}
        assert entry["square"]["upstream"] == {"numbers": entry["numbers"]["fingerprint"]}
        assert entry["numbers"]["rows"] == 3 * 30 and entry["total"]["rows"] == 3
        assert entry["numbers"]["output"] == "numbers.parquet" and entry["numbers"]["duration_s"] >= 0
        assert entry["numbers"]["started"].endswith("Z") and entry["numbers"]["error"] is None
        assert len({entry[s]["fingerprint"] for s in entry}) == 3
    assert not list(work.glob("*/*.tmp"))
    assert "9 stage run(s), 0 up to date, 0 failed" in result.summary()


def test_second_run_skips_everything_and_touches_nothing(toy):
    tmp_path, res = toy
    run(tmp_path, res)
    work = tmp_path / "work"
    before, times, entries = outputs(work), mtimes(work), [manifest(work, s) for s in SCENES]
    result = run(tmp_path, res)
    assert result.ok and statuses(result) == every("skipped")
    assert outputs(work) == before and mtimes(work) == times
    assert [manifest(work, s) for s in SCENES] == entries


def test_changed_parameter_reruns_exactly_that_stage_and_downstream(toy):
    tmp_path, res = toy
    run(tmp_path, res)
    work = tmp_path / "work"
    first, times = outputs(work), mtimes(work)
    result = run(tmp_path, res, overrides=["square.offset=3"])
    assert statuses(result) == {s: {"numbers": "skipped", "square": "ran", "total": "ran"} for s in SCENES}
    now, now_times = outputs(work), mtimes(work)
    for scene in SCENES:
        assert now_times[f"{scene}/numbers.parquet"] == times[f"{scene}/numbers.parquet"]
        assert now[f"{scene}/numbers.parquet"] == first[f"{scene}/numbers.parquet"]
        assert now[f"{scene}/square.parquet"] != first[f"{scene}/square.parquet"]
        assert now[f"{scene}/total.parquet"] != first[f"{scene}/total.parquet"]
        assert manifest(work, scene)["stages"]["square"]["params"] == {"offset": 3.0, "power": 2}
    # Back to the defaults: the same two stages rerun and give the first run's bytes again.
    assert statuses(run(tmp_path, res)) == statuses(result)
    assert outputs(work) == first
    # A parameter of the first stage reruns all three.
    assert statuses(run(tmp_path, res, overrides=["numbers.count=10"])) == every("ran")


def test_changed_raw_input_reruns_only_its_scene_and_tables_are_hashed_once(toy):
    tmp_path, res = toy
    digests = DigestCache()
    run(tmp_path, res, digests=digests)
    assert digests.files_hashed == 1 + len(SCENES) * TRIPLETS  # the shared table once, not once per scene
    scan = res.data_dir / "scene-0002" / "scan_1.bin"
    write_scan(scan, np.linspace(-1, 1, POINTS * 4))
    result = run(tmp_path, res)
    assert statuses(result) == {**every("skipped"), **every("ran", scenes=["scene-0002"])}
    write_scan(res.data_dir / "table.bin", np.zeros(TRIPLETS))
    assert statuses(run(tmp_path, res)) == every("ran")


def test_a_deleted_output_is_rebuilt_and_only_it(toy):
    tmp_path, res = toy
    run(tmp_path, res)
    first = outputs(tmp_path / "work")
    (tmp_path / "work" / "scene-0002" / "square.parquet").unlink()
    result = run(tmp_path, res)
    assert statuses(result) == {**every("skipped"), "scene-0002": {"numbers": "skipped", "square": "ran",
                                                                   "total": "skipped"}}
    assert outputs(tmp_path / "work") == first


def test_a_damaged_output_is_missing_and_rebuilt_and_only_it(toy):
    tmp_path, res = toy
    work = tmp_path / "work"
    run(tmp_path, res)
    first = outputs(work)
    os.truncate(work / "scene-0001" / "square.parquet", 100)  # no footer
    shutil.copyfile(work / "scene-0002" / "total.parquet", work / "scene-0002" / "numbers.parquet")  # other rows
    table = work_status(work, stages=STAGES, params=toy_params(tmp_path), resources=res)
    square = table.cell("scene-0001", "square")
    assert square.state == "missing" and square.detail.startswith("output square.parquet is damaged (Parquet magic")
    numbers = table.cell("scene-0002", "numbers")
    assert (numbers.state, numbers.detail) == (
        "missing", f"output numbers.parquet is damaged (its footer says {TRIPLETS} rows, the manifest recorded 90)")
    assert "scene-0001  square: missing: output square.parquet is damaged (" in table.render()
    only = run(tmp_path, res, only_stage="total", scenes=["scene-0001"])
    assert only.scene("scene-0001").outcome("total").message.startswith(
        "cannot run only 'total': upstream stage 'square' has a damaged output file square.parquet (Parquet magic")
    result = run(tmp_path, res)
    assert statuses(result) == {**every("skipped"), "scene-0001": {"numbers": "skipped", "square": "ran",
                                                                   "total": "skipped"},
                                "scene-0002": {"numbers": "ran", "square": "skipped", "total": "skipped"}}
    assert outputs(work) == first


def test_outputs_without_a_manifest_entry_are_not_trusted(toy):
    tmp_path, res = toy
    run(tmp_path, res)
    first = outputs(tmp_path / "work")
    (tmp_path / "work" / "scene-0003" / "manifest.json").unlink()
    result = run(tmp_path, res)
    assert statuses(result) == {**every("skipped"), **every("ran", scenes=["scene-0003"])}
    assert outputs(tmp_path / "work") == first


def test_progress_goes_to_stderr(toy, capsys):
    tmp_path, res = toy
    run_pipeline(STAGES, ["scene-0001"], tmp_path / "work", toy_params(tmp_path), resources=res, show_progress=True)
    captured = capsys.readouterr()
    assert captured.out == ""
    assert "scenes: 100%" in captured.err and "1/1" in captured.err


def test_code_version_bump_reruns_the_stage_and_downstream(toy):
    tmp_path, res = toy
    run(tmp_path, res)
    result = run(tmp_path, res, stages=(NUMBERS, replace(SQUARE, version="2"), TOTAL))
    assert statuses(result) == {s: {"numbers": "skipped", "square": "ran", "total": "ran"} for s in SCENES}


def test_from_stage_reruns_it_and_downstream_even_when_up_to_date(toy):
    tmp_path, res = toy
    run(tmp_path, res)
    first = outputs(tmp_path / "work")
    result = run(tmp_path, res, from_stage="square")
    assert statuses(result) == {s: {"numbers": "skipped", "square": "ran", "total": "ran"} for s in SCENES}
    assert outputs(tmp_path / "work") == first
    # On a fresh work dir the stages before from_stage run because they are missing.
    assert statuses(run(tmp_path, res, work="fresh", from_stage="total")) == every("ran")


def test_only_stage_runs_just_that_stage_on_done_upstream(toy):
    tmp_path, res = toy
    run(tmp_path, res)
    result = run(tmp_path, res, only_stage="square")
    assert statuses(result) == every("ran", stages=("square",))
    assert statuses(run(tmp_path, res)) == every("skipped")  # square's fingerprint did not change


def test_only_stage_refuses_missing_or_stale_upstream(toy):
    tmp_path, res = toy
    result = run(tmp_path, res, only_stage="total")
    assert not result.ok and statuses(result) == every("blocked", stages=("total",))
    message = result.scene("scene-0001").outcome("total").message
    assert message == ("cannot run only 'total': upstream stage 'numbers' never ran; run it first "
                       "(or use --from)")
    assert "scene-0003  total: cannot run only 'total'" in result.summary()
    assert not (tmp_path / "work" / "scene-0001" / "total.parquet").exists()
    run(tmp_path, res)
    stale = run(tmp_path, res, overrides=["square.power=3"], only_stage="total")
    assert "upstream stage 'square' is stale" in stale.scene("scene-0002").outcome("total").message
    (tmp_path / "work" / "scene-0002" / "numbers.parquet").unlink()
    lost = run(tmp_path, res, only_stage="square")
    assert "upstream stage 'numbers' has lost its output file" in lost.scene("scene-0002").outcome("square").message
    assert lost.scene("scene-0001").outcome("square").status == "ran"


def test_a_failing_scene_does_not_stop_the_others(toy):
    tmp_path, res = toy
    broken = res.data_dir / "scene-0002" / "scan_2.bin"
    broken.write_bytes(broken.read_bytes()[:-3])
    nan_scan = res.data_dir / "scene-0003" / "scan_0.bin"
    values = np.fromfile(nan_scan, dtype=np.float32)
    values[3] = np.nan  # intensity of point 0
    write_scan(nan_scan, values)
    result = run(tmp_path, res)
    assert not result.ok
    assert statuses(result) == {
        "scene-0001": {"numbers": "ran", "square": "ran", "total": "ran"},
        "scene-0002": {"numbers": "failed", "square": "blocked", "total": "blocked"},
        "scene-0003": {"numbers": "ran", "square": "failed", "total": "blocked"},
    }
    summary = result.summary()
    assert f"scene-0002  numbers: {broken}: size 637 is not a multiple of 16 bytes" in summary
    assert "[not run: square, total]\n" in summary  # its message says it all: no traceback pointer
    assert "scene-0003  square: ValueError: NaN value in triplet 0 of scene scene-0003 [not run: total]" in summary
    assert f"(traceback in {tmp_path / 'work'}/scene-0003/manifest.json)" in summary
    entry = manifest(tmp_path / "work", "scene-0003")["stages"]["square"]
    assert entry["status"] == "failed" and "raise ValueError" in entry["traceback"]
    assert "total" not in manifest(tmp_path / "work", "scene-0003")["stages"]
    assert not (tmp_path / "work" / "scene-0003" / "square.parquet").exists()
    assert not list((tmp_path / "work").glob("*/*.tmp"))
    # Fixed data: only what failed or was blocked runs again.
    make_toy_data(res.data_dir)
    again = run(tmp_path, res)
    assert again.ok
    assert statuses(again) == {
        "scene-0001": dict.fromkeys(("numbers", "square", "total"), "skipped"),
        "scene-0002": dict.fromkeys(("numbers", "square", "total"), "ran"),
        "scene-0003": dict.fromkeys(("numbers", "square", "total"), "ran"),  # its numbers input changed back
    }


def test_a_missing_raw_input_fails_its_stage_before_anything_runs(toy):
    tmp_path, res = toy
    missing = res.data_dir / "scene-0001" / "scan_0.bin"
    missing.unlink()
    result = run(tmp_path, res)
    assert statuses(result)["scene-0001"] == {"numbers": "failed", "square": "blocked", "total": "blocked"}
    assert result.scene("scene-0001").outcome("numbers").message == f"{missing}: raw input file not found"
    assert result.scene("scene-0002").ok and result.scene("scene-0003").ok
    entry = manifest(tmp_path / "work", "scene-0001")["stages"]["numbers"]
    assert entry["status"] == "failed" and entry["fingerprint"] is None


def broken_inputs(scene, params, resources):
    return {"scene-0001": NUMBERS.inputs(scene, params, resources)}[scene]


def test_a_bug_in_an_inputs_function_fails_that_stage_with_its_traceback(toy):
    tmp_path, res = toy
    result = run(tmp_path, res, stages=(replace(NUMBERS, inputs=broken_inputs), SQUARE, TOTAL))
    assert statuses(result)["scene-0001"] == every("ran")["scene-0001"]
    assert result.scene("scene-0002").outcome("numbers").message == "KeyError: 'scene-0002'"
    assert "scene-0002  numbers: KeyError: 'scene-0002' [not run: square, total] (traceback in" in result.summary()
    entry = manifest(tmp_path / "work", "scene-0002")["stages"]["numbers"]
    assert "in broken_inputs" in entry["traceback"]


def test_a_planning_failure_keeps_a_done_entry_whose_output_is_intact(toy):
    tmp_path, res = toy
    work = tmp_path / "work"
    run(tmp_path, res)
    os.truncate(work / "scene-0003" / "numbers.parquet", 100)
    kept = manifest(work, "scene-0002")
    result = run(tmp_path, res, stages=(replace(NUMBERS, inputs=broken_inputs), SQUARE, TOTAL))
    assert statuses(result)["scene-0002"] == {"numbers": "failed", "square": "blocked", "total": "blocked"}
    assert manifest(work, "scene-0002") == kept
    # The entry is not where the traceback went, so the summary shows it instead of pointing at the manifest.
    summary = result.summary()
    assert "scene-0002  numbers: KeyError: 'scene-0002' [not run: square, total]\n" in summary
    assert "traceback of scene-0002:\n  planning stage 'numbers':\n  Traceback" in summary
    assert "in broken_inputs" in summary.split("traceback of scene-0002:")[1]
    # A damaged output is no work to keep: its entry records the failure.
    entry = manifest(work, "scene-0003")["stages"]["numbers"]
    assert entry["status"] == "failed" and "in broken_inputs" in entry["traceback"]
    assert "scene-0003  numbers: KeyError: 'scene-0003' [not run: square, total] (traceback in" in summary
    again = run(tmp_path, res)
    assert statuses(again)["scene-0002"] == every("skipped")["scene-0002"]
    assert statuses(again)["scene-0003"] == {"numbers": "ran", "square": "skipped", "total": "skipped"}


def crash_after_one_row_group(ctx):
    with RowGroupWriter(ctx.output, NUMBERS_SCHEMA) as out:
        out.write({"triplet": np.zeros(2, np.int32), "index": np.arange(2, dtype=np.int32),
                   "value": np.ones(2, np.float32), "xyz": np.zeros((2, 3), np.float32)})
        assert ctx.output.stat().st_size > 0
        raise RuntimeError("disk on fire")


def write_nothing(ctx):
    return None


def test_a_stage_crashing_mid_write_leaves_no_output_and_the_old_one_is_not_trusted(toy):
    tmp_path, res = toy
    work = tmp_path / "work"
    run(tmp_path, res, scenes=["scene-0001"])
    old = (work / "scene-0001" / "square.parquet").read_bytes()
    crashing = replace(SQUARE, run=crash_after_one_row_group, version="crash")
    result = run(tmp_path, res, scenes=["scene-0001"], stages=(NUMBERS, crashing, TOTAL))
    assert statuses(result)["scene-0001"] == {"numbers": "skipped", "square": "failed", "total": "blocked"}
    assert result.scene("scene-0001").outcome("square").message == "RuntimeError: disk on fire"
    assert not (work / "scene-0001" / "square.parquet.tmp").exists()
    assert (work / "scene-0001" / "square.parquet").read_bytes() == old  # the old file is untouched ...
    assert manifest(work, "scene-0001")["stages"]["square"]["status"] == "failed"  # ... but not done
    assert statuses(run(tmp_path, res, scenes=["scene-0001"]))["scene-0001"]["square"] == "ran"
    silent = replace(TOTAL, run=write_nothing, version="silent")
    result = run(tmp_path, res, scenes=["scene-0001"], stages=(NUMBERS, SQUARE, silent))
    assert result.scene("scene-0001").outcome("total").message == \
        "stage 'total' returned without writing its output total.parquet.tmp"


def test_stray_temporary_files_are_removed(toy):
    tmp_path, res = toy
    run(tmp_path, res)
    scene_dir = tmp_path / "work" / "scene-0002"
    (scene_dir / "square.parquet.tmp").write_bytes(b"half a file")
    (scene_dir / "manifest.json.tmp").write_text("{")
    assert statuses(run(tmp_path, res)) == every("skipped")
    assert not (scene_dir / "square.parquet.tmp").exists() and not (scene_dir / "manifest.json.tmp").exists()


def test_a_locked_scene_fails_at_once_and_is_left_alone(toy):
    tmp_path, res = toy
    run(tmp_path, res)
    scene_dir = tmp_path / "work" / "scene-0002"
    entry = (scene_dir / "manifest.json").read_bytes()
    refused = FolderLock.attempts_refused
    with SceneLock(scene_dir, "scene-0002"):
        result = run(tmp_path, res, overrides=["square.offset=5"])
    # The run ended while the lock was held, so it did not wait for it; and it tried once, so it did not poll.
    assert FolderLock.attempts_refused == refused + 1
    error = result.scene("scene-0002").error
    assert error.startswith("scene scene-0002 is being processed by another lptpipe run (pid ")
    assert "started 20" in error
    assert result.scene("scene-0002").stages == ()
    assert (scene_dir / "manifest.json").read_bytes() == entry
    assert result.scene("scene-0001").ok and result.scene("scene-0003").ok
    assert "scene-0002  (scene): scene scene-0002 is being processed" in result.summary()
    after = run(tmp_path, res, overrides=["square.offset=5"])
    assert statuses(after)["scene-0002"] == {"numbers": "skipped", "square": "ran", "total": "ran"}


def test_two_jobs_give_the_same_bytes_as_one(toy):
    tmp_path, res = toy
    one = run(tmp_path, res, work="one", jobs=1)
    two = run(tmp_path, res, work="two", jobs=2)
    assert one.ok and two.ok and statuses(two) == every("ran")
    assert [s.scene for s in two.scenes] == list(SCENES)
    assert outputs(tmp_path / "one") == outputs(tmp_path / "two")
    assert len(outputs(tmp_path / "two")) == 9
    for scene in SCENES:
        fingerprints = {k: v["fingerprint"] for k, v in manifest(tmp_path / "one", scene)["stages"].items()}
        assert fingerprints == {k: v["fingerprint"] for k, v in manifest(tmp_path / "two", scene)["stages"].items()}
    assert statuses(run(tmp_path, res, work="two", jobs=2)) == every("skipped")


def test_a_worker_killed_mid_scene_fails_only_that_scene(toy):
    tmp_path, res = toy
    dying = replace(res, die=("scene-0002", "square"))
    result = run(tmp_path, dying, jobs=2)
    assert result.scene("scene-0001").ok and result.scene("scene-0003").ok
    error = result.scene("scene-0002").error
    assert "the worker process running scene scene-0002 died (killed by SIGKILL" in error
    scene_dir = tmp_path / "work" / "scene-0002"
    assert manifest(tmp_path / "work", "scene-0002")["stages"]["square"]["status"] == "running"
    assert not (scene_dir / "square.parquet").exists()
    resumed = run(tmp_path, res, jobs=2)
    assert statuses(resumed)["scene-0002"] == {"numbers": "skipped", "square": "ran", "total": "ran"}
    assert not (scene_dir / "square.parquet.tmp").exists()
    run(tmp_path, res, work="ref")
    assert outputs(tmp_path / "work") == outputs(tmp_path / "ref")


def test_notes_reach_the_manifest_and_the_summary(toy):
    tmp_path, res = toy
    result = run(tmp_path, replace(res, note="class 3 ran out of ids"), scenes=["scene-0001"])
    assert result.scene("scene-0001").outcome("total").notes == ("class 3 ran out of ids",)
    assert "notes:\n  scene-0001  total: class 3 ran out of ids" in result.summary()
    assert manifest(tmp_path / "work", "scene-0001")["stages"]["total"]["notes"] == ["class 3 ran out of ids"]


def test_status_reports_done_stale_failed_and_missing(toy):
    tmp_path, res = toy
    work = tmp_path / "work"
    run(tmp_path, res, scenes=["scene-0001", "scene-0002"])
    params = toy_params(tmp_path)
    table = work_status(work, stages=STAGES, params=params, resources=res)
    assert table.complete and table.scenes == ("scene-0001", "scene-0002") and table.stages == STAGES_NAMES
    changed = toy_params(tmp_path, ["square.offset=4"])
    table = work_status(work, scenes=SCENES, stages=STAGES, params=changed, resources=res)
    assert [table.cell("scene-0001", s).state for s in STAGES_NAMES] == ["done", "stale", "stale"]
    assert table.cell("scene-0001", "square").detail == "parameters offset: 1.0 -> 4.0"
    assert table.cell("scene-0001", "total").detail == "upstream square changed"
    assert [table.cell("scene-0003", s).state for s in STAGES_NAMES] == ["missing"] * 3
    (work / "scene-0002" / "total.parquet").unlink()
    write_scan(res.data_dir / "scene-0001" / "scan_0.bin", np.zeros(POINTS * 4))
    table = work_status(work, scenes=SCENES, stages=STAGES, params=params, resources=res)
    assert table.cell("scene-0001", "numbers").detail == "raw inputs changed"
    assert table.cell("scene-0002", "total").state == "missing"
    assert table.counts() == {"done": 2, "stale": 3, "failed": 0, "missing": 4, "damaged": 0, "running": 0,
                              "interrupted": 0, "unreadable": 0}
    text = table.render()
    assert text.splitlines()[0].split() == ["scene", "numbers", "square", "total"]
    assert text.splitlines()[1].split() == ["scene-0001", "stale", "stale", "stale"]
    assert "3 scene(s) x 3 stage(s): 2 done, 3 stale, 4 missing" in text
    assert "scene-0001  numbers: stale: raw inputs changed" in text
    assert "scene-0002  total: missing: output total.parquet was deleted" in text
    assert "never ran" not in text  # scene-0003's three missing stages: the grid says enough
    # Without the stages and parameters only what the manifests say can be shown.
    plain = work_status(work)
    assert plain.cell("scene-0001", "numbers").state == "done" and not plain.checked_staleness
    assert "(staleness not checked" in plain.render()


STAGES_NAMES = ("numbers", "square", "total")


def test_status_shows_failures(toy):
    tmp_path, res = toy
    (res.data_dir / "scene-0003" / "scan_1.bin").write_bytes(b"123")
    run(tmp_path, res)
    table = work_status(tmp_path / "work", stages=STAGES, params=toy_params(tmp_path), resources=res)
    assert table.cell("scene-0003", "numbers").state == "failed"
    assert "size 3 is not a multiple of 16 bytes" in table.cell("scene-0003", "numbers").detail
    assert table.cell("scene-0003", "square").state == "missing"


def test_status_shows_an_unreadable_manifest_or_scene_dir_for_that_scene_only(toy):
    tmp_path, res = toy
    work = tmp_path / "work"
    run(tmp_path, res)
    (work / "scene-0001" / "manifest.json").write_bytes(b"\xff\xfe{")
    shutil.rmtree(work / "scene-0003")
    (work / "scene-0003").write_text("a file where the scene dir was")
    table = work_status(work, scenes=SCENES, stages=STAGES, params=toy_params(tmp_path), resources=res)
    bad_manifest = f"{work / 'scene-0001' / 'manifest.json'}: not UTF-8 text ("
    not_a_dir = f"{work / 'scene-0003'}: is not a directory; move it away to run the scene"
    for name in STAGES_NAMES:
        assert table.cell("scene-0001", name).state == "unreadable"
        assert table.cell("scene-0001", name).detail.startswith(bad_manifest)
        assert table.cell("scene-0002", name).state == "done"
        assert (table.cell("scene-0003", name).state, table.cell("scene-0003", name).detail) == ("unreadable",
                                                                                                 not_a_dir)
    assert table.counts()["unreadable"] == 6 and not table.complete
    text = table.render()
    assert "3 scene(s) x 3 stage(s): 3 done, 6 unreadable" in text
    assert f"  scene-0001  (scene): unreadable: {bad_manifest}" in text
    assert f"  scene-0003  (scene): unreadable: {not_a_dir}" in text and text.count("unreadable:") == 2
    assert work_status(work).scenes == ("scene-0001", "scene-0002")  # listed from the dirs: 0003 is none
    result = run(tmp_path, res)
    assert result.scene("scene-0001").error.startswith(bad_manifest)
    assert (result.scene("scene-0003").error, result.scene("scene-0003").traceback) == (not_a_dir, None)
    assert result.scene("scene-0002").ok


def test_run_config_round_trip_and_errors(tmp_path):
    config = {"dataroot": tmp_path / "nuscenes", "version": "v1.0-mini", "overrides": ("infer.seed=1",),
              "scenes": ["scene-0061"], "jobs": 2}
    path = save_run_config(tmp_path / "w", config)
    assert path == tmp_path / "w" / "run.json"
    assert load_run_config(tmp_path / "w") == {"dataroot": str(tmp_path / "nuscenes"), "version": "v1.0-mini",
                                               "overrides": ["infer.seed=1"], "scenes": ["scene-0061"], "jobs": 2}
    assert not list((tmp_path / "w").glob("*.tmp"))
    with pytest.raises(WorkFileError, match="is this the work dir of an lptpipe run"):
        load_run_config(tmp_path / "elsewhere")
    path.write_text("{")
    with pytest.raises(WorkFileError, match=r"run\.json: not valid JSON"):
        load_run_config(tmp_path / "w")
    with pytest.raises(ConfigError, match="cannot be recorded"):
        save_run_config(tmp_path / "w", {"reader": object()})


def test_bad_calls_are_config_errors(toy):
    tmp_path, res = toy
    with pytest.raises(ConfigError, match="--from: unknown stage 'stich'; the stages are numbers, square, total"):
        run(tmp_path, res, from_stage="stich")
    with pytest.raises(ConfigError, match="exclude each other"):
        run(tmp_path, res, from_stage="square", only_stage="total")
    with pytest.raises(ConfigError, match=r"reads parameter section \[cube\], which stages.toml does not have"):
        run(tmp_path, res, stages=(NUMBERS, replace(SQUARE, params="cube"), TOTAL))
    with pytest.raises(ConfigError, match="stage 'square' reads 'numbers', which is later in the list"):
        run(tmp_path, res, stages=(SQUARE, NUMBERS, TOTAL))
    with pytest.raises(ConfigError, match="which is not in the pipeline"):
        run(tmp_path, res, stages=(SQUARE, TOTAL))
    with pytest.raises(ConfigError, match="two stages are named 'square'"):
        run(tmp_path, res, stages=(NUMBERS, SQUARE, SQUARE))
    with pytest.raises(ConfigError, match=r"scene name '\.\./x' cannot name a work directory"):
        run(tmp_path, res, scenes=["../x"])
    with pytest.raises(ConfigError, match="scenes listed more than once: scene-0001"):
        run(tmp_path, res, scenes=["scene-0001", "scene-0001"])
    with pytest.raises(ConfigError, match="jobs must be a positive integer"):
        run(tmp_path, res, jobs=0)

    def power_at_least_one(params):
        if params["power"] < 1:
            raise ConfigError(f"square.power must be at least 1, got {params['power']}")

    checked = (NUMBERS, replace(SQUARE, check=power_at_least_one), TOTAL)
    with pytest.raises(ConfigError, match=r"square\.power must be at least 1, got 0"):
        run(tmp_path, res, work="checked", stages=checked, overrides=["square.power=0"])
    assert not (tmp_path / "checked").exists()  # refused before the work dir was made
    with pytest.raises(ConfigError, match="check must be a function"):
        Stage("square", "1", write_nothing, check="power >= 1")
    local = Stage("numbers", "1", lambda ctx: None, params="numbers", inputs=NUMBERS.inputs)
    with pytest.raises(ConfigError, match="must be picklable"):
        run(tmp_path, res, stages=(local,), jobs=2)
    with pytest.raises(ConfigError, match="must be lower case"):
        Stage("Project", "1", write_nothing)
    with pytest.raises(ConfigError, match="not a string"):
        Stage("project", "1", write_nothing, upstream="accumulate")
    assert not (tmp_path / "work").exists()


def test_a_corrupt_manifest_fails_its_scene_with_the_file_name(toy):
    tmp_path, res = toy
    run(tmp_path, res)
    path = tmp_path / "work" / "scene-0001" / "manifest.json"
    path.write_text("{not json")
    result = run(tmp_path, res)
    assert result.scene("scene-0001").error.startswith(f"{path}: not valid JSON")
    assert result.scene("scene-0002").ok
    assert SceneManifest.load(path.parent.parent / "scene-0002", "scene-0002").stages["total"].status == "done"

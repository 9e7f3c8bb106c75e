"""The sha256 of every stage output, recorded when the runner commits it and checked where the output is read:
changed bytes inside a data page (the footer intact) are found by `status --verify`, by a run before a stage
reads them, by submit and eval before they read the labels, and `resume` rebuilds them to the same bytes.

One oracle run of the two mini_val scenes of the synthetic mini dataset, shared by the module; each test breaks its
own copy."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import cli

from lptpipe.pipeline.graph import StageGraph
from lptpipe.pipeline.manifest import SceneManifest
from lptpipe_stages import STAGES as PIPELINE

SCENES = ("scene-0103", "scene-0916")
SCENE = SCENES[0]
STAGES = tuple(s.name for s in PIPELINE)
GRAPH = StageGraph(PIPELINE)


def after(stage: str) -> set[str]:
    """The stage and every stage that reads it, directly or not."""
    return set(GRAPH.downstream_of(stage))


def stage_runs(work: Path, scene: str) -> dict[str, str]:
    return {name: rec.started for name, rec in SceneManifest.load(work / scene, scene).stages.items()}


def rerun(work: Path, before: dict[str, dict[str, str]]) -> dict[str, set[str]]:
    """scene -> the stages whose entry was rewritten since `before` (a {scene: stage_runs} taken earlier)."""
    out = {}
    for scene, runs in before.items():
        now = stage_runs(work, scene)
        out[scene] = {s for s in STAGES if now[s] != runs[s]}
    return out


def output_bytes(work: Path) -> dict[tuple[str, str], bytes]:
    return {(scene, s): (work / scene / f"{s}.parquet").read_bytes() for scene in SCENES for s in STAGES}


def flip(path: Path, offset: int, mask: int = 0xFF) -> None:
    data = bytearray(path.read_bytes())
    data[offset] ^= mask
    path.write_bytes(bytes(data))


def data_page_offset(path: Path) -> int:
    """A byte in the middle of the data pages of row group 0's largest column chunk: far from the footer."""
    row_group = pq.ParquetFile(path).metadata.row_group(0)
    chunk = max((row_group.column(i) for i in range(row_group.num_columns)), key=lambda c: c.total_compressed_size)
    end = (chunk.dictionary_page_offset or chunk.data_page_offset) + chunk.total_compressed_size
    return (chunk.data_page_offset + end) // 2


def footer_length(path: Path) -> int:
    """The length of a Parquet file's footer metadata, from the 4 bytes before its closing magic."""
    with open(path, "rb") as f:
        f.seek(-8, 2)
        return int.from_bytes(f.read(4), "little")


def status_states(out: str) -> dict[str, list[str]]:
    """scene -> its row of states, from `lptpipe status`'s grid."""
    rows = [line.split() for line in out.splitlines()[1:1 + len(SCENES)]]
    return {row[0]: row[1:] for row in rows}


@pytest.fixture(scope="module")
def finished(mini_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("digests") / "work"
    code, out = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--split", "mini_val", "--work", work,
                    "--backend", "oracle", "--quiet")
    assert code == 0, out
    return work


@pytest.fixture(scope="module")
def pristine(finished: Path) -> dict[tuple[str, str], bytes]:
    return output_bytes(finished)


@pytest.fixture
def work(finished: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(finished, tmp_path / "work"))


def test_a_flipped_byte_in_a_data_page_of_each_output_is_damaged_and_resume_rebuilds_the_same_bytes(work, pristine):
    paths = {s: work / SCENE / f"{s}.parquet" for s in STAGES}
    for path in paths.values():
        flip(path, data_page_offset(path))
    code, out = cli("status", "--work", work, "--fast")
    assert code == 0 and "12 done" in out, out  # the footers are intact: status without --verify cannot tell
    code, out = cli("status", "--work", work, "--verify")
    assert code == 1 and status_states(out)[SCENE] == ["damaged"] * 6, out
    assert "2 scene(s) x 6 stage(s): 6 done, 6 damaged" in out, out
    for stage, path in paths.items():
        assert f"  {SCENE}  {stage}: damaged: {path}: its sha256 is " in out, out
    before = {scene: stage_runs(work, scene) for scene in SCENES}
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "6 stage run(s), 6 up to date" in out, out
    assert "rebuilt, with the stages after it: its output was damaged (recorded: " in out, out
    assert rerun(work, before) == {SCENE: set(STAGES), SCENES[1]: set()}
    assert output_bytes(work) == pristine
    code, out = cli("status", "--work", work, "--verify")
    assert code == 0 and "12 done" in out and "(verified: " in out, out


def test_a_run_finds_a_damaged_upstream_before_its_stage_reads_it(work, pristine, mini_root):
    path = work / SCENE / "infer.parquet"
    flip(path, data_page_offset(path))
    before = {scene: stage_runs(work, scene) for scene in SCENES}
    # backproject reruns and reads infer: the run hashes infer first, finds it changed, and rebuilds it too.
    code, out = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--scene", SCENE, "--work", work,
                    "--backend", "oracle", "--quiet", "--from", "backproject")
    assert code == 0 and "4 stage run(s), 2 up to date" in out, out
    assert f"{SCENE}  infer: rebuilt, with the stages after it: its output was damaged (found before it was read: " \
           f"{path}: its sha256 is " in out, out
    assert rerun(work, before)[SCENE] == after("infer")
    assert output_bytes(work) == pristine


def test_only_is_refused_on_a_damaged_upstream_which_resume_then_rebuilds(work, pristine, mini_root):
    path = work / SCENE / "project.parquet"
    flip(path, data_page_offset(path))
    code, out = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--scene", SCENE, "--work", work,
                    "--backend", "oracle", "--quiet", "--only", "backproject")
    assert code == 1 and f"cannot run only 'backproject': upstream stage 'project' has a damaged output file " \
                         f"({path}: its sha256 is " in out, out
    assert status_states(cli("status", "--work", work, "--fast")[1])[SCENE][1] == "damaged"
    before = {scene: stage_runs(work, scene) for scene in SCENES}
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and rerun(work, before)[SCENE] == after("project"), out
    assert output_bytes(work) == pristine


def test_submit_and_eval_name_a_damaged_stitch_file_and_resume_fixes_it(work, pristine, tmp_path):
    path = work / SCENE / "stitch.parquet"
    flip(path, data_page_offset(path))
    results = tmp_path / "results"
    for args in (["submit", "--work", work, "--split", "mini_val", "--out", results],
                 ["eval", "--work", work, "--split", "mini_val", "--no-progress"]):
        code, out = cli(*args)
        error = out.splitlines()[-1]
        assert code == 2 and error.startswith("error: ") and len(out.splitlines()) == 1, out
        assert f"{SCENE}: stitch damaged ({path}: its sha256 is " in error, out
        assert f"run `lptpipe resume --work {work}`" in error and "Traceback" not in out, out
    assert not results.exists()
    before = {scene: stage_runs(work, scene) for scene in SCENES}
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and rerun(work, before) == {SCENE: {"stitch"}, SCENES[1]: set()}, out
    assert output_bytes(work) == pristine
    code, out = cli("submit", "--work", work, "--split", "mini_val", "--out", results)
    assert code == 0 and "submission written and valid" in out, out


def test_status_exits_0_when_everything_is_done_and_1_otherwise(work, pristine):
    assert cli("status", "--work", work)[0] == 0
    assert cli("status", "--work", work, "--fast", "--verify")[0] == 0
    output = work / SCENES[1] / "segregate.parquet"
    output.unlink()
    code, out = cli("status", "--work", work, "--fast")
    assert code == 1 and "11 done, 1 missing" in out, out
    output.write_bytes(pristine[(SCENES[1], "segregate")])
    assert cli("status", "--work", work, "--fast")[0] == 0
    manifest = work / SCENE / "manifest.json"
    data = json.loads(manifest.read_text())
    data["stages"]["stitch"]["status"] = "running"  # as a run killed in stitch leaves it
    manifest.write_text(json.dumps(data))
    code, out = cli("status", "--work", work, "--fast")
    assert code == 1 and "11 done, 1 interrupted" in out, out


def test_an_old_manifest_without_digests_reads_as_done_but_unverified(work):
    for scene in SCENES:
        manifest = work / scene / "manifest.json"
        data = json.loads(manifest.read_text())
        for record in data["stages"].values():
            del record["output_sha256"]
        manifest.write_text(json.dumps(data))
    code, out = cli("status", "--work", work, "--verify")
    assert code == 0 and "12 done" in out, out
    assert f"; 12 output(s) of {', '.join(sorted(STAGES))} have none recorded" in out, out
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "0 stage run(s), 12 up to date" in out, out  # not rebuilt for that alone
    code, out = cli("resume", "--work", work, "--quiet", "--from", "stitch")
    assert code == 0 and "2 stage run(s), 10 up to date" in out, out
    records = SceneManifest.load(work / SCENE, SCENE).stages
    assert records["stitch"].output_sha256 is not None and records["segregate"].output_sha256 is None
    code, out = cli("status", "--work", work, "--verify")
    assert code == 0 and "; 10 output(s) of " in out, out


def test_seeded_byte_flips_anywhere_are_found_and_repaired_to_the_same_bytes(finished, pristine, tmp_path):
    """Rounds of random flips, in a random set of outputs of each scene at once: each flip is reported, by the
    footer check (missing) or the sha256 (damaged), and one resume per round rebuilds exactly those stages (with
    those after the damaged ones) to the bytes of the first run."""
    work = Path(shutil.copytree(finished, tmp_path / "work"))
    rng = np.random.default_rng(20240611)
    cases = 0
    while cases < 32:
        flipped: dict[str, list[str]] = {}
        for scene in SCENES:
            chosen = [s for s in STAGES if rng.random() < 0.7] or [STAGES[rng.integers(len(STAGES))]]
            for stage in chosen:
                path = work / scene / f"{stage}.parquet"
                size = path.stat().st_size
                # A quarter of the flips in the footer (its metadata and the 8 bytes after it), so that both
                # checks are exercised: uniform over the file, nearly all would land in the pages.
                start = size - footer_length(path) - 8 if rng.random() < 0.25 else 0
                flip(path, int(rng.integers(start, size)), 1 << int(rng.integers(8)))
            flipped[scene] = chosen
            cases += len(chosen)
        code, out = cli("status", "--work", work, "--verify")
        assert code == 1 and "Traceback" not in out, out
        states = status_states(out)
        expected: dict[str, set[str]] = {}
        for scene, chosen in flipped.items():
            row = dict(zip(STAGES, states[scene], strict=True))
            assert {s for s, state in row.items() if state != "done"} == set(chosen), (flipped, out)
            assert all(row[s] in ("damaged", "missing") for s in chosen), (flipped, out)
            # A footer that no longer reads is rebuilt like a deleted file, alone; changed bytes with all after them.
            expected[scene] = {s for s in chosen if row[s] == "missing"}.union(
                *(after(s) for s in chosen if row[s] == "damaged"))
        before = {scene: stage_runs(work, scene) for scene in SCENES}
        code, out = cli("resume", "--work", work, "--quiet")
        assert code == 0, (flipped, out)
        assert rerun(work, before) == expected, (flipped, out)
        assert output_bytes(work) == pristine, flipped

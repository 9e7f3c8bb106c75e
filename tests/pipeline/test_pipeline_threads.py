"""Threads per worker: workers x threads within the CPUs, what the workers really got, and run.json's record."""

from __future__ import annotations

import os

import numba
import pyarrow as pa
import pytest
import torch

from lptpipe.errors import ConfigError
from lptpipe.pipeline import threads as threads_module
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.parquet_io import RowGroupReader, RowGroupWriter
from lptpipe.pipeline.result import RunResult
from lptpipe.pipeline.run_config import RunSettings
from lptpipe.pipeline.runner import run_pipeline
from lptpipe.pipeline.stage import Stage
from lptpipe.pipeline.threads import available_cpus, cpus_from_cgroup_quota, thread_env, threads_per_worker

SCENES = ("scene-0001", "scene-0002")
PROBE_SCHEMA = pa.schema([
    ("pid", pa.int64()), ("torch", pa.int64()), ("numba", pa.int64()), ("omp", pa.string()), ("numba_env", pa.string()),
])


def probe_run(ctx) -> None:
    """What the process running the stage was given: a worker must have it before any stage runs."""
    with RowGroupWriter(ctx.output, PROBE_SCHEMA) as out:
        out.write({"pid": [os.getpid()], "torch": [torch.get_num_threads()], "numba": [numba.get_num_threads()],
                   "omp": [os.environ.get("OMP_NUM_THREADS")], "numba_env": [os.environ.get("NUMBA_NUM_THREADS")]})


PROBE = (Stage("probe", "1", probe_run),)


def probed(work, scenes=SCENES) -> list[dict]:
    rows = []
    for scene in scenes:
        with RowGroupReader(work / scene / "probe.parquet", PROBE_SCHEMA) as src:
            rows.append({k: v[0] for k, v in src.read_row_group(0).to_pydict().items()})
    return rows


def run(tmp_path, work="work", scenes=SCENES, **kwargs) -> RunResult:
    result = run_pipeline(PROBE, list(scenes), tmp_path / work, {}, show_progress=False, **kwargs)
    assert result.ok, result.summary()
    return result


@pytest.mark.parametrize(("text", "cpus"), [
    ("max 100000", None), ("max 100000\n", None), ("200000 100000\n", 2.0), ("150000 100000", 1.5),
    ("", None), ("banana", None), ("200000", None), ("x 100000", None), ("0 100000", None), ("100000 0", None),
])
def test_cgroup_quota(text, cpus):
    assert cpus_from_cgroup_quota(text) == cpus


def test_available_cpus_is_the_affinity_within_the_quota(tmp_path, monkeypatch):
    affinity = len(os.sched_getaffinity(0))
    cpu_max = tmp_path / "cpu.max"
    monkeypatch.setattr(threads_module, "CGROUP_CPU_MAX", cpu_max)
    assert available_cpus() == affinity  # no such file: no quota
    cpu_max.write_text("max 100000\n")
    assert available_cpus() == affinity
    cpu_max.write_text("150000 100000\n")  # one and a half CPUs: one thread that never waits for the throttle
    assert available_cpus() == 1
    cpu_max.write_text("50000 100000\n")
    assert available_cpus() == 1  # never none
    cpu_max.write_text(f"{(affinity + 4) * 100000} 100000\n")
    assert available_cpus() == affinity  # a quota above the affinity does not add CPUs


@pytest.mark.parametrize(("jobs", "cpus", "threads"), [
    (1, 2, 2), (2, 2, 1), (3, 2, 1), (4, 2, 1), (1, 16, 16), (2, 16, 8), (3, 16, 5), (4, 16, 4),
])
def test_threads_per_worker_divides_the_cpus(jobs, cpus, threads):
    assert threads_per_worker(jobs, None, cpus) == threads


def test_threads_per_worker_takes_an_explicit_value_and_refuses_a_bad_one():
    assert threads_per_worker(4, 3, cpus=2) == 3  # the user's word, oversubscribed or not
    assert threads_per_worker(1, None) == available_cpus()
    for bad in (0, -1, True, 1.5):
        with pytest.raises(ConfigError, match="threads must be a positive integer"):
            threads_per_worker(1, bad, cpus=2)
    with pytest.raises(ConfigError, match="jobs must be a positive integer"):
        threads_per_worker(0, None, cpus=2)
    assert thread_env(2) == {"OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "2",
                             "NUMBA_NUM_THREADS": "2"}


def test_the_summary_says_what_was_chosen():
    assert RunResult("w", (), workers=2, threads=1, cpus=2).summary().splitlines()[1] == \
        "2 worker(s) x 1 thread(s) on 2 CPU(s)"
    assert RunResult("w", (), workers=2, threads=3, cpus=2).parallelism() == \
        "2 worker(s) x 3 thread(s) on 2 CPU(s) (more threads than CPUs)"
    assert len(RunResult("w", ()).summary().splitlines()) == 1  # a result that did not record it


def test_workers_get_their_share_of_the_cpus_before_any_stage(tmp_path):
    omp_before = os.environ.get("OMP_NUM_THREADS")
    result = run(tmp_path, jobs=2)
    cpus = available_cpus()
    assert (result.workers, result.cpus, result.threads) == (2, cpus, max(1, cpus // 2))
    assert result.workers * result.threads <= cpus or result.threads == 1
    seen = probed(tmp_path / "work")
    assert len({row["pid"] for row in seen} | {os.getpid()}) == 3  # two workers, neither this process
    for row in seen:
        assert (row["torch"], row["numba"]) == (result.threads, result.threads)
        assert row["omp"] == row["numba_env"] == str(result.threads)
    assert os.environ.get("OMP_NUM_THREADS") == omp_before  # the parent's environment is as it was
    assert f"2 worker(s) x {result.threads} thread(s) on {cpus} CPU(s)" in result.summary()


def test_an_explicit_thread_count_reaches_every_worker(tmp_path):
    result = run(tmp_path, jobs=2, threads=3)  # 3: no machine's automatic share for two workers of 2 to 7 CPUs
    assert (result.workers, result.threads) == (2, 3)
    for row in probed(tmp_path / "work"):
        assert (row["torch"], row["numba"], row["omp"], row["numba_env"]) == (3, 3, "3", "3")


def test_in_process_the_threads_hold_for_the_run_only(tmp_path, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result = run(tmp_path, threads=2)
        assert (result.workers, result.threads) == (1, 2)
        row = probed(tmp_path / "work")[0]
        assert (row["pid"], row["torch"], row["omp"]) == (os.getpid(), 2, "2")
        assert torch.get_num_threads() == 1 and "OMP_NUM_THREADS" not in os.environ
        # One scene runs in-process whatever --jobs says, with all the CPUs.
        result = run(tmp_path, work="one", scenes=SCENES[:1], jobs=4)
        assert (result.workers, result.threads) == (1, available_cpus())
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)


def test_a_bad_thread_count_stops_the_run_before_any_scene(tmp_path):
    with pytest.raises(ConfigError, match="threads must be a positive integer, got 0"):
        run_pipeline(PROBE, list(SCENES), tmp_path / "work", {}, show_progress=False, jobs=2, threads=0)
    assert not (tmp_path / "work").exists()


def test_run_json_records_the_threads_and_reads_an_old_one_as_automatic(tmp_path):
    path = tmp_path / "run.json"
    settings = RunSettings("/data", "v1.0-mini", ("scene-0001",), jobs=2, threads=3)
    assert settings.to_json()["threads"] == 3
    assert RunSettings.from_json(settings.to_json(), path) == settings
    old = {k: v for k, v in settings.to_json().items() if k != "threads"}
    assert RunSettings.from_json(old, path).threads is None
    for bad in (0, "2", True, 1.5):
        with pytest.raises(WorkFileError, match="'threads' must be a positive integer or null"):
            RunSettings.from_json({**old, "threads": bad}, path)

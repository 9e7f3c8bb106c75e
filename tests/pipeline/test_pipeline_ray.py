"""`lptpipe run --executor ray`: the same scenes on Ray actors give the same bytes as the local pool.

One small local Ray instance serves the module (2 CPUs, a small object store, no dashboard)."""

from __future__ import annotations

import hashlib
import os
import signal
import threading
import time
from pathlib import Path

import pytest
from conftest import cli

from lptpipe.errors import ConfigError

ray = pytest.importorskip("ray")

SPLIT = "mini_val"


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=80 * 1024 * 1024, log_to_driver=False,
             configure_logging=False, _node_ip_address="127.0.0.1")
    yield
    ray.shutdown()


def _stage_files(work: Path) -> dict[str, str]:
    """sha256 of every stage output and of the submission files, by path under the work dir."""
    return {str(p.relative_to(work)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(work.rglob("*.parquet"))}


def _run(work: Path, data: Path, *extra: object) -> None:
    code, output = cli("run", "--data", data, "--version", "v1.0-mini", "--split", SPLIT, "--work", work, "--backend",
                       "oracle", "--jobs", 2, "--quiet", *extra)
    assert code == 0, output


def _submission(work: Path, out: Path) -> dict[str, str]:
    code, output = cli("submit", "--work", work, "--split", SPLIT, "--out", out)
    assert code == 0, output
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def pool_run(mini_root: Path, tmp_path_factory) -> tuple[dict[str, str], dict[str, str]]:
    """The split through the local pool (--jobs 2): its stage files' and its submission's digests."""
    work = tmp_path_factory.mktemp("pool") / "work"
    _run(work, mini_root)
    return _stage_files(work), _submission(work, work.parent / "submission")


def test_ray_and_the_local_pool_write_the_same_bytes(local_ray, pool_run, mini_root: Path, tmp_path: Path) -> None:
    _run(tmp_path / "ray", mini_root, "--executor", "ray")
    pool, submission = pool_run
    assert len(pool) >= 12 and _stage_files(tmp_path / "ray") == pool
    assert _submission(tmp_path / "ray", tmp_path / "sub-ray") == submission
    assert not list((tmp_path / "ray").glob(".lptpipe-ray-check-*"))  # the storage marker is gone


@pytest.mark.slow
def test_the_network_on_ray_writes_the_pools_bytes(local_ray, mini_root: Path, tmp_path: Path) -> None:
    # The scores' last bits depend on the threads torch and the BLAS libraries start with: an actor gets the pool
    # worker's thread variables in its environment from its start.
    for executor in ("local", "ray"):
        code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--split", SPLIT, "--work",
                           tmp_path / executor, "--backend", "model", "--jobs", 2, "--quiet", "--executor", executor)
        assert code == 0, output
    pool = _stage_files(tmp_path / "local")
    assert len(pool) >= 12 and _stage_files(tmp_path / "ray") == pool


def _kill_a_running_scene(killed: list[int]) -> threading.Thread:
    """A thread that SIGKILLs the first Ray worker process it finds running a scene (its process title)."""
    def hunt() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            for entry in Path("/proc").iterdir():
                if not entry.name.isdigit():
                    continue
                try:
                    title = (entry / "cmdline").read_bytes()
                except OSError:
                    continue
                if title.startswith(b"ray::SceneActor.run"):
                    time.sleep(1.0)  # well inside the scene's stages
                    os.kill(int(entry.name), signal.SIGKILL)
                    killed.append(int(entry.name))
                    return
            time.sleep(0.05)

    thread = threading.Thread(target=hunt, daemon=True)
    thread.start()
    return thread


@pytest.mark.slow
def test_a_killed_worker_is_retried_and_the_bytes_are_the_same(local_ray, pool_run, mini_root: Path,
                                                               tmp_path: Path) -> None:
    killed: list[int] = []
    hunter = _kill_a_running_scene(killed)
    _run(tmp_path / "ray", mini_root, "--executor", "ray", "--retries", 1)
    hunter.join()
    assert killed  # a worker did die mid-scene
    assert _submission(tmp_path / "ray", tmp_path / "sub") == pool_run[1]
    assert _stage_files(tmp_path / "ray") == pool_run[0]


@pytest.mark.slow
def test_without_retries_the_scene_fails_and_a_resume_completes_it(local_ray, pool_run, mini_root: Path,
                                                                  tmp_path: Path) -> None:
    work = tmp_path / "ray"
    killed: list[int] = []
    hunter = _kill_a_running_scene(killed)
    code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--split", SPLIT, "--work", work,
                       "--backend", "oracle", "--jobs", 2, "--quiet", "--executor", "ray", "--retries", 0)
    hunter.join()
    assert killed and code == 1, output
    assert "the Ray worker running scene" in output and "died" in output and "1 scene(s) with failures" in output
    code, output = cli("resume", "--work", work, "--quiet")  # the local pool finishes what Ray left
    assert code == 0, output
    assert _submission(work, tmp_path / "sub") == pool_run[1]
    assert _stage_files(work) == pool_run[0]


def test_a_broken_scan_fails_its_scene_with_the_pools_message(local_ray, broken_copy, tmp_path: Path) -> None:
    from lptpipe.data.nuscenes import NuScenesReader

    data = broken_copy()
    scan = NuScenesReader(data, "v1.0-mini", use_cache=False).scene("scene-0916").keyframes[2].path
    points = scan.read_bytes()
    scan.unlink()  # a hard link to the shared fixture: a file of its own
    scan.write_bytes(points[:-13])  # not a whole number of points
    outputs = {}
    for executor in ("local", "ray"):
        work = tmp_path / executor
        code, output = cli("run", "--data", data, "--version", "v1.0-mini", "--split", SPLIT, "--work", work,
                           "--backend", "oracle", "--jobs", 2, "--quiet", "--executor", executor)
        assert code == 1, output
        lines = output.replace(str(work), "WORK").splitlines()
        if executor == "ray":  # where the scenes ran: the one line the local pool does not print
            assert any(line.startswith("on Ray: ") and "1 scene(s)" in line for line in lines), output
            lines = [line for line in lines if not line.startswith("on Ray: ")]
        outputs[executor] = "\n".join(lines)
    assert "scene-0916" in outputs["ray"] and str(scan) in outputs["ray"]
    assert "1 scene(s) with failures" in outputs["ray"]  # scene-0103 finished
    assert outputs["local"] == outputs["ray"]


def test_ray_without_the_extra_says_how_to_install_it(monkeypatch, mini_root: Path, tmp_path: Path) -> None:
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # as if Ray were not installed
    code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--split", SPLIT, "--work",
                       tmp_path / "work", "--backend", "oracle", "--quiet", "--executor", "ray")
    assert code == 2 and "--executor ray needs Ray, which is not installed: pip install -e '.[ray]'" in output


def test_a_node_that_does_not_see_the_dataset_stops_the_run_before_any_scene(local_ray, tmp_path: Path) -> None:
    from lptpipe.pipeline.graph import StageGraph
    from lptpipe.pipeline.ray_executor import run_on_ray
    from lptpipe_stages import STAGES

    graph = StageGraph(STAGES)
    work = tmp_path / "work"
    work.mkdir()
    results = []
    missing = tmp_path / "elsewhere" / "nuscenes"  # what a node without the shared file system would see
    with pytest.raises(ConfigError, match=rf"every Ray node sees: node \S+ \(pid \d+\) does not see {missing}"):
        run_on_ray(2, graph, work, graph.select(None, None), None, iter(()), results.append, threads=1,
                   shared_paths=[missing])
    assert results == [] and sorted(p.name for p in work.iterdir()) == []  # no scene started, the marker removed

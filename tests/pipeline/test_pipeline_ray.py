"""`lptpipe run --executor ray`: the same scenes on Ray actors give the same bytes as the local pool.

The module's Ray is a cluster of two nodes of one CPU each on this machine (ray.cluster_utils), so that scenes run
on two nodes; the tests of a Ray that lptpipe starts itself are in test_pipeline_ray_local.py."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest
from conftest import cli, stage_file_digests, submission_digests

from lptpipe.errors import ConfigError

ray = pytest.importorskip("ray")
cluster_utils = pytest.importorskip("ray.cluster_utils")

SPLIT = "mini_val"
NODE = {"num_cpus": 1, "object_store_memory": 80 * 1024 * 1024, "node_ip_address": "127.0.0.1"}


@pytest.fixture(scope="module")
def two_nodes():
    """Two Ray nodes of one CPU each, the test process connected as the driver."""
    assert not ray._private.ray_constants.ENABLE_RAY_CLUSTER  # tests/conftest.py: the loopback address only
    cluster = cluster_utils.Cluster(initialize_head=True, head_node_args={**NODE, "include_dashboard": False})
    cluster.add_node(**NODE)
    cluster.wait_for_nodes()
    # Not Cluster(connect=True): its driver would look for a raylet on the machine's address, not the loopback's.
    ray.init(address=cluster.address, _node_ip_address="127.0.0.1", log_to_driver=False, configure_logging=False)
    yield cluster
    ray.shutdown()
    cluster.shutdown()


def _run(work: Path, data: Path, *extra: object) -> None:
    code, output = cli("run", "--data", data, "--version", "v1.0-mini", "--split", SPLIT, "--work", work, "--backend",
                       "oracle", "--jobs", 2, "--quiet", *extra)
    assert code == 0, output


def _placements(work: Path) -> dict[str, set[tuple[str | None, str | None]]]:
    """scene -> the (executor, Ray node) its manifest records for its stages."""
    out = {}
    for manifest in sorted(work.glob("*/manifest.json")):
        stages = json.loads(manifest.read_text())["stages"].values()
        out[manifest.parent.name] = {(record["executor"], record["node"]) for record in stages}
    return out


def test_ray_and_the_local_pool_write_the_same_bytes(two_nodes, mini_val_pool_run, mini_root: Path,
                                                      tmp_path: Path) -> None:
    work = tmp_path / "ray"
    _run(work, mini_root, "--executor", "ray")
    pool, submission = mini_val_pool_run
    assert len(pool) >= 12 and stage_file_digests(work) == pool
    assert submission_digests(work, SPLIT, tmp_path / "sub-ray") == submission
    assert not list(work.glob(".lptpipe-ray-check-*"))  # the storage marker is gone
    assert len(list(work.glob(".lptpipe-index/index-*/index.json"))) == 1  # the workers' index, where all see it
    # One scene on each node, and each manifest says where its stages ran.
    placements = _placements(work)
    nodes = {node for scene in placements.values() for executor, node in scene}
    assert all(len(scene) == 1 and {e for e, _ in scene} == {"ray"} for scene in placements.values()), placements
    assert nodes == {n["NodeID"] for n in ray.nodes() if n["Alive"]}, placements
    config = json.loads((work / "run.json").read_text())["config"]
    assert config["executor"] == "ray" and config["ray_address"] is None

    # resume runs where the run ran unless told otherwise, and --verbose names the node of each scene.
    (work / "scene-0103" / "stitch.parquet").unlink()
    code, output = cli("resume", "--work", work, "--no-progress", "--verbose")
    assert code == 0, output
    line = next(line for line in output.splitlines() if line.startswith("scene-0103: "))
    assert "1 ran, 5 skipped" in line and " on " in line and "node " in line, output
    assert next(line for line in output.splitlines() if line.startswith("scene-0916: ")).startswith(
        "scene-0916: 6 skipped in 0.0 s on "), output
    assert stage_file_digests(work) == pool


def test_a_kitti_sequence_on_ray_writes_the_local_bytes(two_nodes, kitti_root: Path, kitti_oracle_work: Path,
                                                         tmp_path: Path) -> None:
    work = tmp_path / "kitti-ray"
    code, output = cli("run", "--data", kitti_root, "--split", "valid", "--work", work, "--backend", "oracle",
                       "--executor", "ray", "--threads", 1, "--quiet")
    assert code == 0, output
    assert stage_file_digests(work) == stage_file_digests(kitti_oracle_work)
    assert {e for scene in _placements(work).values() for e, _ in scene} == {"ray"}
    assert not (work / ".lptpipe-index").exists()  # a KITTI root has no table index to share


def test_workers_reserve_their_threads_and_no_more_start_than_the_cluster_holds() -> None:
    from lptpipe.pipeline.ray_executor import cluster_threads, worker_capacity

    assert cluster_threads(4, [16.0, 16.0]) == 8 and cluster_threads(3, [16.0, 16.0]) == 8
    assert cluster_threads(2, [16.0, 4.0]) == 8  # two workers on the larger node, not one of 10 threads
    assert cluster_threads(1, [8.0, 8.0]) == 8  # one worker's threads are on one node
    assert cluster_threads(64, [8.0]) == 1 and cluster_threads(2, []) == 1
    assert worker_capacity(2, 0.0, [{"CPU": 8.0}, {"CPU": 3.0}]) == 5
    assert worker_capacity(1, 1.0, [{"CPU": 16.0, "GPU": 2.0}, {"CPU": 16.0}]) == 2  # infer.device = cuda


def test_an_unknown_executor_is_refused_before_anything_is_recorded(mini_root: Path, tmp_path: Path) -> None:
    code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--split", SPLIT, "--work",
                       tmp_path / "work", "--backend", "oracle", "--executor", "dask")
    words = " ".join(output.replace("│", " ").split())  # the error box wraps its lines
    assert code == 2 and "Invalid value for '--executor'" in words and "'dask' is not one of 'local', 'ray'" in words
    assert not (tmp_path / "work").exists()


@pytest.mark.slow
def test_the_network_on_ray_writes_the_pools_bytes(two_nodes, mini_root: Path, tmp_path: Path) -> None:
    # The scores' last bits depend on the threads torch and the BLAS libraries start with: an actor gets the pool
    # worker's thread variables in its environment from its start.
    for executor in ("local", "ray"):
        code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--split", SPLIT, "--work",
                           tmp_path / executor, "--backend", "model", "--jobs", 2, "--quiet", "--executor", executor)
        assert code == 0, output
    pool = stage_file_digests(tmp_path / "local")
    assert len(pool) >= 12 and stage_file_digests(tmp_path / "ray") == pool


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
def test_a_killed_worker_is_retried_and_the_bytes_are_the_same(two_nodes, mini_val_pool_run, mini_root: Path,
                                                               tmp_path: Path) -> None:
    killed: list[int] = []
    hunter = _kill_a_running_scene(killed)
    _run(tmp_path / "ray", mini_root, "--executor", "ray", "--retries", 1)
    hunter.join()
    assert killed  # a worker did die mid-scene
    assert submission_digests(tmp_path / "ray", SPLIT, tmp_path / "sub") == mini_val_pool_run[1]
    assert stage_file_digests(tmp_path / "ray") == mini_val_pool_run[0]


@pytest.mark.slow
def test_without_retries_the_scene_fails_and_a_resume_completes_it(two_nodes, mini_val_pool_run, mini_root: Path,
                                                                  tmp_path: Path) -> None:
    work = tmp_path / "ray"
    killed: list[int] = []
    hunter = _kill_a_running_scene(killed)
    code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--split", SPLIT, "--work", work,
                       "--backend", "oracle", "--jobs", 2, "--quiet", "--executor", "ray", "--retries", 0)
    hunter.join()
    assert killed and code == 1, output
    assert "the Ray worker running scene" in output and "died" in output and "1 scene(s) with failures" in output
    code, output = cli("resume", "--work", work, "--quiet", "--executor", "local")  # the pool finishes Ray's run
    assert code == 0, output
    assert submission_digests(work, SPLIT, tmp_path / "sub") == mini_val_pool_run[1]
    assert stage_file_digests(work) == mini_val_pool_run[0]
    assert {e for scene in _placements(work).values() for e, _ in scene} == {"ray", "local"}


def test_a_broken_scan_fails_its_scene_with_the_pools_message(two_nodes, broken_copy, tmp_path: Path) -> None:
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


def test_a_node_that_does_not_see_the_dataset_stops_the_run_before_any_scene(two_nodes, tmp_path: Path) -> None:
    from lptpipe.pipeline.graph import StageGraph
    from lptpipe.pipeline.ray_executor import run_on_ray
    from lptpipe_stages import STAGES

    graph = StageGraph(STAGES)
    work = tmp_path / "work"
    work.mkdir()
    results = []
    missing = tmp_path / "elsewhere" / "nuscenes"  # what a node without the shared file system would see
    where = r"node \S+ \(node [0-9a-f]{12}, pid \d+\)"
    with pytest.raises(ConfigError, match=rf"every Ray node sees: {where} does not see {missing}"):
        run_on_ray(2, graph, work, graph.select(None, None), None, iter(()), results.append, threads=1,
                   shared_paths=[missing])
    assert results == [] and sorted(p.name for p in work.iterdir()) == []  # no scene started, the marker removed

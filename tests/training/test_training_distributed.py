"""Training on several processes (torch.distributed, gloo on this CPU: two processes stand in for two GPUs).

The runs start from the shipped model: a trained network, where float rounding stays rounding. From a random
initialisation batch norm over nearly constant channels makes the gradient ill-conditioned (norm ~300, clipped to
35), and two single-process runs that differ only in their thread count part by 7e-2 in a weight within 5 iterations:
no split of the batch can be compared there (docs/DECISIONS.md, "Training on several processes").
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import torch
from conftest import cli
from safetensors.torch import load_file

from lptpipe.errors import ConfigError
from lptpipe.training.config import load_training_config
from lptpipe.training.data import BatchPlan, BatchShare, SampleOrder, draw_seed
from lptpipe.training.distributed import World, failure_line, rank_device, record_failure, world_from_env
from lptpipe.training.resolve import TrainOptions, resolve

SHIPPED = Path(__file__).resolve().parents[2] / "lptpipe" / "assets" / "efficientlpt-lite.safetensors"
# Float rounding only: the largest weight difference the issue allows between two splits of one batch.
WEIGHT_TOLERANCE = 1e-5
ITERATIONS = 5  # the issue's; at the 6th a rounding-level difference flips a sampled RoI (docs/DECISIONS.md)
KILLED_AT = 3


def test_each_rank_reads_its_slice_of_every_batch_in_micro_batches() -> None:
    order = SampleOrder(7, seed=3)
    whole = list(BatchPlan(order, 4, 0, 3))
    for world_size, accumulate in ((1, 4), (2, 1), (2, 2), (4, 1)):
        parts = [list(BatchPlan(order, 4, 0, 3, BatchShare(rank, world_size, accumulate)))
                 for rank in range(world_size)]
        assert all(len(p) == 3 * accumulate for p in parts)
        for iteration, batch in enumerate(whole):
            # Rank by rank, micro-batch by micro-batch: the global batch, in its order.
            pieces = [m for p in parts for m in p[iteration * accumulate : (iteration + 1) * accumulate]]
            assert [draw for piece in pieces for draw in piece] == batch
    assert draw_seed(0, 5) == draw_seed(0, 5) != draw_seed(0, 6) != draw_seed(1, 5)


def test_a_batch_that_does_not_split_is_refused_with_the_numbers() -> None:
    protocol = load_training_config("efficientlpt-lite")  # batch 4, image-wise
    assert protocol.per_triplet and protocol.micro_batch(2) == 2 and protocol.micro_batch(4) == 1
    with pytest.raises(ConfigError, match=r"a batch of 4 triplets does not split into 3 process\(es\) x 1 "
                                          r"micro-batch\(es\) \(4 / 3 is not a whole number\)"):
        protocol.micro_batch(3)
    legacy = type(protocol).from_dict({**protocol.to_dict(), "per_triplet": False})
    assert legacy.micro_batch(1) == 4
    with pytest.raises(ConfigError, match=r"training.per_triplet = false.*cannot be split"):
        legacy.micro_batch(2)


def test_resolve_refuses_the_split_before_reading_anything(tmp_path: Path, mini_root: Path) -> None:
    options = TrainOptions(out=tmp_path / "run", data=mini_root, version="v1.0-mini", split="mini_train",
                           config="efficientlpt-lite", batch_size=4, accumulate=2)
    with pytest.raises(ConfigError, match=r"does not split into 3 process\(es\) x 2 micro-batch"):
        resolve(options, world=World(rank=0, world_size=3, local_world_size=3))
    assert not (tmp_path / "run").exists()


def test_torchruns_environment_is_read_and_checked() -> None:
    assert world_from_env({}) == World()
    env = {"RANK": "3", "WORLD_SIZE": "4", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2"}
    world = world_from_env(env)
    assert world == World(3, 4, 1, 2) and world.distributed and not world.leader
    assert rank_device("cuda", world) == "cuda:1" and rank_device("cpu", world) == "cpu"
    with pytest.raises(ConfigError, match="give --device cuda"):
        rank_device("cuda:0", world)
    with pytest.raises(ConfigError, match="RANK=4, WORLD_SIZE=4"):
        world_from_env({**env, "RANK": "4"})
    with pytest.raises(ConfigError, match="RANK is not"):
        world_from_env({"WORLD_SIZE": "2"})


def test_nproc_refuses_a_batch_that_does_not_split_before_starting_a_process(tmp_path: Path, mini_root: Path) -> None:
    code, output = cli("train", "--nproc", 2, "--out", tmp_path / "run", "--data", mini_root, "--version", "v1.0-mini",
                       "--split", "mini_train", "--config", "efficientlpt-lite", "--batch-size", 3, "--quiet")
    assert code == 2 and "a batch of 3 triplets does not split into 2 process(es) x 1 micro-batch(es)" in output
    assert not (tmp_path / "run").exists()


def test_a_ranks_own_error_is_what_the_launcher_reports(tmp_path: Path, monkeypatch) -> None:
    from torch.distributed.elastic.multiprocessing.errors import ProcessFailure

    error_file = tmp_path / "error.json"
    monkeypatch.setenv("TORCHELASTIC_ERROR_FILE", str(error_file))
    record_failure(ConfigError("/data/v1.0-mini/scene.json: unreadable"))
    reported = ProcessFailure(local_rank=1, pid=4321, exitcode=2, error_file=str(error_file))
    assert failure_line(1, reported) == "rank 1: /data/v1.0-mini/scene.json: unreadable"
    killed = ProcessFailure(local_rank=1, pid=4321, exitcode=-9, error_file=str(tmp_path / "none.json"))
    assert failure_line(1, killed).startswith("rank 1 (pid 4321) was killed by SIGKILL; the job stopped")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _lptpipe(*args: object, env: dict[str, str] | None = None, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "lptpipe", *map(str, args)], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, **kw)


def test_a_rank_that_cannot_reach_the_rendezvous_fails_with_a_message(tmp_path: Path, mini_root: Path) -> None:
    port = _free_port()  # nobody listens there: rank 0 never started
    env = {**os.environ, "RANK": "1", "WORLD_SIZE": "2", "LOCAL_RANK": "1", "LOCAL_WORLD_SIZE": "2",
           "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port), "GLOO_SOCKET_IFNAME": "lo"}
    start = time.monotonic()
    process = _lptpipe("train", "--out", tmp_path / "run", "--data", mini_root, "--version", "v1.0-mini", "--config",
                       "efficientlpt-lite", "--split", "mini_train", "--dist-timeout", "3", "--quiet", env=env)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 2, err
    assert f"rank 1 of 2 could not reach the other processes at 127.0.0.1:{port} within 3 s" in err, err
    assert time.monotonic() - start < 60
    assert not (tmp_path / "run").exists()  # rank 1 writes nothing


def test_a_run_folder_another_training_holds_stops_every_rank_at_once(tmp_path: Path, mini_root: Path) -> None:
    from lptpipe.training.run_dir import RunLock

    out = tmp_path / "run"
    with RunLock(out):  # another lptpipe train holds the folder: rank 0 cannot lock it, rank 1 must not wait for it
        start = time.monotonic()
        process = _lptpipe("train", "--nproc", 2, "--out", out, "--data", mini_root, "--version", "v1.0-mini",
                           "--split", "mini_train", "--config", "efficientlpt-lite", "--dist-timeout", 120, "--quiet",
                           env={**os.environ, "GLOO_SOCKET_IFNAME": "lo"})
        _, err = process.communicate(timeout=300)
        assert time.monotonic() - start < 60  # not the 120 s a rank would wait for one that gave up
    assert process.returncode == 2
    assert "rank 0: " in err.strip().splitlines()[-1] and "another lptpipe train is training this run" in err, err


# ------------------------------------------------------------------------------------------------
# Real runs (slow): efficientlpt-lite from the shipped model, global batch 2


def _train_args(out: Path, data: Path, iters: int, *extra: object) -> list[object]:
    return ["train", "--out", out, "--data", data, "--version", "v1.0-mini", "--split", "mini_train", "--config",
            "efficientlpt-lite", "--init-from", SHIPPED, "--iters", iters, "--batch-size", 2, "--checkpoint-every",
            1, "--device", "cpu", "--quiet", *extra]


def _run(*args: object, env: dict[str, str] | None = None) -> str:
    process = _lptpipe(*args, env=env)
    _, err = process.communicate(timeout=600)
    assert process.returncode == 0, err[-4000:]
    return err


def _largest_weight_difference(a: Path, b: Path) -> float:
    left, right = load_file(str(a)), load_file(str(b))
    assert left.keys() == right.keys()
    return max(float((left[k].double() - right[k].double()).abs().max()) for k in left)


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def cpu_env() -> dict[str, str]:
    return {**os.environ, "GLOO_SOCKET_IFNAME": "lo"}


@pytest.fixture(scope="module")
def two_process_run(tmp_path_factory, mini_root: Path, cpu_env) -> Path:
    out = tmp_path_factory.mktemp("distributed") / "two"
    err = _run(*_train_args(out, mini_root, ITERATIONS, "--nproc", 2), env=cpu_env)
    assert "training on 2 processes (gloo), 1 triplet(s) per process and micro-batch" in err
    return out


@pytest.mark.slow
def test_two_processes_train_the_model_one_process_trains(two_process_run: Path, mini_root: Path, tmp_path: Path,
                                                          cpu_env) -> None:
    one = tmp_path / "one"
    _run(*_train_args(one, mini_root, ITERATIONS, "--threads", 2), env=cpu_env)
    assert _largest_weight_difference(one / "model.safetensors", two_process_run / "model.safetensors") < (
        WEIGHT_TOLERANCE)
    shipped = load_file(str(SHIPPED))
    trained = load_file(str(one / "model.safetensors"))
    moved = max(float((trained[k].double() - shipped[k].double()).abs().max()) for k in shipped)
    assert moved > 100 * WEIGHT_TOLERANCE  # the runs did train: the weights moved far more than they differ
    logs = [[json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
            for run in (one, two_process_run)]
    assert [e["iteration"] for e in logs[1]] == list(range(ITERATIONS))  # rank 0 alone wrote the log
    for a, b in zip(*logs, strict=True):
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5)  # the logged loss is the whole batch's
        assert b["data_wait"] >= 0


def _rank_pid(marker: str, rank: int) -> int | None:
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            environ = (entry / "environ").read_bytes().split(b"\0")
        except OSError:
            continue
        if f"LPTPIPE_TEST_RUN={marker}".encode() in environ and f"RANK={rank}".encode() in environ:
            return int(entry.name)
    return None


@pytest.mark.slow
def test_a_killed_rank_stops_the_job_and_a_resume_on_one_process_finishes_it(
    two_process_run: Path, mini_root: Path, tmp_path: Path, cpu_env
) -> None:
    out = tmp_path / "killed"
    marker = uuid.uuid4().hex
    job = _lptpipe(*_train_args(out, mini_root, ITERATIONS, "--nproc", 2),
                   env={**cpu_env, "LPTPIPE_TEST_RUN": marker})
    latest = out / "checkpoints" / "latest.json"
    deadline = time.monotonic() + 300
    while not (latest.is_file() and json.loads(latest.read_text())["iteration"] == KILLED_AT):
        assert job.poll() is None and time.monotonic() < deadline, job.communicate()[1][-3000:]
        time.sleep(0.1)
    folder = out / "checkpoints" / f"iter_{KILLED_AT:07d}"
    digests = {f.name: _sha256(f) for f in folder.iterdir()}
    victim = _rank_pid(marker, 1)
    assert victim is not None
    os.kill(victim, signal.SIGKILL)  # in the middle of iteration 3: rank 0 writes checkpoint 3, rank 1 computes
    killed = time.monotonic()
    _, err = job.communicate(timeout=120)
    assert job.returncode != 0
    assert time.monotonic() - killed < 60
    last = err.strip().splitlines()[-1]
    assert f"rank 1 (pid {victim}) was killed by SIGKILL" in last and "--resume continues" in last, last
    assert json.loads(latest.read_text())["iteration"] == KILLED_AT  # the last complete checkpoint, as it was
    assert {f.name: _sha256(f) for f in folder.iterdir()} == digests
    assert not (out / "model.safetensors").exists()

    _run("train", "--out", out, "--resume", "--threads", 2, "--quiet", env=cpu_env)  # one process now
    assert _largest_weight_difference(out / "model.safetensors", two_process_run / "model.safetensors") < (
        WEIGHT_TOLERANCE)
    entries = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [e["iteration"] for e in entries] == list(range(ITERATIONS))


@pytest.mark.slow
def test_accumulated_micro_batches_train_as_the_batch_with_frozen_batch_norm(mini_root: Path, tmp_path: Path,
                                                                            cpu_env) -> None:
    # Batch norm in train mode sees one micro-batch at a time, so only with its statistics frozen do K micro-batches
    # of one process equal one batch; across processes its statistics are synchronised instead (above).
    # Two iterations: the micro-batches' rounding differs more from the batch's than the ranks' does, and at the third
    # iteration it flips one sampled RoI, after which the runs part (docs/DECISIONS.md).
    frozen = ("--set", "training.freeze_batchnorm=true", "--threads", 2)
    _run(*_train_args(tmp_path / "batch", mini_root, 2, *frozen), env=cpu_env)
    _run(*_train_args(tmp_path / "accumulated", mini_root, 2, "--accumulate", 2, *frozen), env=cpu_env)
    assert _largest_weight_difference(tmp_path / "batch" / "model.safetensors",
                                      tmp_path / "accumulated" / "model.safetensors") < WEIGHT_TOLERANCE
    run = json.loads((tmp_path / "accumulated" / "run.json").read_text())
    assert run["training"]["accumulate"] == 2 and run["training"]["freeze_batchnorm"] is True
    weights = load_file(str(tmp_path / "batch" / "model.safetensors"))
    shipped = load_file(str(SHIPPED))
    running = [k for k in shipped if k.endswith("running_mean")]
    assert all(torch.equal(weights[k], shipped[k]) for k in running)  # frozen: the statistics are kept

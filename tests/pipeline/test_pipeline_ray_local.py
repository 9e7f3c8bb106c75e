"""`lptpipe run --executor ray` without an address: lptpipe starts a Ray of its own on this machine, sized by --jobs,
and stops it at the end, Ctrl-C included; what an interrupted run leaves is resumed to the local pool's bytes.

No Ray is connected in this module's process: each command starts and stops its own."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import cli, stage_file_digests, submission_digests

ray = pytest.importorskip("ray")

SPLIT = "mini_val"


def _actor_titles() -> dict[int, bytes]:
    """pid -> process title of lptpipe's Ray workers (busy or idle)."""
    found = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                title = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if title.startswith(b"ray::SceneActor"):
                found[int(entry.name)] = title
    return found


def _running_scene() -> bool:
    return any(title.startswith(b"ray::SceneActor.run") for title in _actor_titles().values())


def _wait_for_no_actors(seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while _actor_titles() and time.monotonic() < deadline:
        time.sleep(0.2)


@pytest.mark.slow
def test_ctrl_c_stops_ray_and_a_resume_on_a_ray_started_here_gives_the_pools_bytes(mini_root: Path, mini_val_pool_run,
                                                                                   tmp_path: Path) -> None:
    work = tmp_path / "work"
    # The workers of another module's cluster may still be shutting down: taken for this run's, they would send
    # the interrupt before this driver has started its Ray.
    _wait_for_no_actors(60)
    assert _actor_titles() == {}, "Ray workers of another run are still alive"
    driver = subprocess.Popen(
        [sys.executable, "-m", "lptpipe", "run", "--data", str(mini_root), "--version", "v1.0-mini", "--split", SPLIT,
         "--work", str(work), "--backend", "oracle", "--jobs", "2", "--executor", "ray", "--no-progress"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        # As in a terminal: a suite started in the background by a shell ignores SIGINT, and so would the driver.
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        while not _running_scene():
            assert driver.poll() is None and time.monotonic() < deadline, "no scene started on Ray"
            time.sleep(0.05)
        time.sleep(1.0)  # inside the scenes' stages
        driver.send_signal(signal.SIGINT)
        output, _ = driver.communicate(timeout=60)
    finally:
        driver.kill()
    assert driver.returncode == 130, output
    assert "interrupted" in output, output
    # The Ray it started is gone with its workers, and so is the storage marker; run.json says where it ran.
    _wait_for_no_actors(30)
    assert _actor_titles() == {}
    assert not list(work.glob(".lptpipe-ray-check-*"))
    assert len(list(work.glob("scene-*/stitch.parquet"))) < 2  # the interrupt came before the end

    # The recorded executor: resume starts a Ray here again (2 CPUs for --jobs 2), in this process.
    code, output = cli("resume", "--work", work, "--quiet")
    assert code == 0, output
    assert "on Ray: " in output and not ray.is_initialized()  # stopped at the end
    assert stage_file_digests(work) == mini_val_pool_run[0]
    assert submission_digests(work, SPLIT, tmp_path / "sub") == mini_val_pool_run[1]

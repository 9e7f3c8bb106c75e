"""`lptpipe run` / `demo` check a --checkpoint whole before any stage runs (lptpipe.model.checkpoint.check_checkpoint
through lptpipe.inference.model_backend.check_checkpoint_option): a file whose tensors do not fit the network its
config describes, or hold NaN or inf, a folder, a device file or a FIFO, and a --checkpoint the oracle backend
would ignore are each refused in one line (exit 2), and the work dir's earlier outputs stay byte-identical."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
from conftest import cli
from safetensors import safe_open
from safetensors.torch import save_file

from lptpipe.inference.model_backend import DEFAULT_CHECKPOINT

SCENE = "scene-0103"
WEIGHT = "roi_heads.box_heads.0.fc1.weight"


def file_bytes(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def earlier_run(mini_root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, bytes]]:
    """A work dir holding an earlier run's outputs (accumulate of one scene, its manifests and run.json), and their
    bytes."""
    work = tmp_path_factory.mktemp("earlier") / "work"
    code, out = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--scene", SCENE, "--work", work,
                    "--backend", "oracle", "--only", "accumulate", "--quiet")
    assert code == 0, out
    return work, file_bytes(work)


@pytest.fixture(scope="module")
def shipped() -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(str(DEFAULT_CHECKPOINT), framework="pt") as f:
        return {name: f.get_tensor(name) for name in f.keys()}, f.metadata()


def edited(shipped, path: Path, changes: dict[str, torch.Tensor | None]) -> Path:
    """The shipped checkpoint with some tensors replaced (or, given None, left out), saved to path."""
    content, metadata = dict(shipped[0]), shipped[1]
    for name, tensor in changes.items():
        if tensor is None:
            del content[name]
        else:
            content[name] = tensor
    save_file(content, str(path), metadata=metadata)
    return path


def run_with(data: Path, work: Path, *extra: object) -> tuple[int, str]:
    return cli("run", "--data", data, "--version", "v1.0-mini", "--scene", SCENE, "--work", work, "--quiet", *extra)


def assert_refused(result: tuple[int, str], message: str, earlier_run) -> None:
    """Exit 2, the one line `error: ...` holding `message`, and the earlier outputs as they were."""
    code, out = result
    assert code == 2, out
    assert out.strip().count("\n") == 0 and out.startswith("error: ") and "Traceback" not in out, out
    assert message in out, out
    work, before = earlier_run
    assert file_bytes(work) == before


def test_a_checkpoint_with_a_nan_or_inf_weight_is_refused_naming_the_tensor(mini_root, earlier_run, shipped,
                                                                           tmp_path) -> None:
    nan = shipped[0][WEIGHT].clone()
    nan.view(-1)[[4, 40, 400]] = float("nan")
    path = edited(shipped, tmp_path / "nan.safetensors", {WEIGHT: nan})
    result = run_with(mini_root, earlier_run[0], "--backend", "model", "--checkpoint", path)
    assert_refused(result, f"error: {path}: tensor '{WEIGHT}' holds NaN (3 values)", earlier_run)
    inf = shipped[0][WEIGHT].clone()
    inf.view(-1)[7] = float("-inf")
    path = edited(shipped, tmp_path / "inf.safetensors", {WEIGHT: inf})
    result = run_with(mini_root, earlier_run[0], "--backend", "model", "--checkpoint", path)
    assert_refused(result, f"error: {path}: tensor '{WEIGHT}' holds inf (1 value)", earlier_run)


def test_tensors_that_do_not_fit_the_configuration_are_refused(mini_root, earlier_run, shipped, tmp_path) -> None:
    rows, columns = shipped[0][WEIGHT].shape
    cases = [
        ("shape", {WEIGHT: torch.zeros(rows, columns + 1)},
         f"tensor '{WEIGHT}' has shape ({rows}, {columns + 1}), the configuration 'efficientlpt-lite' gives "
         f"({rows}, {columns})"),
        ("dtype", {WEIGHT: shipped[0][WEIGHT].to(torch.float64)},
         f"tensor '{WEIGHT}' is float64, the configuration 'efficientlpt-lite' gives float32"),
        ("missing", {WEIGHT: None}, f"missing 1 tensor that the configuration 'efficientlpt-lite' has: {WEIGHT}"),
        ("unexpected", {"roi_heads.surprise": torch.zeros(2)},
         "1 unexpected tensor, which the configuration 'efficientlpt-lite' does not have: roi_heads.surprise"),
    ]
    for case, tensors, message in cases:
        path = edited(shipped, tmp_path / f"{case}.safetensors", tensors)
        result = run_with(mini_root, earlier_run[0], "--backend", "model", "--checkpoint", path)
        assert_refused(result, f"error: {path}: {message}", earlier_run)


@pytest.fixture
def fifo(tmp_path: Path) -> Iterator[Path]:
    """A named pipe; a helper thread opens its write end whenever a reader waits on it, so a command that
    (wrongly) reads the pipe gets an empty file at once instead of hanging the suite."""
    path = tmp_path / "pipe.safetensors"
    os.mkfifo(path)
    done = threading.Event()

    def unblock_readers() -> None:
        while not done.wait(0.05):
            try:
                os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
            except OSError:  # no reader waiting
                pass

    thread = threading.Thread(target=unblock_readers, daemon=True)
    thread.start()
    yield path
    done.set()
    thread.join()


def test_a_folder_a_device_file_or_a_fifo_is_named_for_what_it_is(mini_root, earlier_run, fifo, tmp_path) -> None:
    for path, kind in ((tmp_path, "a folder"), (Path("/dev/null"), "a device file"), (fifo, "a named pipe (FIFO)")):
        result = run_with(mini_root, earlier_run[0], "--backend", "model", "--checkpoint", path)
        assert_refused(result, f"error: {path}: is {kind}, not a model checkpoint file", earlier_run)
        assert "not found" not in result[1]


def test_a_checkpoint_the_oracle_would_ignore_is_an_error(mini_root, earlier_run, tmp_path) -> None:
    message = (f"error: --checkpoint {DEFAULT_CHECKPOINT}: infer.backend is 'oracle', which reads no checkpoint; drop "
               "--checkpoint, or run with --backend model")
    assert_refused(run_with(mini_root, earlier_run[0], "--backend", "oracle", "--checkpoint", DEFAULT_CHECKPOINT),
                   message, earlier_run)
    # The oracle chosen by --set, not --backend: the same refusal.
    assert_refused(run_with(mini_root, earlier_run[0], "--set", "infer.backend=oracle", "--checkpoint",
                            DEFAULT_CHECKPOINT), message, earlier_run)
    demo = tmp_path / "demo"
    code, out = cli("demo", "--dir", demo, "--backend", "oracle", "--checkpoint", DEFAULT_CHECKPOINT)
    assert code == 2 and out.strip() == message and not demo.exists(), out

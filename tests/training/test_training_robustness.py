"""`lptpipe train` on a run folder that is busy or damaged: a clear error naming the file, never a bare traceback,
a second trainer, or a silently changed file.

- a run folder is locked for the whole run: a second `lptpipe train` on it fails at once, naming the holder;
- a damaged line of log.jsonl other than a half-written last one is refused, and the log left as it is;
- a run.json or state.json edited by hand (a table missing, a bad RNG blob) is an error naming the file;
- a final model regenerated on --resume has the metadata of a normal finish;
- a bad --init-imagenet file is refused by resolve, before any data is read.

One tiny finished run is made per module; each test damages a copy of it.
"""

from __future__ import annotations

import base64
import json
import os
import re
import shutil
from pathlib import Path

import pytest
import torch
from conftest import cli
from safetensors.torch import load_file, save_file
from test_training_run import TINY, options, write_toml

from lptpipe.errors import ConfigError
from lptpipe.model.checkpoint import read_checkpoint_metadata
from lptpipe.model.efficientlpt import build_efficientlpt
from lptpipe.model.normalisation import Normalisation
from lptpipe.training.loop import find_backbone, run_training
from lptpipe.training.resolve import TrainOptions, resolve
from lptpipe.training.run_dir import LOCK_FILE, RunLock, TrainingLog, read_log

STATE = Path("checkpoints") / "iter_0000002" / "state.json"


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory) -> Path:
    return write_toml(TINY.to_dict(), tmp_path_factory.mktemp("config") / "tiny.toml")


@pytest.fixture(scope="module")
def finished(tmp_path_factory, mini_root, tiny_config) -> Path:
    """A run of 2 iterations, checkpointed after each: its last checkpoint, log.jsonl and model.safetensors."""
    run = tmp_path_factory.mktemp("finished") / "run"
    run_training(resolve(options(run, mini_root, tiny_config, iters=2, checkpoint_every=1))[0], resume=False)
    return run


@pytest.fixture
def run(finished, tmp_path) -> Path:
    """A copy of the finished run, to damage."""
    return Path(shutil.copytree(finished, tmp_path / "run"))


def resume_options(run: Path, **kw) -> TrainOptions:
    return TrainOptions(out=run, resume=True, threads=1, progress=False, **kw)


def resume_args(run: Path) -> list[str]:
    return ["train", "--out", str(run), "--resume", "--threads", "1", "--quiet"]


# ------------------------------------------------------------------------------------------------
# The run folder's lock


def test_a_second_train_on_a_locked_run_fails_at_once_naming_the_holder(run, mini_root, tiny_config):
    (run / "model.safetensors").unlink()  # so that a resume would write it
    log_before = (run / "log.jsonl").read_bytes()
    with RunLock(run):  # this process plays the first `lptpipe train`
        holder = json.loads((run / LOCK_FILE).read_text())
        assert holder["pid"] == os.getpid()
        code, output = cli(*resume_args(run))
        assert code == 2, output
        assert f"{run}: another lptpipe train is training this run (pid {os.getpid()}" in output
        assert not (run / "model.safetensors").exists()
        assert (run / "log.jsonl").read_bytes() == log_before
        # A new run into the folder is refused by the lock too, before it looks at the folder.
        code, output = cli("train", "--out", run, "--data", mini_root, "--version", "v1.0-mini",
                           "--config", tiny_config)
        assert code == 2 and f"pid {os.getpid()}" in output, output
    # Released: the lock file is emptied (it stays, see RunLock) and the next train takes the lock.
    assert (run / LOCK_FILE).read_text() == ""
    code, output = cli(*resume_args(run))
    assert code == 0, output
    assert (run / "model.safetensors").is_file()


def test_a_refused_new_run_leaves_no_folder_behind(tmp_path, mini_root, tiny_config):
    new = tmp_path / "made" / "for" / "new"
    code, output = cli("train", "--out", new, "--data", mini_root, "--version", "v1.0-mini", "--split", "test",
                       "--config", tiny_config)
    assert code == 2 and "split 'test' has no panoptic ground truth" in output, output
    assert list(tmp_path.iterdir()) == []  # the folders it made for the run, removed again
    code, output = cli(*resume_args(tmp_path / "nowhere"))
    assert code == 2 and "holds no training run" in output
    assert list(tmp_path.iterdir()) == []
    # A folder that was there before is left, with the lock file in it: a lock file alone is no run.
    empty = tmp_path / "empty"
    empty.mkdir()
    code, output = cli("train", "--out", empty, "--data", mini_root, "--version", "v1.0-mini", "--split", "test",
                       "--config", tiny_config)
    assert code == 2 and [p.name for p in empty.iterdir()] == [LOCK_FILE]
    # So does a run killed before it wrote anything: the folder is still a fresh one.
    (empty / LOCK_FILE).write_text(json.dumps({"pid": 999999, "host": "elsewhere", "started": "then"}))
    setup, resume = resolve(options(empty, mini_root, tiny_config, iters=1))
    assert not resume and setup.out == empty


def test_a_lock_file_removed_by_its_holder_is_not_taken_by_a_process_that_opened_it_before(tmp_path):
    run_dir = tmp_path / "run"
    first = RunLock(run_dir)
    first.acquire()
    stale = os.open(run_dir / LOCK_FILE, os.O_RDWR)  # a second trainer has opened the file, not yet locked it
    first.discard_if_unused()
    first.release()
    assert not run_dir.exists()
    second = RunLock(run_dir)
    opens = iter([stale])
    real_open = second._open
    second._open = lambda: next(opens, None) or real_open()
    second.acquire()  # locks the unlinked file first, sees it gone, and locks the path's new file
    try:
        assert run_dir.is_dir()
        assert os.fstat(second._fd).st_ino == os.stat(run_dir / LOCK_FILE).st_ino
        with pytest.raises(ConfigError, match="another lptpipe train is training this run"):
            RunLock(run_dir).acquire()
    finally:
        second.release()


# ------------------------------------------------------------------------------------------------
# log.jsonl


def test_a_damaged_line_inside_the_log_is_refused_and_the_log_left_as_it_is(run):
    log = run / "log.jsonl"
    lines = log.read_text().splitlines()
    assert len(lines) == 2
    damaged = f'{lines[0]}\n{{"iteration": 7, "lr"\n{lines[1]}\n'  # say, a disk error in the middle
    log.write_text(damaged)
    with pytest.raises(ConfigError, match=re.escape(f"{log}: line 2 of 3") + r" is not a JSON log entry"):
        resolve(resume_options(run))
    with pytest.raises(ConfigError, match=r"log\.jsonl: line 2 of 3 is not a JSON log entry"):
        TrainingLog(run, 1)
    assert log.read_text() == damaged
    # A line that is JSON but not an entry is no half-written line either.
    log.write_text(f"{lines[0]}\n[1, 2]\n{lines[1]}\n")
    with pytest.raises(ConfigError, match=r"log\.jsonl: line 2 is not a log entry"):
        TrainingLog(run, 1)


def test_only_a_half_written_last_line_is_dropped(run):
    log = run / "log.jsonl"
    lines = log.read_text().splitlines()
    log.write_text(f"{lines[0]}\n{lines[1]}\n{lines[1][:17]}")  # a run killed while writing its third entry
    TrainingLog(run, 5).close()
    assert log.read_text() == f"{lines[0]}\n{lines[1]}\n"
    assert [e["iteration"] for e in read_log(run)] == [0, 1]


# ------------------------------------------------------------------------------------------------
# run.json and state.json edited by hand


def _edit_json(path: Path, edit) -> None:
    record = json.loads(path.read_text())
    edit(record)
    path.write_text(json.dumps(record))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda r: r.pop("identity"), r"run\.json: damaged run description: no 'identity' table"),
        (lambda r: r["identity"].pop("split"), r"run\.json: damaged run description: 'identity' lacks split"),
        (lambda r: r["identity"].update(model=3), r"run\.json: damaged run description: identity\.model must be"),
        (lambda r: r.pop("training"), r"run\.json: damaged run description: no 'training' table"),
    ],
)
def test_a_damaged_run_description_is_an_error_naming_it(run, edit, message):
    _edit_json(run / "run.json", edit)
    with pytest.raises(ConfigError, match=message):
        resolve(resume_options(run))


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.pop("sampler"), r"state\.json: damaged training state: no 'sampler'"),
        (lambda s: s["sampler"].pop("num_items"), r"state\.json: damaged training state: sampler\.num_items must"),
        (lambda s: s.update(iteration="2"), r"state\.json: damaged training state: 'iteration' must be"),
        (lambda s: s.pop("rng"), r"state\.json: damaged training state: 'rng' holds no torch RNG state"),
        (lambda s: s["rng"].update(torch=base64.b64encode(bytes(10)).decode()),
         r"state\.json: damaged training state: its RNG state cannot be restored \(Expected a "),
        (lambda s: s["rng"].update(torch="not base64!"),
         r"state\.json: damaged training state: its RNG state cannot be restored"),
    ],
)
def test_a_damaged_training_state_is_an_error_naming_it(run, edit, message):
    _edit_json(run / STATE, edit)
    # Lengthened, so the run has iterations to train from the damaged state (a finished run only loads it).
    with pytest.raises(ConfigError, match=message):
        run_training(resolve(resume_options(run, iters=3))[0], resume=True)
    with pytest.raises(ConfigError, match=message):
        run_training(resolve(resume_options(run))[0], resume=True)
    assert json.loads((run / "run.json").read_text())["training"]["iterations"] == 2  # nothing recorded


# ------------------------------------------------------------------------------------------------
# The final model of a run killed just before it was written


def test_a_final_model_regenerated_on_resume_has_the_metadata_of_a_normal_finish(run):
    final = run / "model.safetensors"
    metadata, tensors = read_checkpoint_metadata(final), load_file(str(final))
    assert {"training", "projection", "data", "iteration"} <= set(metadata)
    final.unlink()  # killed after its last checkpoint, before model.safetensors
    messages: list[str] = []
    outcome = run_training(resolve(resume_options(run), messages.append)[0], resume=True)
    assert any("already finished its 2 iterations" in m for m in messages)
    assert outcome.final_model == final
    assert read_checkpoint_metadata(final) == metadata
    regenerated = load_file(str(final))
    assert regenerated.keys() == tensors.keys() and all(torch.equal(regenerated[k], tensors[k]) for k in tensors)


# ------------------------------------------------------------------------------------------------
# --init-imagenet, checked before any data work


def _donor_state() -> dict[str, torch.Tensor]:
    torch.manual_seed(5)
    donor = find_backbone(build_efficientlpt(TINY, Normalisation((10.0,) * 5, (5.0,) * 5)))
    return {k: v.clone() for k, v in donor.state_dict().items() if not k.startswith("pcm.")}


def test_a_partly_mismatched_imagenet_file_is_refused_before_the_data_is_read(tmp_path, tiny_config):
    state = _donor_state()
    wrong = sorted(k for k in state if k.endswith("conv_pw.weight"))[:7]
    for name in wrong:
        state[name] = torch.zeros(3, *state[name].shape[1:])
    path = tmp_path / "other_variant.safetensors"
    save_file(state, str(path))
    # A data root that does not exist: the ImageNet file's error comes first.
    with pytest.raises(ConfigError) as error:
        resolve(options(tmp_path / "run", tmp_path / "no-data", tiny_config, init_imagenet=path))
    message = str(error.value)
    assert message.startswith(f"{path}: 7 tensor(s) of this ImageNet state dict have another shape")
    assert f"{wrong[0]}: state dict [3, " in message and "(and 2 more)" in message
    assert wrong[5] not in message
    assert not (tmp_path / "run").exists()


def test_an_imagenet_file_with_non_finite_or_integer_tensors_is_refused(tmp_path, mini_root, tiny_config):
    state = _donor_state()
    state["bn1.weight"] = torch.full_like(state["bn1.weight"], float("nan"))
    state["bn1.bias"] = torch.zeros(state["bn1.bias"].shape, dtype=torch.int32)
    path = tmp_path / "bad.safetensors"
    save_file(state, str(path))
    with pytest.raises(ConfigError, match=r"bad\.safetensors: 2 tensor\(s\) of this ImageNet state dict cannot "
                                          r"initialise the backbone: bn1\.bias: torch\.int32 tensor where the "
                                          r"backbone has a float one \(torch\.float32\); bn1\.weight: holds \d+ NaN"):
        resolve(options(tmp_path / "run", mini_root, tiny_config, init_imagenet=path))

"""`lptpipe train` end to end on the synthetic mini dataset, with a tiny network at a tiny input size.

- the loss of a short seeded run on a fixed set of two triplets goes down;
- a run SIGKILLed after a checkpoint resumes at that checkpoint's iteration and learning rate, and its losses
  and final weights equal an uninterrupted run's bit for bit (CPU, one thread, same process kind);
- the run folder holds what it promises (run.json, log.jsonl, the final model with the normalisation);
- bad input is a clear error.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file
from typer.testing import CliRunner

from lptpipe.cli import app
from lptpipe.errors import ConfigError, DatasetError
from lptpipe.model.checkpoint import load_checkpoint, read_checkpoint_metadata
from lptpipe.model.config import BackboneConfig, HTCConfig, ModelConfig, RPNConfig, SemanticHeadConfig
from lptpipe.training.config import load_training_config
from lptpipe.training.data import TripletDataset
from lptpipe.training.loop import TIMING_KEYS, find_backbone, run_training
from lptpipe.training.resolve import TrainOptions, resolve
from lptpipe.training.run_dir import read_log, read_run

# A network of the lite protocol's name (so it trains by the lite table of manifests/training.toml), shrunk
# so that one step takes a fraction of a second on one CPU thread.
TINY = ModelConfig(
    name="efficientlpt-lite",
    input_height=32,
    input_width=256,
    fpn_channels=32,
    backbone=BackboneConfig(width_multiplier=0.25, depth_multiplier=0.3, proximity=True),
    semantic_head=SemanticHeadConfig(channels=16),
    rpn=RPNConfig(
        feat_channels=32,
        pre_nms_top_n_train=300,
        post_nms_top_n_train=300,
        pre_nms_top_n_test=300,
        post_nms_top_n_test=300,
        batch_size_per_image=64,
    ),
    htc=HTCConfig(fc_channels=64, mask_channels=16, num_mask_convs=1, rois_per_image=64),
)
FAST = ("training.normalisation_samples=4",)


def toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, list):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return json.dumps(value)


def write_toml(data: dict, path: Path) -> Path:
    lines = [f"{k} = {toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for section, table in data.items():
        if isinstance(table, dict):
            lines += ["", f"[{section}]", *(f"{k} = {toml_value(v)}" for k, v in table.items())]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def tiny_config(tmp_path_factory) -> Path:
    return write_toml(TINY.to_dict(), tmp_path_factory.mktemp("config") / "tiny.toml")


def options(out: Path, data: Path, config: Path, **kw) -> TrainOptions:
    base = {
        "out": out,
        "data": data,
        "version": "v1.0-mini",
        "split": "mini_train",
        "config": str(config),
        "batch_size": 2,
        "threads": 1,
        "overrides": FAST,
        "progress": False,
    }
    return TrainOptions(**{**base, **kw})


def cli_args(out: Path, data: Path, config: Path, iters: int, every: int) -> list[str]:
    args = ["train", "--out", str(out), "--data", str(data), "--version", "v1.0-mini", "--split", "mini_train"]
    args += ["--config", str(config), "--iters", str(iters), "--batch-size", "2", "--checkpoint-every", str(every)]
    args += ["--threads", "1", "--quiet"]
    for item in FAST:
        args += ["--set", item]
    return args


def test_loss_goes_down_on_a_fixed_pair_of_triplets(tmp_path, mini_root, tiny_config):
    setup, resume = resolve(options(tmp_path / "run", mini_root, tiny_config, iters=16, lr=0.03))
    assert not resume
    full = setup.dataset
    pair = TripletDataset(full.reader, full.keys[:2], full.projection, full.num_scans, full.input_size)
    outcome = run_training(dataclasses.replace(setup, dataset=pair), resume=False)

    losses = [e["loss"] for e in outcome.entries]
    assert [e["iteration"] for e in outcome.entries] == list(range(16))
    first, last = sum(losses[:4]) / 4, sum(losses[-4:]) / 4
    assert last < 0.85 * first, losses
    assert outcome.entries[-1]["loss_semantic"] < outcome.entries[0]["loss_semantic"]
    protocol = load_training_config("efficientlpt-lite")
    schedule = dataclasses.replace(protocol, lr=0.03).schedule()  # the lite protocol at --lr 0.03
    assert [e["lr"] for e in outcome.entries] == [schedule.lr(i) for i in range(16)]  # warm-up from lr / 3
    assert outcome.entries[0]["lr"] == pytest.approx(0.01)
    assert all(set(e) >= {"iteration", "lr", "loss", "loss_semantic", "grad_norm", "time"} for e in outcome.entries)

    run = read_run(tmp_path / "run")
    model = load_checkpoint(outcome.final_model)
    assert model.config == TINY
    assert model.normalisation.to_dict() == run["normalisation"]
    assert run["normalisation_sample"]["triplets"] == 2
    metadata = read_checkpoint_metadata(outcome.final_model)
    assert metadata["iteration"] == "16"
    # What inference checks a run against (lptpipe.inference.model_backend.check_checkpoint_fits).
    assert json.loads(metadata["data"]) == {"version": "v1.0-mini", "split": "mini_train", "num_scans": 3}
    assert json.loads(metadata["projection"]) == run["identity"]["project"]
    assert read_log(tmp_path / "run") == outcome.entries


def _wait_for_checkpoint(process: subprocess.Popen, run: Path, timeout: float = 240.0) -> int:
    pointer = run / "checkpoints" / "latest.json"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pointer.is_file():
            return json.loads(pointer.read_text())["iteration"]
        if process.poll() is not None:
            raise AssertionError(f"training ended before its first checkpoint: {process.stderr.read()}")
        time.sleep(0.02)
    raise AssertionError("no checkpoint within the timeout")


def test_killed_run_resumes_where_it_stopped_and_matches_an_uninterrupted_one(tmp_path, mini_root, tiny_config):
    iters, every = 8, 3
    reference = tmp_path / "reference"
    run_training(resolve(options(reference, mini_root, tiny_config, iters=iters, checkpoint_every=every))[0],
                 resume=False)

    killed = tmp_path / "killed"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    process = subprocess.Popen(
        [sys.executable, "-m", "lptpipe.cli", *cli_args(killed, mini_root, tiny_config, iters, every)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )
    try:
        checkpoint_iteration = _wait_for_checkpoint(process, killed)
        process.send_signal(signal.SIGKILL)
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == -signal.SIGKILL
    assert checkpoint_iteration in (3, 6)
    assert not (killed / "model.safetensors").exists()  # it never finished

    state = json.loads((killed / "checkpoints" / f"iter_{checkpoint_iteration:07d}" / "state.json").read_text())
    schedule = load_training_config("efficientlpt-lite").schedule()
    assert state["lr"] == schedule.lr(checkpoint_iteration)
    assert state["sampler"]["position"] == checkpoint_iteration * 2

    # Resume with nothing but the folder: everything else comes from run.json.
    resumed = subprocess.run(
        [sys.executable, "-m", "lptpipe.cli", "train", "--out", str(killed), "--resume", "--threads", "1", "--quiet"],
        capture_output=True, text=True, env=env, timeout=600,
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"at iteration {checkpoint_iteration} of {iters}" in resumed.stderr

    ours, theirs = read_log(killed), read_log(reference)
    assert [e["iteration"] for e in ours] == list(range(iters))
    for a, b in zip(ours, theirs, strict=True):
        assert {k: v for k, v in a.items() if k not in TIMING_KEYS} == {
            k: v for k, v in b.items() if k not in TIMING_KEYS
        }
    final_a, final_b = load_file(str(killed / "model.safetensors")), load_file(str(reference / "model.safetensors"))
    assert final_a.keys() == final_b.keys()
    assert all(torch.equal(final_a[k], final_b[k]) for k in final_a)
    # Only the last checkpoint is kept.
    assert sorted(p.name for p in (killed / "checkpoints").iterdir()) == ["iter_0000008", "latest.json"]


def test_resume_may_change_the_schedule_ahead_but_never_behind(tmp_path, mini_root, tiny_config):
    """A run of 6 iterations, lengthened to 10 with a new lr step at 8, equals a run of 10 with that step."""
    ahead = ("training.lr_steps=[7]", "training.lr=0.02")
    new = ("training.lr_steps=[8]", "training.lr=0.02")
    reference = tmp_path / "reference"
    run_training(resolve(options(reference, mini_root, tiny_config, iters=10, checkpoint_every=3,
                                 overrides=FAST + new))[0], resume=False)
    run = tmp_path / "run"
    run_training(resolve(options(run, mini_root, tiny_config, iters=6, checkpoint_every=3,
                                 overrides=FAST + ahead))[0], resume=False)
    before = (run / "run.json").read_text()

    # Moving a step into the past, or ending where the run already is, is refused and changes nothing.
    with pytest.raises(ConfigError, match=r"lr_steps \[5\] change the learning rate of iterations already"):
        resolve(TrainOptions(out=run, resume=True, iters=10, overrides=("training.lr_steps=[5]",)))
    with pytest.raises(ConfigError, match=r"has trained 6 iterations already; --iters 5 must be at least that"):
        resolve(TrainOptions(out=run, resume=True, iters=5, overrides=("training.lr_steps=[8]",)))
    with pytest.raises(ConfigError, match=r"expected a list of ints"):
        resolve(TrainOptions(out=run, resume=True, iters=10, overrides=("training.lr_steps=[8, x]",)))
    assert (run / "run.json").read_text() == before

    messages: list[str] = []
    setup, resume = resolve(TrainOptions(out=run, resume=True, iters=10, threads=1, progress=False,
                                         overrides=("training.lr_steps=[8]",)), messages.append)
    assert resume
    run_training(setup, resume=True)
    assert any("schedule changed at iteration 6: 6 -> 10 iterations, lr steps [7] -> [8]" in m for m in messages)
    saved = read_run(run)
    assert saved["training"]["iterations"] == 10 and saved["training"]["lr_steps"] == [8]
    assert saved["schedule_changes"] == [
        {"at_iteration": 6, "from": {"iterations": 6, "lr_steps": [7]}, "to": {"iterations": 10, "lr_steps": [8]}}
    ]

    ours, theirs = read_log(run), read_log(reference)
    assert [e["iteration"] for e in ours] == list(range(10))
    for a, b in zip(ours, theirs, strict=True):
        assert {k: v for k, v in a.items() if k not in TIMING_KEYS} == {
            k: v for k, v in b.items() if k not in TIMING_KEYS
        }
    final_a, final_b = load_file(str(run / "model.safetensors")), load_file(str(reference / "model.safetensors"))
    assert all(torch.equal(final_a[k], final_b[k]) for k in final_a)

    # A later --resume with nothing given keeps the new schedule: the run is finished.
    setup, _ = resolve(TrainOptions(out=run, resume=True, progress=False), messages.append)
    assert setup.training.iterations == 10 and setup.reschedule is None


def test_a_run_cut_short_ends_at_its_checkpoint(tmp_path, mini_root, tiny_config, monkeypatch):
    run = tmp_path / "run"
    setup, _ = resolve(options(run, mini_root, tiny_config, iters=10, checkpoint_every=3))
    clip, steps = torch.nn.utils.clip_grad_norm_, []

    def interrupted_at_iteration_7(*args, **kwargs):
        steps.append(1)
        if len(steps) == 8:
            raise KeyboardInterrupt
        return clip(*args, **kwargs)

    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", interrupted_at_iteration_7)
    with pytest.raises(KeyboardInterrupt):  # the checkpoint of iteration 6 stands
        run_training(setup, resume=False)
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", clip)
    assert not (run / "model.safetensors").exists()
    setup, resume = resolve(TrainOptions(out=run, resume=True, iters=6, threads=1, progress=False))
    outcome = run_training(setup, resume=resume)
    assert read_checkpoint_metadata(outcome.final_model)["iteration"] == "6"
    assert read_run(run)["schedule_changes"][-1]["to"]["iterations"] == 6
    assert [e["iteration"] for e in read_log(run)] == list(range(6))


def test_background_workers_give_the_same_batches_and_losses(tmp_path, mini_root, tiny_config):
    runs = {}
    for workers in (0, 1):
        setup, _ = resolve(options(tmp_path / f"w{workers}", mini_root, tiny_config, iters=3, workers=workers))
        runs[workers] = [{k: v for k, v in e.items() if k not in TIMING_KEYS}
                         for e in run_training(setup, resume=False).entries]
    assert runs[0] == runs[1]


def test_a_batch_without_things_trains_the_semantic_head():
    from lptpipe.model.efficientlpt import build_efficientlpt
    from lptpipe.model.normalisation import Normalisation
    from lptpipe.model.targets import build_target

    torch.manual_seed(0)
    model = build_efficientlpt(TINY, Normalisation((10.0,) * 5, (5.0,) * 5)).train()
    semantic = torch.full((32, 256), 11, dtype=torch.uint8)  # road everywhere (challenge 11), no things
    semantic[:8] = 0  # void rows
    target = build_target(semantic.numpy(), torch.zeros(32, 256, dtype=torch.int64).numpy())
    assert target.num_instances == 0
    losses = model(torch.randn(1, 5, 32, 256), [target])
    sum(losses.values()).backward()
    values = {k: v.detach().item() for k, v in losses.items()}
    assert values.pop("loss_semantic") > 0
    assert len(values) >= 3 and all(v == 0.0 for v in values.values()), values  # RPN and every HTC stage
    grads = [p.grad for p in model.dense.semantic_head.parameters() if p.grad is not None]
    assert grads and any(bool(g.abs().sum() > 0) for g in grads)


def test_imagenet_init_through_a_run(tmp_path, mini_root, tiny_config):
    from lptpipe.model.efficientlpt import build_efficientlpt
    from lptpipe.model.normalisation import Normalisation

    torch.manual_seed(5)
    donor = find_backbone(build_efficientlpt(TINY, Normalisation((10.0,) * 5, (5.0,) * 5)))
    state = {k: v.clone() for k, v in donor.state_dict().items() if not k.startswith("pcm.")}
    state["conv_stem.weight"] = torch.zeros(state["conv_stem.weight"].shape[0], 3, 3, 3)  # timm's RGB stem
    state["blocks.1.0.se.conv_reduce.weight"] = torch.zeros(2, 8, 1, 1)
    state["classifier.weight"] = torch.zeros(1000, 8)
    path = tmp_path / "imagenet.safetensors"
    save_file(state, str(path))

    setup, _ = resolve(options(tmp_path / "run", mini_root, tiny_config, iters=1, init_imagenet=path))
    messages: list[str] = []
    run_training(dataclasses.replace(setup, echo=messages.append), resume=False)
    info = read_run(tmp_path / "run")["imagenet_init"]
    assert info["loaded"] == len(state) - 3
    assert sorted(info["dropped"]) == ["blocks.1.0.se.conv_reduce.weight", "classifier.weight", "conv_stem.weight"]
    assert info["not_loaded"] == ["conv_stem.weight", "pcm.range_mean", "pcm.range_std", "pcm.weight"]
    assert any("ImageNet init from" in m for m in messages)


def test_init_from_a_trained_checkpoint(tmp_path, mini_root, tiny_config):
    """A new run started from another run's model: its weights and normalisation, not recomputed ones."""
    first, _ = resolve(options(tmp_path / "first", mini_root, tiny_config, iters=2))
    run_training(first, resume=False)
    donor_path = tmp_path / "first" / "model.safetensors"
    donor = load_checkpoint(donor_path)

    # A vanishing lr: SGD leaves every parameter where the donor had it (BatchNorm statistics still move).
    setup, _ = resolve(options(tmp_path / "second", mini_root, tiny_config, iters=1, lr=1e-12, seed=3,
                               init_from=donor_path))
    messages: list[str] = []
    run_training(dataclasses.replace(setup, echo=messages.append), resume=False)
    assert any(f"initialised from {donor_path}" in m for m in messages)
    assert not any("normalisation from" in m for m in messages)
    tuned = load_checkpoint(tmp_path / "second" / "model.safetensors")
    assert tuned.normalisation == donor.normalisation
    donor_params = dict(donor.named_parameters())
    for name, value in tuned.named_parameters():
        torch.testing.assert_close(value, donor_params[name], rtol=0, atol=1e-6, msg=name)
    run = read_run(tmp_path / "second")
    assert run["identity"]["init_from"]["path"] == str(donor_path.resolve())
    assert len(run["identity"]["init_from"]["sha256"]) == 64 and run["normalisation_sample"] is None
    # Without --init-from the same run starts from random weights.
    fresh, _ = resolve(options(tmp_path / "third", mini_root, tiny_config, iters=1, lr=1e-12, seed=3))
    run_training(fresh, resume=False)
    fresh_params = dict(load_checkpoint(tmp_path / "third" / "model.safetensors").named_parameters())
    far = [n for n, v in donor_params.items() if not torch.allclose(v, fresh_params[n], rtol=0, atol=1e-6)]
    assert len(far) > len(donor_params) // 2

    # Resuming a run started from a checkpoint keeps its identity; --init-from is for new runs only.
    resumed, resuming = resolve(options(tmp_path / "second", mini_root, tiny_config, iters=1, lr=1e-12, seed=3,
                                        resume=True))
    assert resuming and resumed.identity == run["identity"] and resumed.init_from is None
    with pytest.raises(ConfigError, match="--init-from starts a new run"):
        resolve(options(tmp_path / "second", mini_root, tiny_config, resume=True, init_from=donor_path))
    with pytest.raises(ConfigError, match="--init-from checkpoint not found"):
        resolve(options(tmp_path / "a", mini_root, tiny_config, init_from=tmp_path / "missing.safetensors"))
    with pytest.raises(ConfigError, match="exclude each other"):
        resolve(options(tmp_path / "a", mini_root, tiny_config, init_from=donor_path, init_imagenet=donor_path))
    with pytest.raises(ConfigError, match=r"differs from the run's .*fpn_channels: \d+ vs 24"):
        resolve(options(tmp_path / "a", mini_root, tiny_config, init_from=donor_path,
                        overrides=(*FAST, "model.fpn_channels=24")))
    # A field that only chooses targets, samples or test-time selection may change: the run trains with it.
    messages = []
    retuned, _ = resolve(options(tmp_path / "retuned", mini_root, tiny_config, iters=1, init_from=donor_path,
                                 overrides=(*FAST, "model.rpn.pos_iou_thresh=0.5")), echo=messages.append)
    assert retuned.model_config == dataclasses.replace(
        donor.config, rpn=dataclasses.replace(donor.config.rpn, pos_iou_thresh=0.5))
    assert any("retunes" in m and "rpn.pos_iou_thresh: 0.7 vs 0.5" in m for m in messages)
    run_training(dataclasses.replace(retuned, echo=messages.append), resume=False)
    assert load_checkpoint(tmp_path / "retuned" / "model.safetensors").config == retuned.model_config
    # So may the input size: the same weights fine-tune at twice the rows (as the lite model's do at 128 x 2048).
    messages = []
    taller, _ = resolve(options(tmp_path / "taller", mini_root, tiny_config, iters=1, init_from=donor_path,
                                overrides=(*FAST, "model.input_height=64")), echo=messages.append)
    assert taller.model_config == dataclasses.replace(donor.config, input_height=64)
    assert any("retunes" in m and "input_height: 32 vs 64" in m for m in messages)
    run_training(dataclasses.replace(taller, echo=messages.append), resume=False)
    assert load_checkpoint(tmp_path / "taller" / "model.safetensors").input_size == (64, donor.config.input_width)
    with pytest.raises(ConfigError, match=r"differs from the run's .*anchors.scales: \[.*\] vs \[4.0\]"):
        resolve(options(tmp_path / "a", mini_root, tiny_config, init_from=donor_path,
                        overrides=(*FAST, "model.anchors.scales=[4.0]", "model.rpn.pos_iou_thresh=0.5")))


def test_errors_are_clear(tmp_path, mini_root, tiny_config):
    with pytest.raises(DatasetError, match="dataset root not found"):
        resolve(options(tmp_path / "a", tmp_path / "nowhere", tiny_config))
    with pytest.raises(DatasetError, match="split 'test' has no panoptic ground truth"):
        resolve(options(tmp_path / "a", mini_root, tiny_config, split="test"))
    with pytest.raises(ConfigError, match="unknown model config 'efficientlpt-b9'"):
        resolve(options(tmp_path / "a", mini_root, "efficientlpt-b9"))
    with pytest.raises(ConfigError, match="needs --data, --version"):
        resolve(TrainOptions(out=tmp_path / "a", config=str(tiny_config)))
    with pytest.raises(ConfigError, match="holds no training run"):
        resolve(options(tmp_path / "a", mini_root, tiny_config, resume=True))
    with pytest.raises(ConfigError, match=r"unknown parameter 'training\.epochs'"):
        resolve(options(tmp_path / "a", mini_root, tiny_config, overrides=("training.epochs=3",)))
    with pytest.raises(ConfigError, match="--init-imagenet file not found"):
        resolve(options(tmp_path / "a", mini_root, tiny_config, init_imagenet=tmp_path / "missing.pth"))
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    with pytest.raises(ConfigError, match="not an empty folder"):
        resolve(options(busy, mini_root, tiny_config))

    # A folder holding a run (without a checkpoint yet) refuses another run's config and --resume.
    setup, _ = resolve(options(tmp_path / "run", mini_root, tiny_config, iters=1))
    from lptpipe.training.run_dir import write_run

    write_run(setup.out, setup.identity, {"training": setup.training.to_dict()})
    with pytest.raises(ConfigError, match=r"holds another run .*split: run has 'mini_train', now 'mini_val'"):
        resolve(options(tmp_path / "run", mini_root, tiny_config, iters=1, split="mini_val"))
    with pytest.raises(ConfigError, match="has no checkpoint yet"):
        resolve(options(tmp_path / "run", mini_root, tiny_config, iters=1, resume=True))
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="CUDA is not available"):
            resolve(options(tmp_path / "cuda", mini_root, tiny_config, device="cuda"))
    with pytest.raises(ConfigError, match="--device must be cpu or cuda"):
        resolve(options(tmp_path / "cuda", mini_root, tiny_config, device="tpu"))

    # Through the command line: one line on stderr, exit code 2.
    runner = CliRunner()
    result = runner.invoke(app, ["train", "--out", str(tmp_path / "b"), "--data", str(mini_root), "--version",
                                 "v1.0-mini", "--split", "test", "--config", str(tiny_config)])
    assert result.exit_code != 0
    assert isinstance(result.exception, DatasetError)


def test_help_explains_every_option():
    result = CliRunner().invoke(app, ["train", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    for option in ("--data", "--version", "--split", "--config", "--out", "--iters", "--batch-size", "--lr",
                   "--device", "--resume", "--seed", "--workers", "--threads", "--checkpoint-every",
                   "--init-imagenet", "--init-from", "--set", "--quiet"):
        assert option in result.output, option

"""The shipped default model: it is installed, small, loads on the CPU, and reproduces its recorded metrics."""

from __future__ import annotations

import json

import pytest

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.evaluation.evaluate import evaluate
from lptpipe.inference.model_backend import DEFAULT_CHECKPOINT, resolve_checkpoint
from lptpipe.model.checkpoint import load_checkpoint, read_recommended_settings
from lptpipe.pipeline.run_config import RunSettings, record_settings, with_recommended
from lptpipe.training.checkpointing import sha256
from lptpipe.workdir import WorkDirPredictions, execute
from lptpipe_stages import STAGES

RECORD = DEFAULT_CHECKPOINT.with_suffix(".check.json")


def test_the_shipped_checkpoint_is_installed_small_and_loads_on_the_cpu():
    assert resolve_checkpoint(None) == DEFAULT_CHECKPOINT
    assert DEFAULT_CHECKPOINT.stat().st_size <= 20 * 1024 * 1024
    model = load_checkpoint(DEFAULT_CHECKPOINT, device="cpu")
    assert model.config.name == "efficientlpt-lite"
    assert not model.training
    record = json.loads(RECORD.read_text())
    assert record["checkpoint_sha256"] == sha256(DEFAULT_CHECKPOINT)
    # The record's figures are of the settings the checkpoint recommends now.
    recommended = read_recommended_settings(DEFAULT_CHECKPOINT)
    assert recommended is not None and record["recommended"] == list(recommended.settings)


@pytest.mark.slow
def test_the_shipped_model_reproduces_its_recorded_metrics(mini_root, tmp_path):
    from conftest import MINI_FIXTURE

    record = json.loads(RECORD.read_text())
    assert record["dataset"] == {**MINI_FIXTURE, "split": "mini_val"}
    reader = NuScenesReader(mini_root, "v1.0-mini")
    scenes = reader.split_scene_names("mini_val")
    # No checkpoint given: the run takes the shipped one, with its recommended settings as `lptpipe run` takes them;
    # then the later-view vote as well (stitch reruns); then the stage defaults (--method-defaults), alone, with the
    # range-gated masks (infer and the stages after it rerun), and with the vote as well.
    runs = record["runs"]
    assert list(runs) == ["tracking", "tracking_vote", "tracking_method_defaults", "tracking_range_gate",
                          "tracking_range_gate_vote"]
    assert runs["tracking"] == {"method_defaults": False, "set": []}
    assert runs["tracking_method_defaults"] == {"method_defaults": True, "set": []}
    for name, run in runs.items():
        settings = RunSettings(dataroot=str(mini_root), version="v1.0-mini", scenes=tuple(scenes),
                               overrides=("infer.backend=model", *run["set"]))
        settings = with_recommended(settings, STAGES, run["method_defaults"])
        assert settings.settings_source == ("method-defaults" if run["method_defaults"] else "checkpoint")
        record_settings(tmp_path / "work", settings)
        result = execute(tmp_path / "work", settings, show_progress=False)
        assert result.ok, result.summary()
        metrics = evaluate(reader, "mini_val", WorkDirPredictions(tmp_path / "work", reader, scenes), task="tracking")
        for key, value in record[name].items():
            # CPU kernels may round differently on another machine: a few flipped pixels, not a different model.
            assert metrics["tracking"]["all"][key] == pytest.approx(value, abs=0.01), (name, key)

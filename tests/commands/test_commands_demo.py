"""`lptpipe demo`, the README's main command: data, pipeline, submission and metrics from nothing."""

from __future__ import annotations

import json

import pytest
from conftest import MINI_FIXTURE, cli

from lptpipe.inference.model_backend import DEFAULT_CHECKPOINT


def _demo(directory, *args):
    return cli("demo", "--dir", directory, "--jobs", 1, *args)


def test_demo_makes_the_data_runs_submits_scores_and_reruns_only_what_a_set_changes(tmp_path):
    demo = tmp_path / "demo"
    code, out = _demo(demo, "--backend", "oracle", "--keyframes", 3)
    assert code == 0, out
    assert "making a synthetic v1.0-mini dataset" in out
    assert (demo / "data" / "v1.0-mini" / "scene.json").is_file()
    assert "2 scene(s): 12 stage run(s), 0 up to date" in out
    assert "is valid (6 keyframes)" in out
    submission = json.loads((demo / "results" / "mini_val" / "submission.json").read_text())
    assert submission["meta"]["use_lidar"] is True
    assert len(list((demo / "results" / "panoptic" / "mini_val").glob("*_panoptic.npz"))) == 6
    first = json.loads((demo / "metrics.json").read_text())
    assert first["tracking"]["all"]["PAT"] > 0.9  # the oracle: the ceiling of the non-learned parts
    assert "PAT" in out
    by_class = json.loads((demo / "metrics.tq-by-class.json").read_text())
    assert by_class["all"]["TQ"] == first["tracking"]["all"]["TQ"]
    assert by_class["all"]["recall"] > 0.9 and "TQ by class" in out

    # Again: the dataset and every stage are reused.
    code, out = _demo(demo, "--backend", "oracle", "--keyframes", 3)
    assert code == 0, out
    assert "dataset: reusing" in out and "12 up to date" in out
    assert json.loads((demo / "metrics.json").read_text()) == first
    # Not for another world: the dataset there was made with other options.
    for other, message in ((("--keyframes", 40), "holds the dataset of --keyframes 3"),
                           (("--keyframes", 3, "--seed", 1), "holds the dataset of --seed 0")):
        code, out = _demo(demo, "--backend", "oracle", *other)
        assert code == 2 and message in out and "stage run(s)" not in out, out
    assert json.loads((demo / "metrics.json").read_text()) == first

    # A --set reruns the stages it changes and those after them, nothing before.
    code, out = _demo(demo, "--backend", "oracle", "--keyframes", 3, "--set", "backproject.k=1")
    assert code == 0, out
    assert "2 scene(s): 6 stage run(s), 6 up to date" in out
    assert json.loads((demo / "metrics.json").read_text()) != first
    assert "warning:" not in out

    # The later-view vote reads later scans: the demo still submits and scores, and says it is not admissible.
    code, out = _demo(demo, "--backend", "oracle", "--keyframes", 3, "--set", "backproject.k=1", "--set",
                      "stitch.later_view_vote=true")
    assert code == 0 and "2 scene(s): 2 stage run(s), 10 up to date" in out, out
    assert "is in the challenge layout (6 keyframes) but not admissible" in out and "is valid" not in out
    assert "stitch.later_view_vote" in out and "forbids future data" in out


def test_a_bad_set_stops_the_demo_before_any_data_is_made(tmp_path):
    demo = tmp_path / "demo"
    code, out = _demo(demo, "--backend", "oracle", "--set", "backproject.window=4")
    assert code == 2
    assert "backproject.window" in out
    assert not demo.exists()
    # So does a checkpoint that is none.
    code, out = _demo(demo, "--checkpoint", tmp_path / "none.safetensors")
    assert code == 2 and "model checkpoint not found" in out and not demo.exists(), out


@pytest.mark.slow
def test_demo_with_the_shipped_model_prints_its_recorded_metrics(tmp_path):
    record = json.loads(DEFAULT_CHECKPOINT.with_suffix(".check.json").read_text())
    assert record["dataset"] == {**MINI_FIXTURE, "split": "mini_val"}
    demo = tmp_path / "demo"
    world = ("--keyframes", MINI_FIXTURE["keyframes"], "--seed", MINI_FIXTURE["seed"])
    # The checkpoint's recommended settings, then the stage defaults (--method-defaults) in the same folder.
    for extra, name, says in (((), "tracking", "settings: the checkpoint's recommended ("),
                              (("--method-defaults",), "tracking_method_defaults", "as --method-defaults asks")):
        code, out = _demo(demo, *world, *extra)
        assert code == 0 and says in out, out
        metrics = json.loads((demo / "metrics.json").read_text())["tracking"]["all"]
        for key, value in record[name].items():
            assert metrics[key] == pytest.approx(value, abs=0.01), (name, key)
        assert f"PAT {100 * metrics['PAT']:.2f}" in out

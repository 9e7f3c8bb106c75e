"""A checkpoint's recommended test-time settings: `lptpipe run` and `demo` apply them with the model backend, a --set
wins over them, --method-defaults runs the stage defaults, the oracle never takes them, run.json records them for
resume, status, submit and eval; a checkpoint that recommends a malformed setting or the later-view vote is refused
naming the file. The shipped model carries its recipe's (manifests/recipes/efficientlpt-lite-shipped.toml)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from conftest import cli
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from lptpipe.errors import ConfigError
from lptpipe.inference.model_backend import DEFAULT_CHECKPOINT
from lptpipe.model.checkpoint import (
    NOT_RECOMMENDABLE,
    RECOMMENDED_CHOSEN_ON_KEY,
    RECOMMENDED_KEY,
    read_checkpoint_metadata,
    read_recommended_settings,
    write_recommended_settings,
)
from lptpipe.pipeline.errors import WorkFileError
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.pipeline.run_config import RUN_CONFIG_NAME, RunSettings, load_settings, save_run_config
from lptpipe.training.recipe import check_steps, finish_model, load_recipe, plan, recipe_path
from lptpipe.workdir import FUTURE_DATA_PARAMS

SCENE = "scene-0103"
SHIPPED_SETTINGS = (
    "infer.fusion_overlap_thresh=[0.3]", "stitch.iou_threshold=0.1", "backproject.window=7", "backproject.k=5",
    "stitch.bridge_missed_triplet=true", "infer.range_gate=0.5",
)
# The effective values of SHIPPED_SETTINGS.
RECOMMENDED_VALUES = {
    ("infer", "fusion_overlap_thresh"): [0.3], ("stitch", "iou_threshold"): 0.1, ("backproject", "window"): 7,
    ("backproject", "k"): 5, ("stitch", "bridge_missed_triplet"): True, ("infer", "range_gate"): 0.5,
}


def run(data: Path, work: Path, *extra: object) -> tuple[int, str]:
    return cli("run", "--data", data, "--version", "v1.0-mini", "--scene", SCENE, "--work", work, *extra)


def recorded(work: Path) -> dict:
    return json.loads((work / RUN_CONFIG_NAME).read_text())["config"]


def values(params: dict) -> dict:
    return {(section, key): params[section][key] for section, key in RECOMMENDED_VALUES}


def stage_defaults() -> dict:
    return values(load_stage_defaults())


@pytest.fixture(scope="module")
def shipped() -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    with safe_open(str(DEFAULT_CHECKPOINT), framework="pt") as f:
        return load_file(str(DEFAULT_CHECKPOINT)), dict(f.metadata())


def with_metadata(shipped, path: Path, **changes: str | None) -> Path:
    """The shipped checkpoint with metadata keys replaced (or, given None, left out), saved to path."""
    metadata = {k: v for k, v in {**shipped[1], **changes}.items() if v is not None}
    save_file(shipped[0], str(path), metadata=metadata)
    return path


# The checkpoint's metadata -------------------------------------------------------------------------------------------


def test_the_shipped_model_recommends_its_recipes_settings() -> None:
    recipe = load_recipe(recipe_path("efficientlpt-lite-shipped"))
    assert recipe.recommended == SHIPPED_SETTINGS and "seed 1" in recipe.recommended_chosen_on
    check_steps(recipe, plan(recipe))
    recommendation = read_recommended_settings(DEFAULT_CHECKPOINT)
    assert recommendation is not None
    assert recommendation.settings == SHIPPED_SETTINGS and recommendation.chosen_on == recipe.recommended_chosen_on


def test_writing_recommended_settings_keeps_tensors_and_metadata_and_gives_the_same_bytes(tmp_path, shipped) -> None:
    a, b, none = tmp_path / "a.safetensors", tmp_path / "b.safetensors", tmp_path / "none.safetensors"
    write_recommended_settings(DEFAULT_CHECKPOINT, a, ["infer.range_gate=1.0"], "a test")
    write_recommended_settings(DEFAULT_CHECKPOINT, b, ["infer.range_gate=1.0"], "a test")
    assert a.read_bytes() == b.read_bytes()
    write_recommended_settings(b, b, ["infer.range_gate=1.0"], "a test")  # in place, as often as it runs
    assert b.read_bytes() == a.read_bytes()
    tensors = load_file(str(a))
    assert tensors.keys() == shipped[0].keys() and all(torch.equal(tensors[k], shipped[0][k]) for k in tensors)
    metadata = read_checkpoint_metadata(a)
    assert json.loads(metadata[RECOMMENDED_KEY]) == ["infer.range_gate=1.0"]
    assert metadata[RECOMMENDED_CHOSEN_ON_KEY] == "a test"
    others = {k: v for k, v in shipped[1].items() if k not in (RECOMMENDED_KEY, RECOMMENDED_CHOSEN_ON_KEY)}
    assert {k: v for k, v in metadata.items() if k not in (RECOMMENDED_KEY, RECOMMENDED_CHOSEN_ON_KEY)} == others
    # No settings: a copy that recommends none, as every model `lptpipe train` makes.
    write_recommended_settings(a, none, [], "")
    assert read_recommended_settings(none) is None and read_checkpoint_metadata(none) == others
    # What a checkpoint may not recommend is refused before anything is written.
    for settings, message in ((["stitch.later_view_vote=true"], "reads later scans"),
                              (["infer.backend=oracle"], "model backend only"),
                              (["backproject.kk=3"], "unknown parameter 'backproject.kk'")):
        with pytest.raises(ConfigError, match=message):
            write_recommended_settings(a, tmp_path / "refused.safetensors", settings, "a test")
    with pytest.raises(ConfigError, match="chosen_on"):
        write_recommended_settings(a, tmp_path / "refused.safetensors", ["infer.range_gate=1.0"], " ")
    assert not (tmp_path / "refused.safetensors").exists()


def test_every_future_data_parameter_is_refused_as_a_recommendation() -> None:
    assert {f"{section}.{key}" for section, key in FUTURE_DATA_PARAMS} <= set(NOT_RECOMMENDABLE)


def test_a_recipe_stamps_its_final_model_and_refuses_a_vote_before_any_training(tmp_path) -> None:
    recipe_text = 'config = "efficientlpt-lite"\n[recommended]\nsettings = ["infer.range_gate=0.5"]\n' \
                  'chosen_on = "a test world"\n'
    recipe = load_recipe(_write(tmp_path / "r.toml", recipe_text))
    finish_model(recipe, DEFAULT_CHECKPOINT, tmp_path / "model.safetensors")
    stamped = read_recommended_settings(tmp_path / "model.safetensors")
    assert stamped is not None and stamped.settings == ("infer.range_gate=0.5",)
    voting = load_recipe(_write(tmp_path / "v.toml", recipe_text.replace("infer.range_gate=0.5",
                                                                          "stitch.later_view_vote=true")))
    with pytest.raises(ConfigError, match=r"v\.toml: recommended\.settings: recommends 'stitch\.later_view_vote="
                                          r"true', which a checkpoint may not"):
        check_steps(voting, plan(voting))
    with pytest.raises(ConfigError, match=r"recommended\.chosen_on: must say where the settings were chosen"):
        load_recipe(_write(tmp_path / "c.toml", recipe_text.replace('chosen_on = "a test world"\n', "")))


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


# lptpipe run ----------------------------------------------------------------------------------------------------------


def test_a_run_applies_and_records_the_checkpoints_recommended_settings_and_resume_keeps_them(mini_root,
                                                                                              tmp_path) -> None:
    work = tmp_path / "work"
    code, out = run(mini_root, work)
    assert code == 0, out
    assert "settings: the checkpoint's recommended (infer.fusion_overlap_thresh=[0.3], stitch.iou_threshold=0.1, " \
           "backproject.window=7, backproject.k=5, stitch.bridge_missed_triplet=true, infer.range_gate=0.5); " \
           "--method-defaults for the method's defaults" in out, out
    config = recorded(work)
    assert config["recommended"] == list(SHIPPED_SETTINGS) and config["settings_source"] == "checkpoint"
    assert config["overrides"] == []  # the user's own, apart from the checkpoint's
    settings = load_settings(work)
    assert values(settings.params()) == RECOMMENDED_VALUES
    # The stages ran with them: their manifests record the effective values.
    manifest = json.loads((work / SCENE / "manifest.json").read_text())["stages"]
    assert manifest["infer"]["params"]["range_gate"] == 0.5 and manifest["backproject"]["params"]["k"] == 5
    assert manifest["stitch"]["params"]["bridge_missed_triplet"] is True
    # resume and status read the recorded settings: nothing is stale.
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "0 stage run(s), 6 up to date" in out, out
    code, out = cli("status", "--work", work)
    assert code == 0 and "6 done" in out and "stale" not in out, out

    # A --set wins over a recommended value, and the others stay (recorded by a run of accumulate alone, so that
    # the network runs once in this test): status finds infer stale on that one parameter.
    code, out = run(mini_root, work, "--set", "infer.range_gate=0", "--only", "accumulate")
    assert code == 0 and "but your --set for infer.range_gate" in out, out
    config = recorded(work)
    assert config["recommended"] == list(SHIPPED_SETTINGS) and config["overrides"] == ["infer.range_gate=0"]
    assert values(load_settings(work).params()) == {**RECOMMENDED_VALUES, ("infer", "range_gate"): 0.0}
    code, out = cli("status", "--work", work)
    assert f"{SCENE}  infer: stale: parameters range_gate: 0.5 -> 0.0" in out, out


def test_method_defaults_run_the_stage_defaults_and_quiet_prints_no_settings_line(mini_root, tmp_path) -> None:
    work = tmp_path / "work"
    code, out = run(mini_root, work, "--method-defaults", "--only", "accumulate")
    assert code == 0, out
    assert "settings: the method's defaults (manifests/stages.toml), as --method-defaults asks" in out, out
    config = recorded(work)
    assert config["recommended"] == [] and config["settings_source"] == "method-defaults"
    assert values(load_settings(work).params()) == stage_defaults() != RECOMMENDED_VALUES
    # The same with the checkpoint's, quietly: recorded all the same, no line.
    code, out = run(mini_root, tmp_path / "quiet", "--only", "accumulate", "--quiet")
    assert code == 0 and "settings:" not in out, out
    assert recorded(tmp_path / "quiet")["settings_source"] == "checkpoint"


def test_the_oracle_takes_no_recommendation_and_method_defaults_are_harmless_there(mini_root, tmp_path) -> None:
    for extra, source in (((), "none"), (("--method-defaults",), "method-defaults")):
        work = tmp_path / source
        code, out = run(mini_root, work, "--backend", "oracle", "--only", "accumulate", *extra)
        assert code == 0 and "settings:" not in out, out
        config = recorded(work)
        assert config["recommended"] == [] and config["settings_source"] == source
        assert values(load_settings(work).params()) == stage_defaults()


def test_a_checkpoint_that_recommends_nothing_runs_the_stage_defaults(mini_root, tmp_path) -> None:
    checkpoint = tmp_path / "trained.safetensors"
    write_recommended_settings(DEFAULT_CHECKPOINT, checkpoint, [], "")
    work = tmp_path / "work"
    code, out = run(mini_root, work, "--checkpoint", checkpoint, "--only", "accumulate")
    assert code == 0, out
    assert "settings: the method's defaults (manifests/stages.toml): the checkpoint recommends none" in out, out
    config = recorded(work)
    assert config["recommended"] == [] and config["settings_source"] == "none"
    assert values(load_settings(work).params()) == stage_defaults()


@pytest.mark.parametrize(
    ("recommended", "message"),
    [
        ('["stitch.later_view_vote=true"]', "recommends 'stitch.later_view_vote=true', which a checkpoint may not: "
                                            "the later-view vote reads later scans"),
        ('["backproject.kk=3"]', "recommended setting 'backproject.kk=3' is not one this lptpipe takes"),
        ('["infer.range_gate=near"]', "recommended setting 'infer.range_gate=near' is not one this lptpipe takes"),
        ('["backproject.window=4"]', "its recommended settings fail a stage's check: backproject.window must be a "
                                     "positive odd integer, got 4"),
        ('"infer.range_gate=0.5"', "checkpoint metadata 'recommended_settings' must be a JSON list"),
        ("[infer.range_gate=0.5]", "checkpoint metadata 'recommended_settings' is not valid JSON"),
    ],
)
def test_a_bad_recommendation_is_refused_naming_the_checkpoint(mini_root, tmp_path, shipped, recommended,
                                                               message) -> None:
    checkpoint = with_metadata(shipped, tmp_path / "bad.safetensors", recommended_settings=recommended)
    work = tmp_path / "work"
    code, out = run(mini_root, work, "--checkpoint", checkpoint, "--quiet")
    assert code == 2 and out.startswith(f"error: {checkpoint}: ") and message in out, out
    assert out.strip().count("\n") == 0 and not work.exists(), out
    # --method-defaults reads no recommendation, so the checkpoint runs (here: accumulate alone).
    code, out = run(mini_root, work, "--checkpoint", checkpoint, "--quiet", "--method-defaults", "--only",
                    "accumulate")
    assert code == 0, out


# run.json ------------------------------------------------------------------------------------------------------------


def test_a_run_json_from_before_recommended_settings_reads_as_none_and_a_bad_one_is_refused(tmp_path) -> None:
    old = RunSettings("/data", "v1.0-mini", (SCENE,), overrides=("infer.seed=1",)).to_json()
    del old["recommended"], old["settings_source"]
    save_run_config(tmp_path / "old", old)
    settings = load_settings(tmp_path / "old")
    assert settings.recommended == () and settings.settings_source == "none"
    assert settings.params() == {**load_stage_defaults(), "infer": {**load_stage_defaults()["infer"], "seed": 1}}
    for changes, message in (({"settings_source": "paper"}, "'settings_source' must be one of checkpoint, "
                                                            "method-defaults, none"),
                             ({"recommended": "infer.range_gate=0.5", "settings_source": "checkpoint"},
                              "'recommended' must be a list of strings"),
                             ({"recommended": ["infer.range_gate=0.5"], "settings_source": "none"},
                              "'recommended' holds settings but 'settings_source' is 'none'")):
        save_run_config(tmp_path / "bad", {**old, **changes})
        with pytest.raises(WorkFileError, match=message):
            load_settings(tmp_path / "bad")


def test_the_overrides_win_over_the_recommended_settings_in_params() -> None:
    settings = RunSettings("/data", "v1.0-mini", (SCENE,), overrides=("backproject.k=1",),
                           recommended=SHIPPED_SETTINGS, settings_source="checkpoint")
    assert values(settings.params()) == {**RECOMMENDED_VALUES, ("backproject", "k"): 1}

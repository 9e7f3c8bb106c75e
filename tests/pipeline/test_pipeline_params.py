"""Stage parameters: the real manifests/stages.toml defaults and typed --set overrides."""

from __future__ import annotations

import pytest

from lptpipe.errors import ConfigError
from lptpipe.overrides import apply_overrides, split_override
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.pipeline.plan import check_stage_params
from lptpipe_stages import STAGES


def _manifest_file() -> dict:
    import tomllib

    from lptpipe.config_files import config_dir

    with open(config_dir() / "stages.toml", "rb") as f:
        return tomllib.load(f)


def test_defaults_come_from_the_stages_manifest_with_their_types():
    defaults = load_stage_defaults()
    on_disk = _manifest_file()
    assert defaults == on_disk
    assert type(defaults["project"]["height"]) is int and type(defaults["project"]["fov_up_deg"]) is float
    assert type(defaults["backproject"]["cutoff"]) is float
    assert type(defaults["infer"]["autocast"]) is bool and type(defaults["infer"]["backend"]) is str
    assert set(defaults) >= {"accumulate", "project", "infer", "backproject", "stitch"}


def test_overrides_take_the_type_of_the_default_and_leave_defaults_alone():
    defaults = load_stage_defaults()
    params = apply_overrides(defaults, [
        "project.width=1024", "backproject.cutoff=2", "infer.autocast=TRUE", "infer.backend=model",
        "infer.seed=3", "infer.seed=4", "stitch.iou_threshold=5e-1",
    ])
    assert params["project"]["width"] == 1024 and type(params["project"]["width"]) is int
    assert params["backproject"]["cutoff"] == 2.0 and type(params["backproject"]["cutoff"]) is float
    assert params["infer"]["autocast"] is True
    assert params["infer"]["backend"] == "model"
    assert params["infer"]["seed"] == 4  # the later override wins
    assert params["stitch"]["iou_threshold"] == 0.5
    on_disk = _manifest_file()
    assert params["project"]["height"] == on_disk["project"]["height"]  # untouched
    assert defaults == on_disk  # the defaults themselves are not changed


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("nostage.x=1", "unknown stage 'nostage'"),
        ("project.depth=3", "unknown parameter 'project.depth'; project has: fov_down_deg, fov_up_deg, height"),
        ("project.width=wide", "project.width='wide': expected an int"),
        ("project.width=1.5", "project.width='1.5': expected an int"),
        ("backproject.sigma=abc", "backproject.sigma='abc': expected a float"),
        ("backproject.sigma=nan", "expected a finite float"),
        ("infer.autocast=yes", "infer.autocast='yes': expected a bool (true or false)"),
        ("infer.autocast", "expected stage.param=value"),
        ("autocast=true", "expected stage.param=value"),
        ("infer.=1", "expected stage.param=value"),
    ],
)
def test_bad_overrides_are_config_errors_naming_the_parameter(override, message):
    with pytest.raises(ConfigError) as info:
        apply_overrides(load_stage_defaults(), [override])
    assert message in str(info.value)


def test_nested_tables_and_non_scalar_defaults(tmp_path):
    path = tmp_path / "stages.toml"
    path.write_text('[model]\nlayers = [1, 2]\nscales = [0.5]\nnames = ["a"]\n'
                    '[model.head]\nwidth = 8\nname = "x = y"\n')
    params = apply_overrides(load_stage_defaults(path), ["model.head.width=16", "model.head.name=a=b.c"])
    assert params["model"]["head"] == {"width": 16, "name": "a=b.c"}
    # Lists of numbers take a list, bracketed or not, in the type of the default's elements.
    params = apply_overrides(load_stage_defaults(path), ["model.layers=[1, 2, 5]", "model.scales=1,2"])
    assert params["model"]["layers"] == [1, 2, 5] and params["model"]["scales"] == [1.0, 2.0]
    assert apply_overrides(load_stage_defaults(path), ["model.layers=[]"])["model"]["layers"] == []
    # An empty default takes ints and floats, each as it reads; the stage's check says which it wants.
    path.write_text("[model]\nsize = []\n")
    assert apply_overrides(load_stage_defaults(path), ["model.size=[64, 0.3]"])["model"]["size"] == [64, 0.3]
    assert type(apply_overrides(load_stage_defaults(path), ["model.size=64"])["model"]["size"][0]) is int
    with pytest.raises(ConfigError, match=r"model\.size='wide': expected a list of numbers such as \[0\.3\]"):
        apply_overrides(load_stage_defaults(path), ["model.size=wide"])
    path.write_text('[model]\nlayers = [1, 2]\nscales = [0.5]\nnames = ["a"]\n'
                    '[model.head]\nwidth = 8\nname = "x = y"\n')
    with pytest.raises(ConfigError, match=r"model\.layers='\[1, 2\.5\]': expected a list of ints"):
        apply_overrides(load_stage_defaults(path), ["model.layers=[1, 2.5]"])
    with pytest.raises(ConfigError, match="a list parameter cannot be set from the command line"):
        apply_overrides(load_stage_defaults(path), ["model.names=b"])
    with pytest.raises(ConfigError, match=r"'model\.head\.width' is a value, not a table"):
        apply_overrides(load_stage_defaults(path), ["model.head.width.x=3"])


def test_manifest_errors_name_the_file(tmp_path):
    bad = tmp_path / "stages.toml"
    bad.write_text("[project\nheight = 3\n")
    with pytest.raises(ConfigError, match=r"stages\.toml: not valid TOML"):
        load_stage_defaults(bad)
    bad.write_text("height = 3\n")
    with pytest.raises(ConfigError, match="top-level key 'height' must be a \\[section\\]"):
        load_stage_defaults(bad)
    with pytest.raises(ConfigError, match="manifest not found"):
        load_stage_defaults(tmp_path / "absent.toml")


def test_split_override_keeps_the_value_whole():
    assert split_override("infer.device=cuda:0") == ("infer", ["device"], "cuda:0")
    assert split_override(" stitch.iou_threshold = 0.25 ") == ("stitch", ["iou_threshold"], "0.25")


def test_the_default_parameters_pass_every_stage_check():
    check_stage_params(STAGES, load_stage_defaults())
    assert all(stage.check is not None for stage in STAGES if stage.params is not None)


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("accumulate.num_scans=0", "accumulate.num_scans must be a positive integer, got 0"),
        ("project.height=0", "project.height must be a positive integer, got 0"),
        ("project.width=40000", "image 128 x 40000 does not fit int16 pixel coordinates"),
        ("project.fov_up_deg=-40", "project.fov_up_deg (-40.0) must be above project.fov_down_deg"),
        ("infer.backend=magic", "infer.backend must be one of oracle, model, got 'magic'"),
        ("infer.batch_size=0", "infer.batch_size must be at least 1, got 0"),
        ("infer.device=tpu", "infer.device must be 'cpu' or 'cuda'"),
        ("infer.autocast=true", "infer.autocast = true needs infer.device = cuda"),
        ("backproject.window=4", "backproject.window must be a positive odd integer, got 4"),
        ("backproject.k=26", "backproject.k must be an integer in 1..window^2 = 25, got 26"),
        ("backproject.cutoff=-1", "backproject.cutoff must be a finite distance >= 0"),
        ("backproject.sigma=0", "backproject.sigma must be a positive number, got 0.0"),
        ("stitch.iou_threshold=1", "stitch.iou_threshold must lie in [0, 1), got 1.0"),
        ("stitch.min_overlap_points=0", "stitch.min_overlap_points must be at least 1, got 0"),
        ("infer.fusion_overlap_thresh=1.5", "infer.fusion_overlap_thresh must be [] (the checkpoint's) or one value "
                                            "in [0, 1], got [1.5]"),
        ("infer.fusion_score_thresh=[0.1,0.2]", "infer.fusion_score_thresh must be [] (the checkpoint's) or one value"),
        ("infer.range_gate=-0.5", "infer.range_gate must be a length in metres >= 0, got -0.5"),
        ("infer.range_gate_fill_width=-1", "infer.range_gate_fill_width must be a length in metres >= 0, got -1.0"),
        ("infer.oracle_input_size=[64,1024.5]", "infer.oracle_input_size must be [] (the native size) or [height, "
                                                "width] of positive ints, got [64, 1024.5]"),
    ],
)
def test_each_stage_checks_its_parameters_before_any_scene_runs(override, message):
    params = apply_overrides(load_stage_defaults(), [override])
    with pytest.raises(ConfigError) as raised:
        check_stage_params(STAGES, params)
    assert message in str(raised.value)


def test_the_flip_test_setting_must_be_a_bool_wherever_it_comes_from():
    assert load_stage_defaults()["infer"]["flip_test"] is False  # the method has no flip test
    with pytest.raises(ConfigError, match=r"infer\.flip_test='1': expected a bool"):
        apply_overrides(load_stage_defaults(), ["infer.flip_test=1"])
    params = load_stage_defaults()
    params["infer"]["flip_test"] = 1  # e.g. a hand-edited manifest
    with pytest.raises(ConfigError, match=r"infer\.flip_test must be true or false, got 1"):
        check_stage_params(STAGES, params)
    check_stage_params(STAGES, apply_overrides(load_stage_defaults(), ["infer.flip_test=true"]))


def test_a_fusion_constant_out_of_range_is_refused_on_the_oracle_backend_too():
    # The oracle ignores the fusion, but [2] is wrong whatever runs, and a run that later switches to the
    # model backend must not find a bad value recorded.
    params = apply_overrides(load_stage_defaults(), ["infer.backend=oracle", "infer.fusion_overlap_thresh=2"])
    with pytest.raises(ConfigError, match=r"infer.fusion_overlap_thresh must be \[\] .* got \[2\]"):
        check_stage_params(STAGES, params)
    check_stage_params(STAGES, apply_overrides(load_stage_defaults(), ["infer.backend=oracle"]))


def test_the_up_front_check_asks_what_the_settings_say_not_what_this_machine_has():
    # device and autocast belong to the network: an oracle run may carry anything there
    check_stage_params(STAGES, apply_overrides(load_stage_defaults(), ["infer.backend=oracle", "infer.device=tpu"]))
    # a run made for a GPU passes the check anywhere (its later stages resume on a CPU machine); the
    # network backend refuses it where this torch has no CUDA device, when the infer stage makes it
    import torch

    from lptpipe.inference.model_backend import check_device

    cuda = apply_overrides(load_stage_defaults(), ["infer.device=cuda", "infer.autocast=true"])
    check_stage_params(STAGES, cuda)
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no usable CUDA device"):
            check_device("cuda", True)

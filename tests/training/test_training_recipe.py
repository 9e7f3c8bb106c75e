"""Training recipes (`lptpipe train --recipe`): the loader's refusals name the file and the field, the shipped
recipe is the one experiments/train_default.sh trained the shipped model by, and a tiny recipe runs end to end,
its final model the mean of its round's members, a second identical command redoing nothing."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
from conftest import cli
from safetensors.torch import load_file

from lptpipe.errors import ConfigError
from lptpipe.training.recipe import (
    MeanStep,
    Recipe,
    Round,
    Run,
    check_steps,
    load_recipe,
    plan,
    recipe_path,
)

POS = "model.rpn.pos_iou_thresh=0.5"
# The lite network shrunk to what trains in a fraction of a second a step (test_training_run.py's TINY), by
# the recipe's sets, which every run takes: a cycle's network must be the one before it.
TINY_SETS = (
    "model.input_height=32", "model.input_width=256", "model.fpn_channels=32",
    "model.backbone.width_multiplier=0.25", "model.backbone.depth_multiplier=0.3", "model.semantic_head.channels=16",
    "model.rpn.feat_channels=32", "model.rpn.pre_nms_top_n_train=300", "model.rpn.post_nms_top_n_train=300",
    "model.rpn.pre_nms_top_n_test=300", "model.rpn.batch_size_per_image=64", "model.htc.fc_channels=64",
    "model.htc.mask_channels=16", "model.htc.num_mask_convs=1", "model.htc.rois_per_image=64",
    "training.normalisation_samples=4",
)
TINY_RECIPE = f"""config = "efficientlpt-lite"
sets = [{", ".join(f'"{s}"' for s in TINY_SETS)}]

[first]
iterations = 2
batch_size = 1
lr_steps = [1]

[[cycles]]
iterations = 1
lr_steps = [1]
seed = 1

[[rounds]]
base = true

[[rounds.siblings]]
iterations = 1
lr_steps = [1]
seed = 2
sets = ["training.augment_mirror=true"]
"""
CYCLE = '[[cycles]]\niterations = 1000\nlr_steps = [640, 880]\nseed = 3\n'


def write(tmp_path: Path, text: str, name: str = "recipe.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_the_shipped_recipe_is_the_one_of_train_default_sh() -> None:
    # train_default.sh's defaults: the protocol's first run; CYCLES, cycle k seeded k - 1; SOUP's two rounds.
    def cycle(iterations: int, steps: tuple[int, int], seed: int, *sets: str) -> Run:
        return Run(iterations=iterations, lr_steps=steps, seed=seed, sets=sets)

    expected = Recipe(
        source=Path(), text="", config="efficientlpt-lite", sets=("training.per_triplet=false",),
        first=Run(iterations=2500, lr_steps=(1600, 2200), seed=0, batch_size=4),
        cycles=(
            cycle(1800, (1150, 1580), 1), cycle(1800, (1150, 1580), 2), cycle(1200, (770, 1055), 3),
            cycle(800, (512, 704), 4), cycle(1400, (896, 1232), 5), cycle(1500, (960, 1320), 6, POS),
            cycle(1000, (640, 880), 7, POS), cycle(1000, (640, 880), 8, POS), cycle(1000, (640, 880), 9, POS),
            cycle(1000, (640, 880), 10, POS),
        ),
        rounds=(
            Round(base=True, siblings=(
                cycle(1000, (640, 880), 11, POS),
                cycle(1000, (640, 880), 11, POS, "training.augment_yaw=true", "training.augment_mirror=true"),
            )),
            Round(base=True, siblings=tuple(cycle(1000, (640, 880), seed, POS) for seed in (12, 13, 14))),
        ),
    )
    shipped = load_recipe(recipe_path("efficientlpt-lite-shipped"))
    assert shipped == expected
    steps = plan(shipped)
    check_steps(shipped, steps)
    assert [s.folder for s in steps] == [
        "01-first", *(f"{k:02d}-cycle{k}" for k in range(2, 12)), "12-round1-sibling1", "12-round1-sibling2",
        "12-round1-mean", "13-round2-sibling1", "13-round2-sibling2", "13-round2-sibling3", "13-round2-mean",
    ]
    assert steps[13] == MeanStep("12-round1-mean", ("11-cycle11", "12-round1-sibling1", "12-round1-sibling2"))
    assert steps[-1] == MeanStep("13-round2-mean", ("12-round1-mean", "13-round2-sibling1", "13-round2-sibling2",
                                                    "13-round2-sibling3"))
    assert [s.start_from for s in steps[14:17]] == ["12-round1-mean"] * 3
    assert steps[6].overrides == ("training.per_triplet=false", "training.lr_steps=[960,1320]", POS)


@pytest.mark.parametrize(
    ("text", "field", "problem"),
    [
        ("[first]\niterations = 10\n", "config", "missing"),
        ('config = "efficientlpt-lite"\n[[cycles]]\niterations = 1000\nlr_steps = [640, 880]\n', "cycles[1].seed",
         "missing"),
        ('config = "efficientlpt-lite"\n[first]\niterations = "many"\n', "first.iterations",
         "must be a positive integer, got 'many'"),
        ('config = "efficientlpt-lite"\n[first]\nseed = true\n', "first.seed", "must be a non-negative integer"),
        (f'config = "efficientlpt-lite"\n{CYCLE}{CYCLE}batch_size = 8\n', "cycles[2].batch_size", "unknown key"),
        ('config = "efficientlpt-lite"\nschedule = 3\n', "schedule", "unknown key"),
        (f'config = "efficientlpt-lite"\n{CYCLE}lr_steps = [640, 0]\n', "", "not valid TOML"),  # a duplicate key
        (f'config = "efficientlpt-lite"\n{CYCLE.replace("[640, 880]", "[640, 0]")}', "cycles[1].lr_steps",
         "must be a list of positive integers"),
        (f'config = "efficientlpt-lite"\n{CYCLE}sets = "{POS}"\n', "cycles[1].sets", "KEY=VALUE"),
        ('config = "efficientlpt-lite"\n[[rounds]]\nbase = "yes"\nsiblings = []\n', "rounds[1].base",
         "must be true or false"),
        ('config = "efficientlpt-lite"\n[[rounds]]\nbase = true\nsiblings = []\n', "rounds[1].siblings",
         "at least one sibling"),
        (f'config = "efficientlpt-lite"\n[[rounds]]\nbase = false\n{CYCLE.replace("cycles", "rounds.siblings")}'
         "seed_of = 1\n", "rounds[1].siblings[1].seed_of", "unknown key"),
        ('config = "efficientlpt-lite"\ncycles = 3\n', "cycles", "must be an array of tables"),
    ],
)
def test_a_bad_recipe_is_refused_naming_the_file_and_the_field(tmp_path, text, field, problem) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as refused:
        load_recipe(path)
    message = str(refused.value)
    assert message.startswith(f"{path}: {field}: " if field else f"{path}: "), message
    assert problem in message


def test_steps_that_cannot_run_are_refused_before_any_training(tmp_path) -> None:
    # A cycle whose network is not the first run's cannot start from its model.
    wider = load_recipe(write(tmp_path, f'config = "efficientlpt-lite"\n{CYCLE}sets = ["model.fpn_channels=16"]\n'))
    with pytest.raises(ConfigError, match=r"recipe\.toml: step 02-cycle2: its network cannot start from "
                                          r"01-first's: fpn_channels"):
        check_steps(wider, plan(wider))
    unknown = load_recipe(write(tmp_path, 'config = "efficientlpt-lite"\n[first]\nsets = ["training.speed=2"]\n'))
    with pytest.raises(ConfigError, match=r"step 01-first: --set training\.speed=2: unknown parameter"):
        check_steps(unknown, plan(unknown))
    # Members of a mean must have one config: a sibling retuning the RPN is not the model before the round.
    text = f'config = "efficientlpt-lite"\n[[rounds]]\nbase = true\n{CYCLE.replace("cycles", "rounds.siblings")}'
    retuned = load_recipe(write(tmp_path, text + f'sets = ["{POS}"]\n'))
    with pytest.raises(ConfigError, match=r"step 02-round1-mean: 02-round1-sibling1's config differs from "
                                          r"01-first's.*pos_iou_thresh"):
        check_steps(retuned, plan(retuned))
    # A round of one sibling and no base is a plain cycle: its model is the sibling's, no mean.
    plain = load_recipe(write(tmp_path, text.replace("base = true", "base = false")))
    assert [s.folder for s in plan(plain)] == ["01-first", "02-round1-sibling1"]


def test_recipe_options_are_refused_with_the_options_it_replaces(tmp_path, mini_root) -> None:
    args = ["train", "--recipe", "efficientlpt-lite-shipped", "--data", mini_root, "--version", "v1.0-mini",
            "--out", tmp_path / "out"]
    code, output = cli(*args, "--seed", "3", "--set", "training.lr=0.1")
    assert code == 2 and "--recipe cannot be combined with --seed, --set" in output
    code, output = cli(*args, "--resume")
    assert code == 2 and "cannot be combined with --resume" in output
    code, output = cli(*args[:2], "no-such-recipe", *args[3:])
    assert code == 2 and "unknown recipe 'no-such-recipe'; the named ones are efficientlpt-lite-shipped" in output
    code, output = cli(*args[:3], "--out", tmp_path / "out")
    assert code == 2 and "--recipe needs --data and --version" in output
    assert not (tmp_path / "out").exists()
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "run.json").write_text("{}")
    code, output = cli(*args[:-1], tmp_path / "plain")
    assert code == 2 and "is not empty and holds no recipe.toml (not a recipe's folder)" in output


def test_a_tiny_recipe_runs_and_a_second_run_redoes_nothing(tmp_path, mini_root) -> None:
    out = tmp_path / "out"
    recipe = write(tmp_path, TINY_RECIPE)
    command = ["train", "--recipe", recipe, "--data", mini_root, "--version", "v1.0-mini", "--split", "mini_train",
               "--out", out, "--threads", "1", "--quiet"]
    code, output = cli(*command)
    assert code == 0, output
    assert sorted(p.name for p in out.iterdir()) == [
        "01-first", "02-cycle2", "03-round1-mean", "03-round1-sibling1", "lptpipe.lock", "model.safetensors",
        "recipe.toml",
    ]
    assert (out / "recipe.toml").read_text() == TINY_RECIPE
    assert "02-cycle2: training from" in output and "01-first/model.safetensors" in output

    final = load_file(str(out / "model.safetensors"))
    base, sibling = (load_file(str(out / f / "model.safetensors")) for f in ("02-cycle2", "03-round1-sibling1"))
    assert final.keys() == base.keys() == sibling.keys()
    changed = 0
    for name, tensor in final.items():
        if tensor.is_floating_point():
            assert torch.equal(tensor, ((base[name].double() + sibling[name].double()) / 2).to(tensor.dtype)), name
            changed += not torch.equal(base[name], sibling[name])
        else:
            assert torch.equal(tensor, torch.maximum(base[name], sibling[name])), name
    assert changed > 0  # the sibling trained on: a mean of two equal models would prove nothing
    first_bytes = (out / "model.safetensors").read_bytes()

    code, output = cli(*command)
    assert code == 0, output
    assert output.count(": done already") == 4 and ": training" not in output and ": resuming" not in output
    assert (out / "model.safetensors").read_bytes() == first_bytes

    # A step whose model is gone but whose checkpoint is there is resumed (here: at its end) and the mean redone.
    (out / "03-round1-sibling1" / "model.safetensors").unlink()
    shutil.rmtree(out / "03-round1-mean")
    code, output = cli(*command)
    assert code == 0, output
    assert "03-round1-sibling1: resuming its checkpoint" in output and "the mean of 02-cycle2, 03-round1-sibling1" \
        in output
    # The same tensors; not the same bytes: safetensors writes the header's metadata in no fixed order.
    again = load_file(str(out / "model.safetensors"))
    assert again.keys() == final.keys() and all(torch.equal(again[name], final[name]) for name in final)

    other = write(tmp_path, TINY_RECIPE.replace("seed = 2", "seed = 5"), "other.toml")
    code, output = cli(*command[:2], other, *command[3:])
    assert code == 2 and f"{out}: made by the recipe {out / 'recipe.toml'}, which differs from {other}" in output

"""InferParams (lptpipe.inference.params): the [infer] section read, checked and typed once."""

from __future__ import annotations

import dataclasses
import re

import pytest

from lptpipe.errors import ConfigError
from lptpipe.inference.params import InferParams
from lptpipe.pipeline.params import load_stage_defaults

# One wrong value per key and the refusal it gets.
REFUSALS = {
    "backend": ("magic", "infer.backend must be one of oracle, model, got 'magic'"),
    "seed": (-1, "infer.seed must be an integer >= 0, got -1"),
    "oracle_input_size": ([64], "infer.oracle_input_size must be [] (the native size) or [height, width] of "
                                "positive ints, got [64]"),
    "device": (0, "infer.device must be 'cpu' or 'cuda', got 0"),
    "batch_size": (0, "infer.batch_size must be at least 1, got 0"),
    "autocast": ("yes", "infer.autocast must be true or false, got 'yes'"),
    "fusion_score_thresh": ([0.1, 0.2], "infer.fusion_score_thresh must be [] (the checkpoint's) or one value in "
                                        "[0, 1], got [0.1, 0.2]"),
    "fusion_overlap_thresh": ([1.5], "infer.fusion_overlap_thresh must be [] (the checkpoint's) or one value in "
                                     "[0, 1], got [1.5]"),
    "range_gate": (-0.5, "infer.range_gate must be a length in metres >= 0, got -0.5"),
    "range_gate_fill_width": (float("inf"), "infer.range_gate_fill_width must be a length in metres >= 0, got inf"),
    "flip_test": (1, "infer.flip_test must be true or false, got 1"),
}


def test_the_stage_defaults_are_the_class_defaults_key_for_key():
    section = load_stage_defaults()["infer"]
    assert {field.name for field in dataclasses.fields(InferParams)} == set(section) == set(REFUSALS)
    assert InferParams.from_mapping(section) == InferParams()
    assert InferParams.from_mapping({}) == InferParams()


@pytest.mark.parametrize("key", sorted(REFUSALS))
def test_each_key_refuses_a_wrong_value_naming_itself(key):
    value, message = REFUSALS[key]
    with pytest.raises(ConfigError, match=re.escape(message)):
        InferParams.from_mapping({**load_stage_defaults()["infer"], key: value})


def test_booleans_are_not_numbers():
    for key in ("seed", "batch_size", "range_gate"):
        with pytest.raises(ConfigError, match=rf"infer\.{key} must be"):
            InferParams.from_mapping({key: True})
    with pytest.raises(ConfigError, match=r"infer\.oracle_input_size must be"):
        InferParams.from_mapping({"oracle_input_size": [True, 1024]})
    with pytest.raises(ConfigError, match=r"infer\.fusion_score_thresh must be"):
        InferParams.from_mapping({"fusion_score_thresh": [False]})


def test_an_empty_list_means_not_set_and_becomes_none():
    unset = InferParams.from_mapping({"oracle_input_size": [], "fusion_score_thresh": [], "fusion_overlap_thresh": []})
    assert (unset.oracle_input_size, unset.fusion_score_thresh, unset.fusion_overlap_thresh) == (None, None, None)
    assert unset.fusion_overrides() == {}
    chosen = InferParams.from_mapping({"oracle_input_size": [64, 1024], "fusion_overlap_thresh": [1]})
    assert chosen.oracle_input_size == (64, 1024) and chosen.fusion_score_thresh is None
    assert chosen.fusion_overrides() == {"overlap_thresh": 1.0}
    assert type(chosen.fusion_overrides()["overlap_thresh"]) is float


def test_an_unknown_key_is_refused_and_the_first_wrong_key_is_the_one_named():
    with pytest.raises(ConfigError, match=r"infer: unknown parameter\(s\) flip; known: autocast, backend, "):
        InferParams.from_mapping({"flip": True})
    with pytest.raises(ConfigError, match=r"infer\.batch_size must be at least 1"):
        InferParams.from_mapping({"seed": -1, "batch_size": 0})

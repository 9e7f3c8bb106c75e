"""Checkpoint averaging (`lptpipe average`): exact means, a clear error for members that cannot be averaged, and
a checkpoint that loads and records what it was made from."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import pytest
import torch
from conftest import cli
from safetensors.torch import load_file

from lptpipe.errors import ConfigError
from lptpipe.model.checkpoint import load_checkpoint, read_checkpoint_metadata, save_checkpoint
from lptpipe.model.config import load_model_config
from lptpipe.model.efficientlpt import EfficientLPT, build_efficientlpt
from lptpipe.model.normalisation import Normalisation
from lptpipe.training.averaging import average_checkpoints, average_state_dicts, averaged_metadata
from lptpipe.training.checkpointing import sha256

NORMALISATION = Normalisation((12.3, 22.6, 1.3, -4.1, -0.7), (12.4, 21.0, 10.0, 13.5, 1.7))
IMAGE = torch.randn(1, 5, 64, 256, generator=torch.Generator().manual_seed(7))


def trained_like(seed: int, config=None, normalisation: Normalisation = NORMALISATION) -> EfficientLPT:
    """A lite network with seed-dependent weights and BatchNorm statistics (a few train-mode passes)."""
    torch.manual_seed(seed)
    net = build_efficientlpt(config or load_model_config("efficientlpt-lite"), normalisation)
    net.train()
    with torch.no_grad():
        for i in range(seed % 3 + 1):
            net.dense(torch.randn(2, 5, 64, 256, generator=torch.Generator().manual_seed(100 * seed + i)))
    return net.eval()


@pytest.fixture(scope="module")
def members(tmp_path_factory) -> list[Path]:
    folder = tmp_path_factory.mktemp("members")
    paths = []
    for seed in (1, 2, 3):
        path = folder / f"cycle{seed}.safetensors"
        save_checkpoint(path, trained_like(seed), metadata={"data": "synthetic trainval", "iteration": str(seed)})
        paths.append(path)
    return paths


def test_state_dicts_average_element_wise_and_integers_take_the_largest() -> None:
    a = {"w": torch.tensor([1.0, 2.0, 3.0]), "n": torch.tensor(4), "h": torch.tensor([1.0], dtype=torch.float16)}
    b = {"w": torch.tensor([2.0, 2.0, -3.0]), "n": torch.tensor(9), "h": torch.tensor([2.0], dtype=torch.float16)}
    c = {"w": torch.tensor([3.0, 5.0, 0.0]), "n": torch.tensor(1), "h": torch.tensor([0.0], dtype=torch.float16)}
    mean = average_state_dicts([a, b, c])
    assert torch.equal(mean["w"], torch.tensor([2.0, 3.0, 0.0]))
    assert mean["n"].item() == 9 and mean["n"].dtype == torch.int64
    assert mean["h"].dtype == torch.float16 and mean["h"].item() == 1.0
    # float64 accumulation: the mean of float32 values is the correctly rounded one, not the float32 sum's.
    big = [{"w": torch.tensor([v], dtype=torch.float32)} for v in (16777216.0, 1.0, 1.0, 1.0)]
    assert average_state_dicts(big)["w"].item() == pytest.approx(4194304.75)
    with pytest.raises(ValueError, match="nothing to average"):
        average_state_dicts([])
    with pytest.raises(ValueError, match="other tensors"):
        average_state_dicts([a, {"w": a["w"], "n": a["n"]}])
    with pytest.raises(ValueError, match="w: shapes differ"):
        average_state_dicts([a, {**b, "w": torch.zeros(2)}])


def test_every_weight_and_statistic_is_the_members_mean(members) -> None:
    averaged = average_checkpoints(members)
    stored = [load_file(str(p)) for p in members]
    assert not averaged.training
    state = averaged.state_dict()
    floats = [name for name, t in state.items() if t.is_floating_point()]
    assert any("running_var" in n for n in floats) and any("running_mean" in n for n in floats)
    for name, tensor in state.items():
        if tensor.is_floating_point():
            expected = (sum(s[name].double() for s in stored) / 3).float()
            assert torch.equal(tensor, expected), name
        else:
            assert tensor.item() == max(s[name].item() for s in stored), name
    # The members' BatchNorm statistics differ (1, 2 and 3 passes), so the mean is not any one of them.
    name = next(n for n in floats if n.endswith("running_var"))
    assert all(not torch.equal(state[name], s[name]) for s in stored)


def test_a_checkpoint_averaged_with_itself_is_itself(members) -> None:
    alone = load_checkpoint(members[0])
    twice = average_checkpoints([members[0], members[0]])
    for name, tensor in alone.state_dict().items():
        assert torch.equal(twice.state_dict()[name], tensor), name
    with torch.no_grad():
        assert torch.equal(twice.dense(IMAGE).semantic_logits, alone.dense(IMAGE).semantic_logits)


def test_members_that_cannot_be_averaged_are_refused_by_name(members, tmp_path) -> None:
    config = load_model_config("efficientlpt-lite")
    retuned = tmp_path / "retuned.safetensors"
    save_checkpoint(retuned, trained_like(4, dataclasses.replace(config, rpn=dataclasses.replace(
        config.rpn, pos_iou_thresh=0.5))))
    with pytest.raises(ConfigError, match=r"retuned\.safetensors: its config differs from .*cycle1\.safetensors's.*"
                                          r"rpn\.pos_iou_thresh: 0\.7 vs 0\.5"):
        average_checkpoints([members[0], retuned])
    renormalised = tmp_path / "renormalised.safetensors"
    other = Normalisation((12.3, 22.6, 1.3, -4.1, -0.7), (12.4, 21.0, 10.0, 13.5, 1.8))
    save_checkpoint(renormalised, trained_like(5, normalisation=other))
    with pytest.raises(ConfigError, match=r"renormalised\.safetensors: its input normalisation differs"):
        average_checkpoints([members[0], renormalised])
    with pytest.raises(ConfigError, match="at least two checkpoints, got 1"):
        average_checkpoints(members[:1])
    not_a_checkpoint = tmp_path / "notes.safetensors"
    not_a_checkpoint.write_text("not a checkpoint")
    with pytest.raises(ConfigError, match=r"notes\.safetensors: not a safetensors file"):
        average_checkpoints([members[0], not_a_checkpoint])


def test_metadata_names_the_members_and_keeps_what_they_share(members) -> None:
    metadata = averaged_metadata(members)
    assert metadata["data"] == "synthetic trainval"
    assert "iteration" not in metadata  # 1, 2 and 3: not shared
    assert json.loads(metadata["averaged_from"]) == [
        {"file": p.name, "sha256": sha256(p)} for p in members
    ]


def test_members_of_one_name_are_told_apart(members, tmp_path) -> None:
    # Runs' final models are all model.safetensors: the record tells them apart by digest.
    paths = []
    for i, member in enumerate(members[:2]):
        (tmp_path / f"run{i}").mkdir()
        paths.append(Path(shutil.copy(member, tmp_path / f"run{i}" / "model.safetensors")))
    out = tmp_path / "soup.safetensors"
    code, output = cli("average", *paths, "--out", out)
    assert code == 0, output
    record = json.loads(read_checkpoint_metadata(out)["averaged_from"])
    assert [m["file"] for m in record] == ["model.safetensors"] * 2  # what readers of the old record read
    assert [m["sha256"] for m in record] == [sha256(p) for p in members[:2]]


def test_a_member_given_twice_is_refused(members, tmp_path) -> None:
    out = tmp_path / "soup.safetensors"
    code, output = cli("average", members[0], members[1], members[0], "--out", out)
    assert code == 2
    assert f"{members[0]}: the same file as {members[0]} (sha256 {sha256(members[0])[:12]}" in output
    copy = Path(shutil.copy(members[1], tmp_path / "copy.safetensors"))
    code, output = cli("average", members[0], members[1], copy, "--out", out)
    assert code == 2 and f"{copy}: the same content as {members[1]}" in output
    assert not out.exists()


def test_an_out_that_cannot_be_a_file_is_refused_before_any_work(members, tmp_path, monkeypatch) -> None:
    import lptpipe.training.averaging as averaging

    def no_work(*args, **kwargs):
        raise AssertionError("averaged although --out cannot be written")

    monkeypatch.setattr(averaging, "average_checkpoints", no_work)
    folder = tmp_path / "folder"
    folder.mkdir()
    code, output = cli("average", *members, "--out", folder, "--force")
    assert code == 2 and f"--out {folder} is a folder; give the checkpoint file to write" in output
    assert list(folder.iterdir()) == []
    blocker = tmp_path / "notes.txt"
    blocker.write_text("a file")
    code, output = cli("average", *members, "--out", blocker / "soup.safetensors")
    assert code == 2 and f"{blocker} is a file, not a folder" in output


def test_command_writes_a_checkpoint_that_runs(members, tmp_path) -> None:
    out = tmp_path / "soup.safetensors"
    code, output = cli("average", *members, "--out", out)
    assert code == 0, output
    assert "the mean of 3 checkpoints" in output
    soup = load_checkpoint(out)
    expected = average_checkpoints(members)
    for name, tensor in expected.state_dict().items():
        assert torch.equal(soup.state_dict()[name], tensor), name
    assert json.loads(read_checkpoint_metadata(out)["averaged_from"])[2]["file"] == "cycle3.safetensors"
    with torch.no_grad():
        logits = soup.dense(IMAGE).semantic_logits
    assert torch.isfinite(logits).all()

    before = out.read_bytes()
    code, output = cli("average", *members, "--out", out)
    assert code == 2 and "already exists; pass --force" in output
    assert out.read_bytes() == before
    code, output = cli("average", members[0], members[1], "--out", out, "--force")
    assert code == 0 and out.read_bytes() != before
    code, output = cli("average", members[0], out, "--out", out, "--force")
    assert code == 2 and "is one of the checkpoints to average" in output
    code, output = cli("average", members[0], tmp_path / "missing.safetensors", "--out", tmp_path / "x.safetensors")
    assert code == 2 and "missing.safetensors: checkpoint file not found" in output
    assert not (tmp_path / "x.safetensors").exists()


"""`lptpipe render` of a scene without ground truth (a synthetic v1.0-test scene, labelled by the shipped network):
the prediction alone."""

from __future__ import annotations

import numpy as np
from conftest import cli
from PIL import Image

from lptpipe.commands.render import PANEL_PIXELS
from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.data.synth import make_dataset


def test_a_scene_without_ground_truth_renders_the_prediction_only(tmp_path) -> None:
    data = make_dataset(tmp_path / "test-data", version="v1.0-test", scenes=1, keyframes=2)
    scene = NuScenesReader(data, "v1.0-test").scene_names[0]
    work = tmp_path / "work"
    code, output = cli("run", "--data", data, "--version", "v1.0-test", "--scene", scene, "--work", work,
                       "--backend", "model", "--quiet")
    assert code == 0, output

    out = tmp_path / "frames"
    code, output = cli("render", "--work", work, "--scene", scene, "--out", out, "--video", "gif", "--no-progress")
    assert code == 0, output
    assert sorted(p.name for p in (out / scene).iterdir()) == ["000.png", "001.png"]
    image = np.asarray(Image.open(out / scene / "001.png"))
    assert image.shape[1] == -(-PANEL_PIXELS // 16) * 16  # one panel: the prediction
    with Image.open(out / f"{scene}.gif") as gif:
        assert gif.n_frames == 2

    code, output = cli("render", "--work", work, "--scene", scene, "--out", tmp_path / "gt", "--compare", "gt")
    assert code == 2 and "no panoptic ground truth" in output and "--compare none" in output
    assert not (tmp_path / "gt").exists()

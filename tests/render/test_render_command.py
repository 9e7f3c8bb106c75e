"""`lptpipe render` on an oracle work dir of the synthetic scene-0103 (5 keyframes): files, videos, bad input."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import cli
from PIL import Image

from lptpipe.commands.render import PANEL_PIXELS
from lptpipe.render.compose import GAP

SCENE = "scene-0103"
KEYFRAMES = 5


@pytest.fixture(scope="module")
def work(oracle_work: Path) -> Path:
    return oracle_work


def _render(work: Path, out: Path, *extra: object) -> tuple[int, str]:
    return cli("render", "--work", work, "--scene", SCENE, "--out", out, "--no-progress", *extra)


def _leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if ".tmp" in p.name]


def test_a_png_per_keyframe_and_an_mp4_of_them(work, tmp_path) -> None:
    imageio = pytest.importorskip("imageio.v2", reason="the optional extra video: pip install -e '.[video]'")

    out = tmp_path / "frames"
    code, output = _render(work, out)
    assert code == 0, output
    pngs = sorted(p.name for p in (out / SCENE).iterdir())
    assert pngs == [f"{i:03d}.png" for i in range(KEYFRAMES)]
    with imageio.get_reader(out / f"{SCENE}.mp4", format="FFMPEG") as reader:
        assert reader.count_frames() == KEYFRAMES
        assert reader.get_meta_data()["fps"] == pytest.approx(2.0)
    image = np.asarray(Image.open(out / SCENE / "000.png"))
    assert image.shape[1] == -(-(3 * PANEL_PIXELS + 2 * GAP) // 16) * 16  # ground truth, prediction, errors
    assert not _leftovers(out)
    assert f"rendered {KEYFRAMES} frame(s) of 1 scene(s)" in output


def test_the_oracle_has_no_tracking_error(work, mini_reader) -> None:
    # Its labels are the ground truth with other instance ids: each track keeps to its object.
    from lptpipe.commands.render import load_frame
    from lptpipe.render.bev import BevGrid
    from lptpipe.render.frames import prepare_scene
    from lptpipe.workdir import iter_scene_labels

    keyframes = mini_reader.scene(SCENE).keyframes
    frames = [load_frame(scan, labels, True)
              for scan, (_, labels) in zip(keyframes, iter_scene_labels(work, mini_reader, SCENE), strict=True)]
    plan = prepare_scene(SCENE, frames, BevGrid(50.0, 64), compare=True)
    assert [(e.switches, e.missed, e.false_positives) for e in plan.errors] == [(0, 0, 0)] * KEYFRAMES


def test_a_gif_of_some_frames_at_a_given_rate(work, tmp_path) -> None:
    out = tmp_path / "gif"
    code, output = _render(work, out, "--frames", "1:4", "--video", "gif", "--fps", "4", "--range", "30")
    assert code == 0, output
    assert sorted(p.name for p in (out / SCENE).iterdir()) == ["001.png", "002.png", "003.png"]
    with Image.open(out / f"{SCENE}.gif") as gif:
        assert gif.n_frames == 3
        assert gif.info["duration"] == 250
    assert "10 m" not in output  # (the scale bar is in the picture, not the output)


def test_compare_none_draws_the_prediction_alone(work, tmp_path) -> None:
    out = tmp_path / "pred"
    code, output = _render(work, out, "--compare", "none", "--video", "none", "--frames", ":1")
    assert code == 0, output
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == ["000.png"]
    assert np.asarray(Image.open(out / SCENE / "000.png")).shape[1] == -(-PANEL_PIXELS // 16) * 16


def test_the_range_view(work, tmp_path) -> None:
    out = tmp_path / "range"
    code, output = _render(work, out, "--view", "range", "--video", "none", "--frames", "3:")
    assert code == 0, output
    assert sorted(p.name for p in (out / SCENE).iterdir()) == ["range-003.png", "range-004.png"]
    image = np.asarray(Image.open(out / SCENE / "range-003.png"))
    assert image.shape[0] >= 6 * 128 and image.shape[1] == 2048  # 5 channels and the output, 128 x 2048 each
    assert image.std() > 10


def _nothing_written(out: Path) -> bool:
    return not out.exists() or not any(out.iterdir())


def test_bad_input_is_one_clear_line_and_nothing_is_written(work, tmp_path, monkeypatch) -> None:
    out = tmp_path / "out"
    code, output = cli("render", "--work", work, "--scene", "scene-9999", "--out", out)
    assert code == 2 and "no scene named 'scene-9999'" in output and _nothing_written(out)
    code, output = cli("render", "--work", work, "--scene", "scene-0916", "--out", out)
    assert code == 2 and "scene-0916 were never run here" in output and _nothing_written(out)
    code, output = _render(work, out, "--frames", "7:9")
    assert code == 2 and "--frames '7:9': selects no keyframe of scene-0103" in output and _nothing_written(out)
    code, output = _render(work, out, "--frames", "x")
    assert code == 2 and "give a:b" in output and _nothing_written(out)

    blocker = tmp_path / "a-file"
    blocker.write_text("")
    code, output = _render(work, blocker / "frames")
    assert code == 2 and f"{blocker} is a file, not a folder" in output
    code, output = _render(work, work)
    assert code == 2 and "is the work dir" in output

    # mp4 without the optional extra: the way to install it, before anything is written; by default GIF instead.
    monkeypatch.setitem(sys.modules, "imageio", None)
    code, output = _render(work, out, "--video", "mp4")
    assert code == 2 and "pip install -e '.[video]'" in output and _nothing_written(out)
    code, output = _render(work, out, "--frames", ":1")
    assert code == 0 and "writing GIF videos" in output and (out / f"{SCENE}.gif").is_file(), output
    monkeypatch.undo()
    out = tmp_path / "frames-after-gif"

    # A work dir whose stitch stage is not done.
    unfinished = tmp_path / "unfinished"
    shutil.copytree(work, unfinished)
    (unfinished / SCENE / "stitch.parquet").unlink()
    code, output = _render(unfinished, out)
    assert code == 2 and f"{SCENE}: stitch" in output and "lptpipe resume" in output and _nothing_written(out)
    assert len(output.strip().splitlines()) == 1


def test_a_failure_half_way_leaves_whole_files_only(work, tmp_path, monkeypatch) -> None:
    import lptpipe.render.frames as frames

    real = frames.render_frame

    def fail_at_3(frame, index, count, plan):
        if index == 3:
            raise RuntimeError("drawing failed")
        return real(frame, index, count, plan)

    monkeypatch.setattr(frames, "render_frame", fail_at_3)
    out = tmp_path / "half"
    with pytest.raises(RuntimeError, match="drawing failed"):
        _render(work, out, "--video", "gif")
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == ["000.png", "001.png", "002.png"]
    for name in ("000.png", "001.png", "002.png"):
        Image.open(out / SCENE / name).load()  # whole

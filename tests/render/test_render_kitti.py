"""`lptpipe render` and `lptpipe view` on SemanticKITTI: the oracle work dir of the synthetic valid sequence 08 of
kitti_root (40 scans at 10 Hz), drawn in KITTI's learning classes and colours; its test sequence 11 has no labels."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from conftest import cli
from PIL import Image

from lptpipe.commands.render import PANEL_PIXELS, Compare, compared_scenes, load_frames
from lptpipe.data.kitti import semantic_kitti_label_space
from lptpipe.data.kitti_dataset import KittiDataset
from lptpipe.errors import ConfigError
from lptpipe.label_space import ground_truth_labels, split_ground_truth
from lptpipe.render.bev import BevGrid, draw_order, rasterise
from lptpipe.render.compose import CAPTION_HEIGHT, GAP, TITLE_HEIGHT
from lptpipe.render.frames import class_legend, label_panel, prepare_scene
from lptpipe.render.labels import InstanceFold, panoptic_ground_truth, track_mask
from lptpipe.render.matching import match_instances
from lptpipe.render.palette import CLASS_COLOURS, KITTI_CLASS_COLOURS, VOID, class_colours

SEQUENCE = "08"
SCANS = 40
KITTI = semantic_kitti_label_space()
ROAD, CAR, PERSON, VEGETATION = 9, 1, 6, 15  # learning ids
GRID = BevGrid(50.0, 320)


@pytest.fixture(scope="module")
def work(kitti_oracle_work: Path) -> Path:
    return kitti_oracle_work


@pytest.fixture(scope="module")
def kitti(kitti_root: Path) -> KittiDataset:
    return KittiDataset(kitti_root)


@pytest.fixture(scope="module")
def frames(work, kitti) -> list:
    """Every scan of 08 as render loads it: the oracle's labels and the ground truth."""
    from lptpipe.workdir import iter_scene_labels

    labels = (frame_labels for _, frame_labels in iter_scene_labels(work, kitti, SEQUENCE))
    return load_frames(kitti.scene(SEQUENCE).keyframes, labels, True, KITTI, kitti.location / SEQUENCE)


def _render(work: Path, out: Path, *extra: object) -> tuple[int, str]:
    return cli("render", "--work", work, "--out", out, "--no-progress", *extra)


def _count(image: np.ndarray, colour) -> int:
    return int(np.count_nonzero((image == np.array(colour, dtype=np.uint8)).all(axis=-1)))


def test_the_kitti_palette_is_semantic_kittis_and_nuscenes_keeps_its_own() -> None:
    colours = class_colours(KITTI)
    assert colours.shape == (20, 3) and tuple(colours[0]) == VOID
    assert [tuple(int(v) for v in c) for c in colours[1:]] == [KITTI_CLASS_COLOURS[n] for n in KITTI.class_names[1:]]
    # semantic-kitti.yaml's color_map is BGR: car [245, 150, 100], road [255, 0, 255], vegetation [0, 175, 0].
    assert tuple(colours[CAR]) == (100, 150, 245) and tuple(colours[ROAD]) == (255, 0, 255)
    assert tuple(colours[VEGETATION]) == (0, 175, 0)
    assert class_colours() is CLASS_COLOURS
    legend = class_legend(KITTI)
    assert [name for name, _ in legend[:-1]] == ["void", "road", "parking", "sidewalk", "other-ground", "building",
                                                 "fence", "vegetation", "trunk", "terrain", "pole", "traffic-sign"]
    assert legend[1][1] == (255, 0, 255)


def test_kitti_things_are_drawn_over_its_stuff_in_its_colours() -> None:
    # One road point above one car point in the same pixel: KITTI's class 9 is stuff (nuScenes' would be a thing,
    # the trailer, drawn over the lower car).
    rows = cols = np.array([4, 4, 6], dtype=np.int32)
    labels = np.array([ROAD * 1000, CAR * 1000 + 7, VEGETATION * 1000])
    z = np.array([3.0, 0.0, 1.0])
    colours = np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3]], dtype=np.uint8)
    assert tuple(rasterise(rows, cols, colours, draw_order(labels, z, KITTI), 8, dot=1)[4, 4]) == (2, 2, 2)
    assert tuple(rasterise(rows, cols, colours, draw_order(labels, z), 8, dot=1)[4, 4]) == (1, 1, 1)
    # A panel: stuff in KITTI's colours, the car (a track) in the colour given it.
    xyz = np.array([[20.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 20.0, 0.0]], dtype=np.float32)
    panel = label_panel(xyz, labels, {CAR * 1000 + 7: (9, 9, 9)}, GRID, "kitti", KITTI)
    assert _count(panel.image, KITTI_CLASS_COLOURS["road"]) > 0
    assert _count(panel.image, KITTI_CLASS_COLOURS["vegetation"]) > 0
    assert _count(panel.image, (9, 9, 9)) > 0
    assert _count(panel.image, CLASS_COLOURS[ROAD]) == 0  # not nuScenes' trailer
    assert track_mask(labels, KITTI).tolist() == [False, True, False]


def test_ground_truth_is_class_times_1000_plus_instance_and_big_ids_are_renumbered_in_order() -> None:
    semantic = np.array([CAR, CAR, PERSON, ROAD, 0, PERSON])
    instance = np.array([3, 998, 12, 0, 0, 5])
    labels = ground_truth_labels(semantic, instance)
    assert panoptic_ground_truth(labels).tolist() == [1003, 1998, 6012, 9000, 0, 6005]
    assert not InstanceFold.of_scene([labels]).renumbers  # ids that fit are kept
    # KITTI's 16-bit ids: each class's instances of the scene numbered 1, 2, ... in the order of their ids.
    a = ground_truth_labels(np.array([CAR, CAR, ROAD, PERSON]), np.array([1500, 3, 0, 1500]))
    b = ground_truth_labels(np.array([CAR, PERSON, 0]), np.array([40000, 9, 0]))
    with pytest.raises(ValueError, match="over 999"):
        panoptic_ground_truth(a)
    fold = InstanceFold.of_scene([a, b], KITTI.class_names)
    assert fold.renumbers
    assert fold.panoptic(a).tolist() == [1002, 1001, 9000, 6002]
    assert fold.panoptic(b).tolist() == [1003, 6001, 0]
    with pytest.raises(ValueError, match="not of the scene"):
        fold.panoptic(ground_truth_labels(np.array([CAR]), np.array([7])))
    crowd = ground_truth_labels(np.full(1000, CAR), np.arange(1000, 2000))
    with pytest.raises(ValueError, match="1000 ground-truth instances of car in one scene"):
        InstanceFold.of_scene([crowd], KITTI.class_names)


def test_nuscenes_ground_truth_is_what_it_was(mini_scene) -> None:
    from lptpipe.taxonomy import load_taxonomy

    taxonomy = load_taxonomy()
    for scan in mini_scene.keyframes:
        before = taxonomy.general_label_to_challenge_label(scan.load_panoptic())
        after = panoptic_ground_truth(scan.load_ground_truth())
        assert after.dtype == before.dtype and np.array_equal(after, before)


def test_frames_hold_the_kitti_ground_truth_and_the_oracle_makes_no_tracking_error(frames, kitti) -> None:
    assert len(frames) == SCANS
    scan = kitti.scene(SEQUENCE).keyframes[5]
    semantic, instance = split_ground_truth(scan.load_ground_truth()[scan.load_points().valid])
    assert np.array_equal(frames[5].gt, semantic.astype(np.int64) * 1000 + instance)
    assert set(np.unique(frames[5].gt // 1000).tolist()) >= {CAR, ROAD, VEGETATION}
    plan = prepare_scene(SEQUENCE, frames, BevGrid(50.0, 64), compare=True, label_space=KITTI)
    # The oracle's tracks follow their objects: over 1000 matches in the 40 scans, and a handful of errors only
    # (a small instance it loses at 256 x 4096, and the switch where it comes back).
    matches = sum(len(match_instances(f.pred, f.gt, KITTI).matched_gt) for f in frames)
    errors = sum(e.switches + e.missed + e.false_positives for e in plan.errors)
    assert matches > 1000 and errors <= 5, (matches, errors)
    assert sum(e.wrong_class_points for e in plan.errors) < 0.01 * sum(e.scored_points for e in plan.errors)
    assert plan.gt_colours and plan.label_space is KITTI
    assert all(label // 1000 <= KITTI.last_thing for label in plan.gt_colours)  # tracks of things only


def test_bev_against_the_ground_truth_at_10_hz(work, tmp_path) -> None:
    out = tmp_path / "bev"
    code, output = _render(work, out, "--scene", "8", "--frames", "0:3", "--video", "gif")  # "8" is sequence 08
    assert code == 0, output
    assert sorted(p.name for p in (out / SEQUENCE).iterdir()) == ["000.png", "001.png", "002.png"]
    with Image.open(out / f"{SEQUENCE}.gif") as gif:
        assert gif.n_frames == 3
        assert gif.info["duration"] == 100  # KITTI's 10 Hz by default, not nuScenes' 2
    image = np.asarray(Image.open(out / SEQUENCE / "000.png").convert("RGB"))
    assert image.shape[1] == -(-(3 * PANEL_PIXELS + 2 * GAP) // 16) * 16  # ground truth, prediction, errors
    top = TITLE_HEIGHT + CAPTION_HEIGHT
    truth = image[top : top + PANEL_PIXELS, :PANEL_PIXELS]
    assert _count(truth, KITTI_CLASS_COLOURS["road"]) > 1000 and _count(truth, CLASS_COLOURS[ROAD]) == 0
    legend = image[top + PANEL_PIXELS + 6 :]
    for name, colour in class_legend(KITTI):
        if colour is not None:
            assert _count(legend, colour) >= 100, name  # its swatch, 12 x 12
    assert _count(legend, CLASS_COLOURS[11]) == 0  # nuScenes' driveable_surface
    assert f"rendered 3 frame(s) of 1 scene(s) into {out}" in output


def test_compare_none_and_the_range_view(work, tmp_path) -> None:
    out = tmp_path / "pred"
    code, output = _render(work, out, "--scene", SEQUENCE, "--compare", "none", "--frames", "1:3", "--video", "none")
    assert code == 0, output
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == ["001.png", "002.png"]
    image = np.asarray(Image.open(out / SEQUENCE / "001.png").convert("RGB"))
    assert image.shape[1] == -(-PANEL_PIXELS // 16) * 16
    assert _count(image, KITTI_CLASS_COLOURS["road"]) > 1000

    out = tmp_path / "range"
    code, output = _render(work, out, "--scene", SEQUENCE, "--view", "range", "--frames", "38:", "--video", "none")
    assert code == 0, output
    assert sorted(p.name for p in (out / SEQUENCE).iterdir()) == ["range-038.png", "range-039.png"]
    image = np.asarray(Image.open(out / SEQUENCE / "range-039.png").convert("RGB"))
    assert image.shape[1] == 4096 and image.shape[0] >= 6 * 256  # 5 channels and the output, 256 x 4096 each
    panoptic = image[-256:]
    assert _count(panoptic, KITTI_CLASS_COLOURS["road"]) > 1000 and _count(panoptic, CLASS_COLOURS[ROAD]) == 0


def test_compare_gt_is_refused_for_the_unlabelled_test_sequence(kitti) -> None:
    assert compared_scenes(kitti, ["08", "11"], None) == {"08": True, "11": False}  # by default: where it can
    assert compared_scenes(kitti, ["08", "11"], Compare.none) == {"08": False, "11": False}
    assert compared_scenes(kitti, ["08"], Compare.gt) == {"08": True}
    with pytest.raises(ConfigError) as refused:
        compared_scenes(kitti, ["08", "11"], Compare.gt)
    message = str(refused.value)
    assert "--compare gt: sequence 11 of" in message and "has no labels" in message and "--compare none" in message


def test_bad_sequences_are_refused_in_one_line(work, tmp_path) -> None:
    out = tmp_path / "out"
    code, output = _render(work, out, "--scene", "11")
    assert code == 2 and "scene(s) 11 were never run here (it holds 08)" in output and not out.exists()
    code, output = _render(work, out, "--scene", "42")
    assert code == 2 and "no sequence 42" in output and not out.exists()


@pytest.mark.skipif(importlib.util.find_spec("rerun") is None, reason="rerun-sdk (the viewer extra) is not installed")
def test_the_recording_of_a_kitti_sequence(work, kitti, tmp_path) -> None:
    from rerun.chunk import RrdReader

    out = tmp_path / "08.rrd"
    code, output = cli("view", "--work", work, "--scene", "8", "--out", out)
    assert code == 0, output
    assert f"{SCANS} keyframes, prediction and ground truth" in output
    entities: dict[str, list] = {}
    for chunk in RrdReader(out).store().stream():
        entities.setdefault(chunk.entity_path, []).append(chunk)
    assert "/world/ground_truth/points" in entities and "/world/ground_truth/boxes" not in entities
    (context,) = [c.to_record_batch().column("AnnotationContext:context").to_pylist()[0][0]
                  for c in entities["/world"] if "AnnotationContext:context" in c.to_record_batch().schema.names]
    infos = [entry["class_description"]["info"] for entry in context]
    assert [i["label"] for i in infos] == list(KITTI.class_names)
    rgb = [((i["color"] >> 24) & 255, (i["color"] >> 16) & 255, (i["color"] >> 8) & 255) for i in infos]
    assert rgb == [tuple(int(v) for v in c) for c in class_colours(KITTI)]
    k = 3
    scan = kitti.scene(SEQUENCE).keyframes[k]
    semantic, instance = split_ground_truth(scan.load_ground_truth()[scan.load_points().valid])
    found = {}
    for chunk in entities["/world/ground_truth/points"]:
        batch = chunk.to_record_batch()
        for keyframe, classes, ids in zip(batch.column("keyframe").to_pylist(),
                                          batch.column("Points3D:class_ids").to_pylist(),
                                          batch.column("Points3D:keypoint_ids").to_pylist(), strict=True):
            found[keyframe] = (classes, ids)
    assert sorted(found) == list(range(SCANS))
    assert found[k][0] == semantic.tolist() and found[k][1] == instance.tolist()

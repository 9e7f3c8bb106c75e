"""Unit-level equivalence with the official scorer: the devkit's PanopticEval and PanopticTrackingEval
fed the same seeded label arrays, frame by frame, exactly as NuScenesPanopticEval feeds them, against
lptpipe's metric classes. Every number of both result dicts must agree to 1e-9."""

from __future__ import annotations

import math
import types
import warnings

import numpy as np
import pytest
from conftest import assert_same_as_devkit

from lptpipe.errors import ConfigError
from lptpipe.evaluation.evaluate import PanopticEvaluator
from lptpipe.evaluation.frame import segment_frame
from lptpipe.taxonomy import load_taxonomy

devkit_seg = pytest.importorskip("nuscenes.eval.panoptic.panoptic_seg_evaluator")
devkit_track = pytest.importorskip("nuscenes.eval.panoptic.panoptic_track_evaluator")
devkit_eval = pytest.importorskip("nuscenes.eval.panoptic.evaluate")
devkit_utils = pytest.importorskip("nuscenes.eval.panoptic.utils")

G2C = load_taxonomy().general_to_challenge.astype(np.int64)
THING_GENERAL = [2, 3, 4, 6, 9, 12, 14, 15, 16, 17, 18, 21, 22, 23]   # scored thing classes
IGNORED_THING_GENERAL = [1, 5, 7, 8, 10, 11, 13, 19, 20]              # things that map to ignore
STUFF_GENERAL = [24, 25, 26, 27, 28, 30]
IGNORED_STUFF_GENERAL = [29, 31]
THING_CHALLENGE = list(range(1, 11))
STUFF_CHALLENGE = list(range(11, 17))


# ------------------------------------------------------------------------------------------------
# Seeded scenes: ground truth and a perturbed prediction for each frame


def _sizes_near_threshold(rng: np.random.Generator, min_points: int) -> int:
    return int(rng.integers(min_points - 2, min_points + 3))


def make_scene(rng: np.random.Generator, n_frames: int, min_points: int = 15) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(pred uint16, gt uint16)] for one scene, with every kind of perturbation mixed in."""
    n_objects = int(rng.integers(6, 14))
    objects = []
    for k in range(n_objects):
        general = int(rng.choice(THING_GENERAL if rng.random() < 0.85 else IGNORED_THING_GENERAL))
        small = rng.random() < 0.4
        objects.append({
            "general": general,
            "gt_id": k + 1,
            "pred_class": int(G2C[general]) if G2C[general] else int(rng.choice(THING_CHALLENGE)),
            "pred_id": int(rng.integers(1, 30)),          # may collide: merges
            "small": small,
            "base": int(rng.integers(40, 260)),
            "behaviour": rng.choice(["keep", "switch", "lost", "split", "class", "partial", "void_id", "flicker"]),
            "switch_at": int(rng.integers(1, max(n_frames, 2))),
        })
    frames = []
    for t in range(n_frames):
        gt_parts, pred_parts = [], []
        for ob in objects:
            if rng.random() < 0.1:
                continue  # absent in this frame
            n = _sizes_near_threshold(rng, min_points) if ob["small"] else int(ob["base"] + rng.integers(-20, 21))
            gt_parts.append(np.full(n, ob["general"] * 1000 + ob["gt_id"]))
            pid, pcls = ob["pred_id"], ob["pred_class"]
            b = ob["behaviour"]
            pred = np.full(n, pcls * 1000 + pid)
            if b == "switch" and t >= ob["switch_at"]:
                pred[:] = pcls * 1000 + pid + 100
            elif b == "lost" and t == ob["switch_at"]:
                pred[:] = int(rng.choice([0, 11000, 15000]))
            elif b == "split":
                cut = int(n * rng.uniform(0.3, 0.7))
                pred[:cut] = pcls * 1000 + pid + 200
            elif b == "class":
                wrong = int(rng.choice([c for c in THING_CHALLENGE if c != pcls]))
                pred[: int(n * rng.uniform(0.2, 0.8))] = wrong * 1000 + pid
            elif b == "partial":
                pred[: int(n * rng.uniform(0.3, 0.6))] = int(rng.choice([0, 13000]))
            elif b == "void_id":
                pred[:] = int(rng.integers(1, 999))  # class 0 with an id: a void label that is not 0
            elif b == "flicker":
                pred[:] = pcls * 1000 + pid + (300 if t % 2 else 0)
            pred_parts.append(pred)
        # Stuff, mostly right; some points of every stuff class predicted as another stuff class or void.
        for general in STUFF_GENERAL:
            if rng.random() < 0.15:
                continue
            n = int(rng.integers(100, 500))
            gt_parts.append(np.full(n, general * 1000))
            pred = np.full(n, G2C[general] * 1000)
            noise = rng.random(n) < rng.uniform(0.0, 0.6)
            # Stuff with an id (against the format, but the devkit scores it as a segment of its own).
            pred[noise] = rng.choice([0, 13007, *[c * 1000 for c in STUFF_CHALLENGE]], size=int(noise.sum()))
            pred_parts.append(pred)
        # Ignored ground truth (noise, static.other, ego) with predictions on it: never FP.
        n = int(rng.integers(50, 200))
        gt_parts.append(rng.choice([0, *(g * 1000 for g in IGNORED_STUFF_GENERAL)], size=n))
        pred_parts.append(rng.choice([0, 4005, 7001, 12000, 16000], size=n))
        # Spurious small and large thing predictions on stuff points.
        for _ in range(int(rng.integers(0, 4))):
            n = _sizes_near_threshold(rng, min_points) if rng.random() < 0.5 else int(rng.integers(30, 80))
            gt_parts.append(np.full(n, int(rng.choice(STUFF_GENERAL)) * 1000))
            pred_parts.append(np.full(n, int(rng.choice(THING_CHALLENGE)) * 1000 + int(rng.integers(500, 999))))
        gt = np.concatenate(gt_parts).astype(np.uint16)
        pred = np.concatenate(pred_parts).astype(np.uint16)
        order = rng.permutation(gt.shape[0])
        frames.append((pred[order], gt[order]))
    return frames


# ------------------------------------------------------------------------------------------------
# Both evaluators on the same frames


def _class_names_and_groups() -> tuple[dict[int, str], list[str], list[str]]:
    """The devkit's own class names and thing / stuff lists, taken from its mapper code."""
    ns = types.SimpleNamespace(ignore_class={"name": "ignore", "index": 0})
    coarse = devkit_utils.LidarsegClassMapper.get_coarse2idx(ns)
    ns.get_coarse2idx = lambda: coarse
    things = devkit_utils.PanopticClassMapper.get_things(ns)
    stuff = devkit_utils.PanopticClassMapper.get_stuff(ns)
    return {i: n for n, i in coarse.items()}, list(things), list(stuff)


def devkit_tracker(scenes: list[tuple[str, list]], min_points: int):
    """The devkit's PanopticTrackingEval, fed scene by scene with (previous, current) frame pairs like evaluate.py."""
    trk = devkit_track.PanopticTrackingEval(n_classes=17, min_stuff_cls_id=11, ignore=[0], min_points=min_points)
    for name, frames in scenes:
        pred_sem, pred_inst, label_sem, label_inst = [None], [None], [None], [None]
        for pred, gt in frames:
            label_sem.append(G2C[gt // 1000])
            label_sem = label_sem[-2:]
            label_inst.append(gt)
            label_inst = label_inst[-2:]
            pred_sem.append(pred // 1000)
            pred_sem = pred_sem[-2:]
            pred_inst.append(pred)
            pred_inst = pred_inst[-2:]
            trk.add_batch(name, pred_sem, pred_inst, label_sem, label_inst)
    return trk


def devkit_result(scenes: list[tuple[str, list]], task: str, min_points: int) -> dict:
    """What NuScenesPanopticEval.evaluate() writes, from the devkit's evaluators fed like evaluate.py does."""
    id2name, things, stuff = _class_names_and_groups()
    wrapper = devkit_eval.NuScenesPanopticEval.__new__(devkit_eval.NuScenesPanopticEval)
    wrapper.id2name, wrapper.things, wrapper.stuff = id2name, things, stuff
    seg = devkit_seg.PanopticEval(n_classes=17, ignore=[0], min_points=min_points)
    for _, frames in scenes:
        for pred, gt in frames:
            seg.addBatch(pred // 1000, pred, G2C[gt // 1000], gt)
    pq, sq, rq, all_pq, all_sq, all_rq = seg.getPQ()
    miou, all_iou = seg.getSemIoU()
    out = {"segmentation": wrapper.wrap_result_segmentation(pq, sq, rq, miou, all_pq, all_sq, all_rq, all_iou)}
    if task != "tracking":
        return out
    trk = devkit_tracker(scenes, min_points)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        pat, mean_pq, mean_tq = trk.get_pat()
        ptq, all_ptq, sptq, all_sptq = trk.get_ptq()
        miou, all_iou = trk.getSemIoU()
        lstq, s_assoc = trk.get_lstq()
        motsa, smotsa, motsp = trk.get_motsa()
    out["tracking"] = wrapper.wrap_result_mopt(
        pat=pat, mean_pq=mean_pq, mean_tq=mean_tq, mean_ptq=ptq, class_all_ptq=all_ptq, mean_sptq=sptq,
        class_all_sptq=all_sptq, mean_iou=miou, class_all_iou=all_iou, lstq=lstq, s_assoc=s_assoc,
        mean_motsa=motsa, mean_s_motsa=smotsa, mean_motsp=motsp)
    return out


def ours_evaluator(scenes: list[tuple[str, list]], task: str, min_points: int) -> PanopticEvaluator:
    ev = PanopticEvaluator(task, min_points)
    for name, frames in scenes:
        for pred, gt in frames:
            ev.add(name, segment_frame(pred, gt, G2C))
    return ev


def ours_result(scenes: list[tuple[str, list]], task: str, min_points: int) -> dict:
    return ours_evaluator(scenes, task, min_points).result()


def _scenes(seed: int, n_scenes: int, n_frames: int, min_points: int = 15) -> list[tuple[str, list]]:
    rng = np.random.default_rng(seed)
    return [(f"scene-{seed:02d}{i:02d}", make_scene(rng, n_frames, min_points)) for i in range(n_scenes)]


# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_tracking_metrics_equal_devkit_on_seeded_scenes(seed: int) -> None:
    scenes = _scenes(seed, n_scenes=4, n_frames=8)
    theirs = devkit_result(scenes, "tracking", 15)
    ours = ours_result(scenes, "tracking", 15)
    assert assert_same_as_devkit(ours, theirs) == 5 + 17 * 4 + 12 + 17 * 3
    # The data exercise what they are meant to: switches, tracks, and float32 IoU differences.
    trk = ours["tracking"]["all"]
    assert 0 < trk["PTQ"] < 1 and trk["sPTQ"] >= trk["PTQ"] and 0 < trk["TQ"] < 1 and 0 < trk["LSTQ"] < 1


@pytest.mark.parametrize("min_points", [0, 14, 15, 16, 30])
def test_min_points_thresholds_equal_devkit(min_points: int) -> None:
    scenes = _scenes(10 + min_points, n_scenes=2, n_frames=6, min_points=max(min_points, 3))
    assert_same_as_devkit(ours_result(scenes, "tracking", min_points), devkit_result(scenes, "tracking", min_points))


def test_segmentation_task_equal_devkit_and_has_no_tracking() -> None:
    scenes = _scenes(7, n_scenes=3, n_frames=4)
    ours = ours_result(scenes, "segmentation", 15)
    assert list(ours) == ["segmentation"]
    assert_same_as_devkit(ours, devkit_result(scenes, "segmentation", 15))


def test_same_ids_in_other_scenes_are_unrelated() -> None:
    """Scene B repeats scene A's predicted ids for other objects; IDS and TQ must not link them."""
    rng = np.random.default_rng(5)
    a = make_scene(rng, 5)
    b = make_scene(rng, 5)
    scenes = [("scene-a", a), ("scene-b", b)]
    ours = ours_result(scenes, "tracking", 15)
    assert_same_as_devkit(ours, devkit_result(scenes, "tracking", 15))
    merged = ours_result([("scene-a", a + b)], "tracking", 15)
    assert merged["tracking"]["all"]["TQ"] != ours["tracking"]["all"]["TQ"]


def test_edge_frames_equal_devkit() -> None:
    """All-void predictions, a frame whose ground truth is all ignored, empty-vs-full frames."""
    rng = np.random.default_rng(11)
    frames = make_scene(rng, 6)
    pred0, gt0 = frames[0]
    frames[1] = (np.zeros_like(frames[1][0]), frames[1][1])                       # all void prediction
    frames[2] = (frames[2][0], np.full_like(frames[2][1], 29000))                # all ground truth ignored
    frames[3] = (np.full_like(frames[3][0], 4007), frames[3][1])                  # one giant car everywhere
    scenes = [("scene-e", frames), ("scene-f", [(np.zeros_like(pred0), gt0)])]
    assert_same_as_devkit(ours_result(scenes, "tracking", 15), devkit_result(scenes, "tracking", 15))


def test_no_thing_ground_truth_gives_nan_where_devkit_fails() -> None:
    """Only stuff in the ground truth: S_assoc, LSTQ, MOTSA... are NaN in the devkit; its TQ raises."""
    rng = np.random.default_rng(3)
    frames = []
    for _ in range(3):
        gt = rng.choice([24000, 26000, 30000, 0], size=800).astype(np.uint16)
        pred = np.where(rng.random(800) < 0.8, G2C[gt // 1000] * 1000, 4003).astype(np.uint16)
        frames.append((pred, gt))
    scenes = [("scene-s", frames)]
    ours = ours_result(scenes, "tracking", 15)
    trk = ours["tracking"]["all"]
    for key in ("TQ", "PAT", "LSTQ", "S_assoc", "MOTSA", "sMOTSA", "MOTSP"):
        assert math.isnan(trk[key]), key
    assert trk["PQ"] > 0 and trk["PTQ"] > 0
    assert ours_evaluator(scenes, "tracking", 15).tq_by_class() == {}
    dev = devkit_tracker(scenes, 15)
    with pytest.raises(ZeroDivisionError):
        dev.get_pat()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ptq, _, sptq, _ = dev.get_ptq()
        lstq, s_assoc = dev.get_lstq()
    assert math.isnan(lstq) and math.isnan(s_assoc)
    assert abs(trk["PTQ"] - ptq) < 1e-12 and abs(trk["sPTQ"] - sptq) < 1e-12


def test_accumulators_are_bit_identical() -> None:
    """The tracking PQ accumulates float32 np.sum per frame and class; ours must be bit-identical."""
    scenes = _scenes(4, n_scenes=3, n_frames=8)
    ours = PanopticEvaluator("tracking", 15)
    dev = devkit_track.PanopticTrackingEval(n_classes=17, min_stuff_cls_id=11, ignore=[0], min_points=15)
    dev_seg = devkit_seg.PanopticEval(n_classes=17, ignore=[0], min_points=15)
    for name, frames in scenes:
        ps, pi, ls, li = [None], [None], [None], [None]
        for pred, gt in frames:
            ours.add(name, segment_frame(pred, gt, G2C))
            dev_seg.addBatch(pred // 1000, pred, G2C[gt // 1000], gt)
            ls = [*ls, G2C[gt // 1000]][-2:]
            li = [*li, gt][-2:]
            ps = [*ps, pred // 1000][-2:]
            pi = [*pi, pred][-2:]
            dev.add_batch(name, ps, pi, ls, li)
    q = ours.panoptic_tracking.quality
    np.testing.assert_array_equal(q.iou_sum, dev.pan_iou)
    np.testing.assert_array_equal(q.tp, dev.pan_tp)
    np.testing.assert_array_equal(q.fp, dev.pan_fp)
    np.testing.assert_array_equal(q.fn, dev.pan_fn)
    np.testing.assert_array_equal(ours.panoptic_tracking.ids, dev.pan_ids)
    np.testing.assert_array_equal(ours.panoptic_tracking.soft_ids, dev.pan_soft_ids)
    np.testing.assert_array_equal(ours.semantic.confusion, dev.px_iou_conf_matrix[:, :] * (np.arange(17) > 0))
    assert dev.pan_ids[1:11].sum() > 0
    # The segmentation evaluator's float64 sums are reproduced bit for bit too, and they do differ
    # from the float32 ones: the two PQs of the devkit's output are not the same number.
    np.testing.assert_array_equal(ours.panoptic.iou_sum, dev_seg.pan_iou)
    assert not np.array_equal(ours.panoptic.iou_sum, q.iou_sum)


# ------------------------------------------------------------------------------------------------
# The TQ breakdown by class (not a devkit output; checked against the devkit's own TQ per class)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tq_by_class_equals_devkit_tq_of_each_class(seed: int) -> None:
    scenes = _scenes(seed, n_scenes=4, n_frames=8)
    ours = ours_evaluator(scenes, "tracking", 15)
    by_class = ours.tq_by_class()
    trk = devkit_tracker(scenes, 15)
    names = load_taxonomy().challenge_names
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        assert by_class["all"]["TQ"] == pytest.approx(float(trk.get_pat()[2]), abs=1e-12)
        seen = 0
        for cl in THING_CHALLENGE:
            entries = [ids for seq in trk.sequences for ids in trk.instance_gts[seq][cl].values()]
            if not entries:
                assert names[cl] not in by_class
                continue
            seen += 1
            q = by_class[names[cl]]
            # The devkit's TQ over this class's tracks only: its get_pat loops over self.include.
            trk.include = np.array([cl])
            assert q["TQ"] == pytest.approx(float(trk.get_pat()[2]), abs=1e-12), names[cl]
            assert q["tracks"] == len(entries)
            assert q["frames"] == sum(len(ids) for ids in entries)
            # The devkit writes 1 for a frame without a match.
            assert q["matched"] == sum(int(np.sum(np.asarray(ids) != 1)) for ids in entries)
            assert 0 <= q["recall"] <= 1
    assert seen >= 5
    assert sum(by_class[n]["tracks"] for n in by_class if n != "all") == by_class["all"]["tracks"]


def test_tq_by_class_hand_computed_case() -> None:
    """A car matched as A, A, B, nothing, B and a pedestrian never matched, computed by hand."""
    car, ped = 17 * 1000 + 1, 2 * 1000 + 2          # general vehicle.car, human.pedestrian.adult
    frames = []
    for t, pred_car in enumerate([4001, 4001, 4002, 0, 4002]):
        gt = np.array([car] * 40 + [ped] * 20 + [24000] * 100, dtype=np.uint16)
        pred = np.array([pred_car] * 40 + [11000] * 20 + [11000] * 100, dtype=np.uint16)
        if t == 3:
            pred[:40] = 11000  # the car's points predicted as driveable surface: no match
        frames.append((pred, gt))
    scenes = [("scene-h", frames)]
    by_class = ours_evaluator(scenes, "tracking", 15).tq_by_class()
    q = by_class["car"]
    assert (q["tracks"], q["frames"], q["matched"], q["recall"]) == (1, 5, 4, 0.8)
    # AQ = (2^2 / 5 + 2^2 / 5) / 5 = 0.32; switches A->B, B->nothing, nothing->B: IS = 1 - 3/4.
    assert q["TQ"] == pytest.approx(np.sqrt(0.32 * 0.25))
    # Perfectly associated: AQ = (4/5)^2, switches only at the lost frame and after it: IS = 1 - 2/4.
    assert q["TQ_perfect_association"] == pytest.approx(np.sqrt(0.64 * 0.5))
    p = by_class["pedestrian"]
    assert (p["tracks"], p["frames"], p["matched"], p["TQ"], p["TQ_perfect_association"]) == (1, 5, 0, 0.0, 0.0)
    assert by_class["all"]["TQ"] == pytest.approx(np.sqrt(0.08) / 2)
    assert by_class["all"]["TQ"] == pytest.approx(ours_result(scenes, "tracking", 15)["tracking"]["all"]["TQ"])
    assert by_class["all"]["TQ"] == pytest.approx(float(devkit_tracker(scenes, 15).get_pat()[2]))
    assert set(by_class) == {"all", "car", "pedestrian"}


def test_tq_by_class_needs_task_tracking() -> None:
    ev = ours_evaluator(_scenes(3, n_scenes=1, n_frames=2), "segmentation", 15)
    with pytest.raises(ConfigError, match="tracking"):
        ev.tq_by_class()


def test_scores_read_between_adds_count_every_frame_added() -> None:
    """The track table is built once per set of frames: reading TQ, then adding scenes, reads them too."""
    scenes = _scenes(5, n_scenes=3, n_frames=6)
    growing = PanopticEvaluator("tracking", 15)
    for i, (name, frames) in enumerate(scenes):
        for pred, gt in frames:
            growing.add(name, segment_frame(pred, gt, G2C))
        assert growing.result() == ours_result(scenes[: i + 1], "tracking", 15)
        assert growing.tq_by_class() == ours_evaluator(scenes[: i + 1], "tracking", 15).tq_by_class()


def test_tracks_first_matched_to_void_add_in_the_devkit_order() -> None:
    """The devkit files a ground truth matched (IoU > 0.5) to the void segment among the matched tracks of the frame
    where it first appears; the order of TQ's sum follows, and with it the last bit of TQ and PAT."""
    car, road = 17, 24  # general classes: vehicle.car -> car (4), flat.driveable_surface -> 11
    assert G2C[car] == 4 and G2C[road] == 11
    for seed in range(20):
        rng = np.random.default_rng(seed)
        scenes = []
        for s in range(2):
            frames = []
            for t in range(8):
                void_k = 10 if t == 0 else (int(rng.integers(1, 11)) if rng.random() < 0.5 else -1)
                gt_parts, pred_parts = [(road * 1000, 2000)], [(11000, 2000)]
                for k in range(1, 11):
                    size = int(rng.integers(20, 60))
                    gt_parts.append((car * 1000 + k, size))
                    if k == void_k:
                        pred_parts.append((0, size))  # the void segment covers this car
                    elif rng.random() < 0.2 or (t == 0 and rng.random() < 0.5):
                        pred_parts.append((11000, size))  # lost in the road
                    else:
                        pred_parts.append((4000 + k + 100 * int(rng.integers(0, 4)), size))
                gt, pred = (np.repeat([lab for lab, _ in parts], [n for _, n in parts]).astype(np.uint16)
                            for parts in (gt_parts, pred_parts))
                frames.append((pred, gt))
            scenes.append((f"scene-v{s}", frames))
        assert_same_as_devkit(ours_result(scenes, "tracking", 15), devkit_result(scenes, "tracking", 15))

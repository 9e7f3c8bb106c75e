"""End-to-end equivalence with the official scorer on the synthetic mini dataset.

Submission folders are made from the ground truth with seeded perturbations, written as the
challenge wants them, and scored twice: by nuscenes-devkit's NuScenesPanopticEval(...).evaluate()
(its tracking-result.json) and by lptpipe.evaluation.evaluate reading the same folder. Every number
must agree to 1e-9, keys and their order included.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_same_as_devkit

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.errors import DatasetError
from lptpipe.evaluation import PredictionError, SubmissionFolder, evaluate
from lptpipe.taxonomy import load_taxonomy

devkit_eval = pytest.importorskip("nuscenes.eval.panoptic.evaluate")
devkit_nuscenes = pytest.importorskip("nuscenes.nuscenes")

SPLIT = "mini_val"
TAX = load_taxonomy()
THINGS = np.arange(1, 11)
STUFF = np.arange(11, 17)

# (lidar token, ground truth as stored, the perfect challenge-label prediction), per scene, in order.
Scenes = list[list[tuple[str, np.ndarray, np.ndarray]]]
Perturb = Callable[[Scenes, np.random.Generator], dict[str, np.ndarray]]


@pytest.fixture(scope="module")
def scenes(mini_reader) -> Scenes:
    out = []
    for name in mini_reader.split_scene_names(SPLIT):
        frames = []
        for scan in mini_reader.scene(name).keyframes:
            gt = scan.load_panoptic()
            frames.append((scan.token, gt, TAX.general_label_to_challenge_label(gt)))
        out.append(frames)
    return out


@pytest.fixture(scope="module")
def nusc(mini_root):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return devkit_nuscenes.NuScenes(version="v1.0-mini", dataroot=str(mini_root), verbose=False)


# ------------------------------------------------------------------------------------------------
# Prediction sets made from the ground truth


def _thing_ids(label: np.ndarray) -> np.ndarray:
    cls = label // 1000
    return np.unique(label[(cls >= 1) & (cls <= 10)])


def perfect(scenes: Scenes, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {tok: p.copy() for frames in scenes for tok, _, p in frames}


def class_noise(scenes: Scenes, rng: np.random.Generator) -> dict[str, np.ndarray]:
    out = {}
    for frames in scenes:
        for tok, _, p in frames:
            p = p.astype(np.int64)
            hit = rng.random(p.shape[0]) < 0.08
            cls = rng.integers(0, 17, size=int(hit.sum()))
            ids = np.where((cls >= 1) & (cls <= 10), p[hit] % 1000 + (p[hit] % 1000 == 0), 0)
            p[hit] = cls * 1000 + ids
            out[tok] = p.astype(np.uint16)
    return out


def split_and_merge(scenes: Scenes, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Half of the thing instances split in two (a fresh id on a random share), pairs of the same class merged."""
    out = {}
    for frames in scenes:
        labels = np.unique(np.concatenate([_thing_ids(p) for _, _, p in frames]))
        split = {int(lab): float(rng.uniform(0.2, 0.6)) for lab in labels if rng.random() < 0.5}
        merge = {}
        for c in THINGS:
            same = [int(lab) for lab in labels if lab // 1000 == c and int(lab) not in split]
            for a, b in zip(same[0::2], same[1::2], strict=False):
                merge[b] = a
        for tok, _, p in frames:
            q = p.astype(np.int64)
            for lab, share in split.items():
                idx = np.flatnonzero(p == lab)
                q[idx[rng.random(idx.shape[0]) < share]] = lab + 500
            for lab, into in merge.items():
                q[p == lab] = into
            out[tok] = q.astype(np.uint16)
    return out


def id_switches(scenes: Scenes, rng: np.random.Generator) -> dict[str, np.ndarray]:
    out = {}
    for frames in scenes:
        labels = np.unique(np.concatenate([_thing_ids(p) for _, _, p in frames]))
        switch_at = {int(lab): int(rng.integers(1, len(frames))) for lab in labels if rng.random() < 0.6}
        for t, (tok, _, p) in enumerate(frames):
            q = p.astype(np.int64)
            for lab, at in switch_at.items():
                if t >= at:
                    q[p == lab] = lab + 300 + 100 * (t % 2 if lab % 3 == 0 else 0)  # some flicker
            out[tok] = q.astype(np.uint16)
    return out


def track_lost_and_regained(scenes: Scenes, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Each thing track present in 3+ frames disappears (void, or another class) in one middle frame."""
    out = perfect(scenes, rng)
    for frames in scenes:
        present: dict[int, list[int]] = {}
        for t, (_, _, p) in enumerate(frames):
            for lab in _thing_ids(p):
                present.setdefault(int(lab), []).append(t)
        for lab, ts in present.items():
            if len(ts) >= 3:
                t = ts[int(rng.integers(1, len(ts) - 1))]
                tok, _, p = frames[t]
                out[tok][p == lab] = 0 if lab % 2 else 11000
    return out


def dropped_frames(scenes: Scenes, rng: np.random.Generator) -> dict[str, np.ndarray]:
    out = perfect(scenes, rng)
    for frames in scenes:
        tok = frames[int(rng.integers(1, len(frames) - 1))][0]
        out[tok][:] = 0
    return out


def random_labels(scenes: Scenes, rng: np.random.Generator) -> dict[str, np.ndarray]:
    out = {}
    for frames in scenes:
        for tok, _, p in frames:
            cls = rng.integers(0, 17, size=p.shape[0])
            ids = np.where((cls >= 1) & (cls <= 10), rng.integers(1, 6, size=p.shape[0]), 0)
            out[tok] = (cls * 1000 + ids).astype(np.uint16)
    return out


def all_void(scenes: Scenes, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {tok: np.zeros_like(p) for frames in scenes for tok, _, p in frames}


def on_ignored_points(scenes: Scenes, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Perfect, plus things and stuff predicted where the ground truth is ignored: no FP, no union."""
    out = perfect(scenes, rng)
    for frames in scenes:
        for tok, gt, _ in frames:
            ignored = np.flatnonzero(TAX.to_challenge(gt) == 0)
            choice = rng.choice(np.array([4001, 7002, 10999, 13000, 16000]), size=ignored.shape[0])
            out[tok][ignored] = choice
    return out


def small_pieces(scenes: Scenes, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Pieces of 14, 15 and 16 points cut off instances and stuff under fresh thing ids."""
    out = perfect(scenes, rng)
    for frames in scenes:
        for tok, _, p in frames:
            q = out[tok]
            fresh = 700
            for lab in [*_thing_ids(p), *(int(c) * 1000 for c in STUFF)]:
                idx = np.flatnonzero(p == lab)
                size = int(rng.choice([14, 15, 16]))
                if idx.shape[0] < 2 * size + 1:
                    continue
                cls = lab // 1000 if lab // 1000 <= 10 else int(rng.integers(1, 11))
                q[rng.choice(idx, size=size, replace=False)] = cls * 1000 + fresh
                fresh += 1
    return out


PREDICTION_SETS: dict[str, Perturb] = {
    "perfect": perfect,
    "class_noise": class_noise,
    "split_and_merge": split_and_merge,
    "id_switches": id_switches,
    "track_lost_and_regained": track_lost_and_regained,
    "dropped_frames": dropped_frames,
    "random_labels": random_labels,
    "all_void": all_void,
    "on_ignored_points": on_ignored_points,
    "small_pieces": small_pieces,
}


# ------------------------------------------------------------------------------------------------


def write_submission(root: Path, preds: dict[str, np.ndarray], task: str = "tracking") -> Path:
    folder = root / "panoptic" / SPLIT
    folder.mkdir(parents=True)
    for tok, labels in preds.items():
        np.savez_compressed(folder / f"{tok}_panoptic.npz", data=labels)
    (root / SPLIT).mkdir()
    meta = {"task": task, "use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
            "use_external": False}
    (root / SPLIT / "submission.json").write_text(json.dumps({"meta": meta}))
    return root


def devkit_scores(nusc, results: Path, out_dir: Path, task: str, min_inst_points: int) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        devkit_eval.NuScenesPanopticEval(nusc, results_folder=str(results), eval_set=SPLIT, task=task,
                                         min_inst_points=min_inst_points, out_dir=str(out_dir)).evaluate()
    return json.loads((out_dir / f"{task}-result.json").read_text())


def _score_both(nusc, mini_reader, tmp_path: Path, preds: dict, task: str = "tracking", min_points: int = 15):
    results = write_submission(tmp_path / "results", preds, task)
    theirs = devkit_scores(nusc, results, tmp_path / "devkit", task, min_points)
    ours = evaluate(mini_reader, SPLIT, SubmissionFolder(results, SPLIT), task=task, min_inst_points=min_points)
    # Written and read back as JSON, like the devkit's file (NaN included).
    return json.loads(json.dumps(ours)), theirs


@pytest.mark.parametrize("name", list(PREDICTION_SETS))
def test_tracking_result_equals_devkit(name: str, scenes, nusc, mini_reader, tmp_path: Path) -> None:
    preds = PREDICTION_SETS[name](scenes, np.random.default_rng(sorted(PREDICTION_SETS).index(name)))
    ours, theirs = _score_both(nusc, mini_reader, tmp_path, preds)
    assert assert_same_as_devkit(ours, theirs) == 5 + 17 * 4 + 12 + 17 * 3


def test_perfect_prediction_scores_one_where_defined(scenes, nusc, mini_reader, tmp_path: Path) -> None:
    ours, _ = _score_both(nusc, mini_reader, tmp_path, perfect(scenes, np.random.default_rng(0)))
    trk = ours["tracking"]["all"]
    assert trk["PTQ"] == pytest.approx(1.0) and trk["TQ"] == pytest.approx(1.0)
    assert trk["LSTQ"] == pytest.approx(math.sqrt(trk["mIoU"]))
    present = [c for c in TAX.challenge_names[1:] if ours["segmentation"][c]["IoU"] > 0]
    assert ours["segmentation"]["all"]["PQ"] == pytest.approx(len(present) / 16)


def test_segmentation_task_equals_devkit(scenes, nusc, mini_reader, tmp_path: Path) -> None:
    preds = split_and_merge(scenes, np.random.default_rng(3))
    ours, theirs = _score_both(nusc, mini_reader, tmp_path, preds, task="segmentation")
    assert list(ours) == ["segmentation"]
    assert_same_as_devkit(ours, theirs)


def test_min_inst_points_around_ground_truth_sizes(scenes, nusc, mini_reader, tmp_path: Path) -> None:
    """Thresholds set on, just under and just over the size of a real ground-truth instance."""
    sizes = []
    for frames in scenes:
        for _, _, p in frames:
            _, counts = np.unique(p[(p // 1000 >= 1) & (p // 1000 <= 10)], return_counts=True)
            sizes += counts.tolist()
    size = int(np.median(sizes))
    preds = small_pieces(scenes, np.random.default_rng(9))
    for k, min_points in enumerate((size - 1, size, size + 1)):
        ours, theirs = _score_both(nusc, mini_reader, tmp_path / str(k), preds, min_points=min_points)
        assert_same_as_devkit(ours, theirs)


def test_a_split_the_dataset_does_not_fully_hold_is_refused(mini_reader) -> None:
    with pytest.raises(DatasetError, match=r"split val has 150 scenes; 146 of them are not in version v1\.0-mini"):
        evaluate(mini_reader, "val", lambda token: np.zeros(1, np.uint16))
    with pytest.raises(DatasetError, match="unknown split 'nope'"):
        evaluate(mini_reader, "nope", lambda token: np.zeros(1, np.uint16))


def test_no_panoptic_ground_truth_is_refused(broken_copy) -> None:
    root = broken_copy()
    (root / "v1.0-mini" / "panoptic.json").unlink()
    with pytest.raises(DatasetError, match="no panoptic ground truth"):
        evaluate(NuScenesReader(root, "v1.0-mini"), SPLIT, lambda token: np.zeros(1, np.uint16))


def test_a_bad_prediction_names_its_keyframe(scenes, mini_reader) -> None:
    preds = perfect(scenes, np.random.default_rng(0))
    bad_token = scenes[1][2][0]
    preds[bad_token] = preds[bad_token][:-1]
    with pytest.raises(PredictionError, match=f"prediction for keyframe {bad_token}: .* labels for a keyframe of"):
        evaluate(mini_reader, SPLIT, preds.__getitem__)

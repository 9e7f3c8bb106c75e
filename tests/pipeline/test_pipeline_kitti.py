"""The pipeline on a SemanticKITTI root: run, rerun, resume, eval and submit, as on nuScenes, on the synthetic world's
valid sequence 08 (lptpipe synth --format kitti)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import cli, stage_file_digests

from lptpipe.data.kitti_dataset import KittiDataset
from lptpipe.evaluation.kitti_scores import score_sequences
from lptpipe.label_space import split_ground_truth
from lptpipe.pipeline.manifest import SceneManifest


def _truth(dataset: KittiDataset):
    """The ground truth as a prediction, its instance ids made unique across classes as a submission's are."""

    def frames(name: str):
        for index, scan in enumerate(dataset.scene(name).keyframes):
            semantic, instance = split_ground_truth(scan.load_ground_truth())
            yield index, semantic, np.where(instance > 0, semantic.astype(np.uint32) << 16 | instance, 0)

    return frames


def _metrics(work: Path, *args: object) -> dict:
    out = work.parent / f"metrics-{len(list(work.parent.glob('metrics-*')))}.json"
    code, output = cli("eval", "--work", work, "--out", out, "--no-progress", *args)
    assert code == 0, output
    return json.loads(out.read_text())


def test_the_oracle_on_the_valid_split_reaches_the_goal(kitti_root, kitti_oracle_work):
    every_tube = _metrics(kitti_oracle_work, "--min-inst-points", 0)
    assert every_tube["LSTQ"] >= 0.95, every_tube
    assert every_tube["S_cls"] >= 0.98
    assert every_tube["meta"] == {"sequences": ["08"], "min_inst_points": 0,
                                  "label_map": str(KittiDataset(kitti_root).label_map.source)}
    # With the benchmark's filter (> 50 points of a tube in a scan) even the ground truth scores below 1: a tube's
    # scans under the filter leave its ground truth but not its prediction. The oracle is measured against that.
    benchmark = _metrics(kitti_oracle_work)
    assert benchmark["meta"]["min_inst_points"] == 50
    dataset = KittiDataset(kitti_root)
    ceiling = score_sequences(dataset, ["08"], _truth(dataset), min_points=50)
    assert ceiling.s_cls == 1.0 and ceiling.lstq < 0.9
    assert benchmark["LSTQ"] >= 0.97 * ceiling.lstq, (benchmark["LSTQ"], ceiling.lstq)
    assert benchmark["S_cls"] == every_tube["S_cls"]  # the filter is for instances only
    assert benchmark["iou"]["road"] > 0.99 and benchmark["iou"]["pole"] is None  # the world has no poles
    assert set(benchmark["assoc"]) == {"car", "bicycle", "motorcycle", "truck", "other-vehicle", "person",
                                       "bicyclist", "motorcyclist"}


def test_the_run_records_the_format_and_the_sensor_geometry(kitti_root, kitti_oracle_work):
    config = json.loads((kitti_oracle_work / "run.json").read_text())["config"]
    assert config["format"] == "kitti" and config["version"] == "" and config["scenes"] == ["08"]
    project = SceneManifest.load(kitti_oracle_work / "08", "08").get("project").params
    assert (project["height"], project["width"], project["fov_up_deg"]) == (256, 4096, 3.2778)
    code, output = cli("status", "--work", kitti_oracle_work)
    assert code == 0 and "08" in output, output


def test_a_second_run_and_a_resume_give_the_same_bytes(kitti_root, kitti_oracle_work, tmp_path):
    reference = stage_file_digests(kitti_oracle_work)
    assert set(reference) == {f"08/{s}.parquet" for s in
                              ("accumulate", "project", "infer", "backproject", "segregate", "stitch")}
    # The format is told from the folders; "8" names sequence 08.
    again = tmp_path / "again"
    code, output = cli("run", "--data", kitti_root, "--scene", "8", "--work", again, "--backend", "oracle", "--quiet")
    assert code == 0, output
    assert stage_file_digests(again) == reference
    (again / "08" / "backproject.parquet").unlink()
    code, output = cli("resume", "--work", again, "--quiet")
    assert code == 0, output
    # backproject again, with the same bytes, so the stages after it are up to date (fingerprints hash contents)
    assert "1 stage run(s), 5 up to date" in output, output
    assert stage_file_digests(again) == reference


def test_submit_writes_the_benchmark_layout_and_scores_as_the_work_dir(kitti_root, kitti_oracle_work, tmp_path):
    out = tmp_path / "submission"
    code, output = cli("submit", "--work", kitti_oracle_work, "--split", "valid", "--out", out)
    assert code == 0, output
    files = sorted(p.name for p in (out / "sequences" / "08" / "predictions").iterdir())
    assert files == [f"{i:06d}.label" for i in range(40)]
    assert sorted(p.name for p in out.iterdir()) == ["sequences"]  # the staging folder is gone
    scored = tmp_path / "scored.json"
    code, output = cli("eval", "--results", out, "--data", kitti_root, "--out", scored, "--no-progress")
    assert code == 0, output
    from_work = _metrics(kitti_oracle_work)
    from_results = json.loads(scored.read_text())
    assert {k: v for k, v in from_results.items() if k != "meta"} == {k: v for k, v in from_work.items() if k != "meta"}
    code, output = cli("validate-submission", out, "--data", kitti_root, "--no-progress")
    assert code == 0 and "submission valid: 40 scans of 1 sequence(s) (valid" in output, output
    # A damaged prediction is named, and nothing is scored.
    victim = out / "sequences" / "08" / "predictions" / "000007.label"
    victim.write_bytes(victim.read_bytes()[:-4])
    code, output = cli("eval", "--results", out, "--data", kitti_root, "--out", tmp_path / "no.json")
    assert code == 2 and "000007.label" in output, output
    assert not (tmp_path / "no.json").exists()
    code, output = cli("validate-submission", out, "--data", kitti_root, "--no-progress")
    assert code == 1 and "000007.label" in output, output


def test_kitti_inputs_are_checked_before_anything_is_recorded(kitti_root, tmp_path):
    work = tmp_path / "work"
    code, output = cli("run", "--data", kitti_root, "--split", "valid", "--work", work, "--backend", "model")
    assert code == 2 and "semantic-kitti label space" in output and "--backend oracle" in output, output
    code, output = cli("run", "--data", kitti_root, "--version", "v1.0-mini", "--split", "valid", "--work", work,
                       "--backend", "oracle")
    assert code == 2 and "no table versions" in output, output
    code, output = cli("run", "--data", kitti_root, "--scene", "09", "--work", work, "--backend", "oracle")
    assert code == 2 and "09" in output and "08" in output, output
    code, output = cli("run", "--data", kitti_root, "--split", "test", "--work", work, "--backend", "oracle")
    assert code == 2 and "labels" in output, output
    code, output = cli("run", "--data", kitti_root, "--split", "mini_val", "--work", work, "--backend", "oracle")
    assert code == 2 and "unknown split" in output, output
    assert not work.exists()


def test_a_work_dir_holds_one_dataset_format(kitti_root, kitti_oracle_work, mini_root, tmp_path):
    work = tmp_path / "work"
    shutil.copytree(kitti_oracle_work, work)
    code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--scene", "scene-0103", "--work", work,
                       "--backend", "oracle")
    assert code == 2 and "kitti dataset" in output and "another --work" in output, output


@pytest.mark.parametrize("edit", ["nuscenes", "bogus"])
def test_a_run_json_whose_format_disagrees_is_named(kitti_oracle_work, tmp_path, edit):
    work = tmp_path / "work"
    shutil.copytree(kitti_oracle_work, work)
    path = work / "run.json"
    data = json.loads(path.read_text())
    data["config"]["format"] = edit
    path.write_text(json.dumps(data))
    code, output = cli("status", "--work", work)
    if edit == "bogus":
        assert code == 2 and "run.json" in output and "'format' must be one of nuscenes, kitti" in output, output
    else:  # the stages cannot be fingerprinted, and status says why
        assert code == 1 and "a nuScenes dataset needs --version" in output, output

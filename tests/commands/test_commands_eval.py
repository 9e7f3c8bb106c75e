"""`lptpipe eval` on the synthetic mini dataset: output file, table, task rules, and problems listed at once."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from lptpipe import cli
from lptpipe.commands.eval import InvalidSubmissionError
from lptpipe.evaluation import SubmissionFolder, evaluate
from lptpipe.taxonomy import load_taxonomy

SPLIT = "mini_val"
TAX = load_taxonomy()


def _write(results, reader, task="tracking", *, shift_ids_from: int | None = 2):
    """A submission from the ground truth, with thing ids changed from keyframe `shift_ids_from` on."""
    folder = results / "panoptic" / SPLIT
    folder.mkdir(parents=True)
    tokens = []
    for name in reader.split_scene_names(SPLIT):
        for t, scan in enumerate(reader.scene(name).keyframes):
            pred = TAX.general_label_to_challenge_label(scan.load_panoptic()).astype(np.int64)
            things = (pred // 1000 >= 1) & (pred // 1000 <= 10)
            if shift_ids_from is not None and t >= shift_ids_from:
                pred[things] += 100
            np.savez_compressed(folder / f"{scan.token}_panoptic.npz", data=pred.astype(np.uint16))
            tokens.append(scan.token)
    (results / SPLIT).mkdir()
    meta = {"task": task, "use_camera": False, "use_lidar": True, "use_radar": False, "use_map": False,
            "use_external": False}
    (results / SPLIT / "submission.json").write_text(json.dumps({"meta": meta}))
    return tokens


def _args(mini_root, results, out, *extra):
    return ["eval", "--data", str(mini_root), "--version", "v1.0-mini", "--split", SPLIT, "--results", str(results),
            "--out", str(out), "--no-progress", *extra]


def test_eval_writes_the_metrics_and_prints_the_table(mini_root, mini_reader, tmp_path) -> None:
    results = tmp_path / "results"
    _write(results, mini_reader)
    out = tmp_path / "o" / "metrics.json"
    res = CliRunner().invoke(cli.app, _args(mini_root, results, out))
    assert res.exit_code == 0, res.output
    written = json.loads(out.read_text())
    expected = evaluate(mini_reader, SPLIT, SubmissionFolder(results, SPLIT), task="tracking")
    assert written == json.loads(json.dumps(expected))
    assert written["tracking"]["all"]["PTQ"] < 1.0  # the id change is an ID switch per track
    assert "PAT" in res.output and "vegetation" in res.output and str(out) in res.output

    # Beside it, TQ by class. Every thing is matched in every frame, so only association costs TQ here.
    breakdown = json.loads((tmp_path / "o" / "metrics.tq-by-class.json").read_text())
    assert breakdown["all"]["TQ"] == pytest.approx(written["tracking"]["all"]["TQ"], abs=1e-12)
    assert breakdown["all"]["tracks"] >= 10 and "car" in breakdown and "pedestrian" in breakdown
    for name, q in breakdown.items():
        assert q["matched"] == q["frames"] and q["recall"] == 1.0, name
        assert q["TQ_perfect_association"] == 1.0, name
    assert breakdown["all"]["TQ"] < 0.95
    assert "TQ by class" in res.output and "metrics.tq-by-class.json" in res.output


def test_min_inst_points_is_passed_on(mini_root, mini_reader, tmp_path) -> None:
    results = tmp_path / "results"
    _write(results, mini_reader)
    out = tmp_path / "m0.json"
    res = CliRunner().invoke(cli.app, _args(mini_root, results, out, "--min-inst-points", "0"))
    assert res.exit_code == 0, res.output
    expected = evaluate(mini_reader, SPLIT, SubmissionFolder(results, SPLIT), task="tracking", min_inst_points=0)
    assert json.loads(out.read_text()) == json.loads(json.dumps(expected))


def test_submission_json_decides_the_task(mini_root, mini_reader, tmp_path) -> None:
    results = tmp_path / "results"
    _write(results, mini_reader, task="segmentation")
    out = tmp_path / "seg.json"
    res = CliRunner().invoke(cli.app, _args(mini_root, results, out))
    assert res.exit_code == 0, res.output
    assert list(json.loads(out.read_text())) == ["segmentation"]
    assert not (tmp_path / "seg.tq-by-class.json").exists() and "TQ by class" not in res.output
    # Insisting on another task than submission.json names is an error, not a silent override.
    res = CliRunner().invoke(cli.app, _args(mini_root, results, tmp_path / "trk.json", "--task", "tracking"))
    assert isinstance(res.exception, InvalidSubmissionError)
    assert "submission.json" in str(res.exception) and "tracking" in str(res.exception)
    assert not (tmp_path / "trk.json").exists()


def test_every_problem_is_listed_before_scoring(mini_root, mini_reader, tmp_path, monkeypatch, capsys) -> None:
    results = tmp_path / "results"
    tokens = _write(results, mini_reader)
    folder = results / "panoptic" / SPLIT
    (folder / f"{tokens[0]}_panoptic.npz").unlink()
    np.savez_compressed(folder / f"{tokens[1]}_panoptic.npz", labels=np.zeros(3, np.uint16))
    np.savez_compressed(folder / f"{tokens[-1]}_panoptic.npz", data=np.zeros(7, np.uint16))
    out = tmp_path / "never.json"
    monkeypatch.setattr(sys, "argv", ["lptpipe", *_args(mini_root, results, out)])
    with pytest.raises(SystemExit) as exit_info:
        cli.main()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "3 problem(s) in 3 file(s)" in err
    for tok in (tokens[0], tokens[1], tokens[-1]):
        assert f"{tok}_panoptic.npz" in err
    assert "missing" in err and "'data'" in err and "7 labels" in err
    assert not out.exists()


def test_an_out_that_cannot_be_written_stops_before_scoring(mini_root, mini_reader, tmp_path, monkeypatch) -> None:
    import importlib

    import lptpipe.commands.eval as eval_command
    from lptpipe.errors import ConfigError

    results = tmp_path / "results"
    _write(results, mini_reader)
    scored = []
    monkeypatch.setattr(importlib.import_module("lptpipe.evaluation.evaluate"), "fed_evaluator",
                        lambda *a, **k: scored.append(1))
    folder = tmp_path / "outdir"
    folder.mkdir()
    (tmp_path / "afile").write_text("")
    for out, message in ((folder, "is a folder; give the metrics file to write"),
                         (tmp_path / "afile" / "m.json", "afile is a file, not a folder")):
        with pytest.raises(ConfigError, match=message):
            eval_command.eval_command(results=results, data=mini_root, version="v1.0-mini", split=SPLIT, out=out,
                                      progress=False)
    assert not scored and sorted(p.name for p in folder.iterdir()) == []


def test_help_explains_every_option() -> None:
    res = CliRunner().invoke(cli.app, ["eval", "--help"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    assert res.exit_code == 0
    for option in ("--data", "--version", "--split", "--results", "--task", "--min-inst-points", "--out",
                   "--progress"):
        assert option in res.output
    assert "submission.json" in res.output


def test_a_dataset_without_its_scans_is_scored_like_the_devkit_scores_it(mini_root, mini_reader, tmp_path) -> None:
    # The devkit reads labels only; a copy of the dataset with the labels and tables but no scan files.
    labels_only = tmp_path / "labels-only"
    labels_only.mkdir()
    for entry in mini_root.iterdir():
        if entry.name != "samples":
            (labels_only / entry.name).symlink_to(entry)
    results = tmp_path / "results"
    _write(results, mini_reader)
    full, partial = tmp_path / "full.json", tmp_path / "partial.json"
    for data, out in ((mini_root, full), (labels_only, partial)):
        res = CliRunner().invoke(cli.app, _args(data, results, out))
        assert res.exit_code == 0, res.output
    assert json.loads(partial.read_text()) == json.loads(full.read_text())

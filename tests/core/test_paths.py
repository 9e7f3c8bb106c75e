"""Every command that writes refuses, before any work, a target path that is a folder where a file goes or that
lies under a file, and an output folder among what the user cannot afford to lose (lptpipe/paths.py)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from conftest import cli

from lptpipe.errors import ConfigError
from lptpipe.paths import check_file_target, check_folder_target, check_not_precious


def test_the_checks_by_hand(tmp_path) -> None:
    blocker = tmp_path / "notes.txt"
    blocker.write_text("a file")
    folder = tmp_path / "folder"
    folder.mkdir()
    check_folder_target(folder, "--work")
    check_folder_target(folder / "new" / "deeper", "--work")
    check_file_target(folder / "new" / "m.json", "--out", "the metrics file")
    with pytest.raises(ConfigError, match=rf"^--work {blocker}: {blocker} is a file, not a folder$"):
        check_folder_target(blocker, "--work")
    with pytest.raises(ConfigError, match=rf"^--dir {blocker / 'a' / 'b'}: {blocker} is a file, not a folder$"):
        check_folder_target(blocker / "a" / "b", "--dir")
    with pytest.raises(ConfigError, match=rf"^--out {folder} is a folder; give the metrics file$"):
        check_file_target(folder, "--out", "the metrics file")
    with pytest.raises(ConfigError, match=rf"^--out {blocker / 'm.json'}: {blocker} is a file, not a folder$"):
        check_file_target(blocker / "m.json", "--out", "the metrics file")
    check_file_target(blocker, "--out", "the metrics file")  # an existing file is replaced, not refused


def test_commands_refuse_a_target_under_a_file_before_they_start(tmp_path, mini_root) -> None:
    blocker = tmp_path / "notes.txt"
    blocker.write_text("a file")
    under = blocker / "inside"
    code, out = cli("demo", "--dir", under, "--keyframes", "3")
    assert code == 2 and f"--dir {under}: {blocker} is a file, not a folder" in out, out
    assert "making a synthetic" not in out
    code, out = cli("train", "--data", mini_root, "--version", "v1.0-mini", "--split", "mini_train",
                    "--config", "efficientlpt-lite", "--out", under, "--iters", "1")
    assert code == 2 and f"--out {under}: {blocker} is a file, not a folder" in out, out
    assert blocker.read_text() == "a file"


# What the user cannot afford to lose (check_not_precious) -----------------------------------------------------------


@pytest.fixture
def precious(tmp_path, monkeypatch) -> tuple[Path, Path, Path]:
    """(home, dataset root, work dir) under tmp_path, home as HOME; the work dir holds the recorded settings of a run
    of the dataset (no stage outputs: submit refuses a bad --out before it looks at them)."""
    from lptpipe.pipeline.run_config import RunSettings, record_settings

    home, data, work = (tmp_path.resolve() / name for name in ("home", "nuscenes", "work"))
    for folder in (home, data / "samples", work):
        folder.mkdir(parents=True)
    monkeypatch.setenv("HOME", str(home))
    record_settings(work, RunSettings(dataroot=str(data), version="v1.0-mini", scenes=("scene-0103",)))
    return home, data, work


def test_check_not_precious_by_hand(precious, tmp_path) -> None:
    home, data, work = precious
    effect = "a submission replaces its split's folders there whole"
    for path in (tmp_path / "results", work.parent / "work-results", home / "results", data.parent):
        check_not_precious(path, "--out", dataset_root=data, work_dir=work, effect=effect)
    (tmp_path / "link").symlink_to(work)
    refused = [
        (Path("/"), "is the root folder"),
        (home, "is your home folder"),
        (data, "is the dataset root"),
        (data / "samples" / "new", f"lies inside the dataset root {data}"),
        (work, "is the work dir"),
        (work / "results", f"lies inside the work dir {work}"),
        (tmp_path / "link" / "results", f"lies inside the work dir {work}"),
        (work / ".." / "work", "is the work dir"),
    ]
    for path, reason in refused:
        with pytest.raises(ConfigError) as caught:
            check_not_precious(path, "--out", dataset_root=data, work_dir=work, effect=effect)
        resolved = Path(os.path.realpath(path))
        shown = "" if resolved == Path(os.path.abspath(path)) else f" (that is {resolved})"
        assert str(caught.value) == f"--out {path}{shown}: {reason}, and {effect}; give --out a folder of its own"


def test_submit_refuses_an_out_among_what_cannot_be_lost(precious, tmp_path) -> None:
    home, data, work = precious
    (tmp_path / "link").symlink_to(data)
    before = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
    for out, reason in [
        (Path("/"), "is the root folder"),
        (home, "is your home folder"),
        (data, "is the dataset root"),
        (data / "samples", f"lies inside the dataset root {data}"),
        (tmp_path / "link" / "results", f"lies inside the dataset root {data}"),
        (work, "is the work dir"),
        (work / "results", f"lies inside the work dir {work}"),
    ]:
        code, output = cli("submit", "--work", work, "--split", "mini_val", "--out", out)
        assert code == 2 and output.strip().count("\n") == 0 and "Traceback" not in output, output
        assert output.startswith(f"error: --out {out}") and f": {reason}, and a submission replaces its split's " \
            "folders there whole; give --out a folder of its own" in output, output
    assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == before
    # A results folder beside the work dir is an ordinary --out: submit goes on to read the dataset (none here).
    # That a submit writes one there: tests/pipeline/test_pipeline_e2e.py, test_submit_and_eval_refuse_stale_labels.
    code, output = cli("submit", "--work", work, "--split", "mini_val", "--out", tmp_path / "results")
    assert code == 2 and "table folder of version v1.0-mini not found" in output and "--out" not in output, output


def test_run_refuses_a_work_dir_inside_the_dataset(broken_copy) -> None:
    root = broken_copy().resolve()
    for work, reason in [(root, "is the dataset root"), (root / "work", f"lies inside the dataset root {root}"),
                         (root / "samples" / ".." / "runs" / "w", f"lies inside the dataset root {root}")]:
        before = sorted(root.rglob("*"))
        code, output = cli("run", "--data", root, "--version", "v1.0-mini", "--scene", "scene-0103", "--work",
                           work, "--backend", "oracle", "--quiet")
        assert code == 2 and output.strip().count("\n") == 0 and "Traceback" not in output, output
        assert output.startswith(f"error: --work {work}: {reason}, and a run writes its intermediates and "
                                 "manifests there; give --work a folder of its own"), output
        assert sorted(root.rglob("*")) == before

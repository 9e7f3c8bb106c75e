"""Every command that writes refuses, before any work, a target path that is a folder where a file goes or that
lies under a file (lptpipe/paths.py)."""

from __future__ import annotations

import pytest
from conftest import cli

from lptpipe.errors import ConfigError
from lptpipe.paths import check_file_target, check_folder_target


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

"""`--threads` of run and resume: recorded in run.json, read back by resume, overridden by resume --threads."""

from __future__ import annotations

import json

from conftest import cli


def test_run_records_threads_and_resume_reads_them(mini_root, tmp_path):
    work = tmp_path / "work"
    code, out = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--work", work, "--scene", "scene-0103",
                    "--backend", "oracle", "--threads", 1, "--quiet")
    assert code == 0, out
    assert json.loads((work / "run.json").read_text())["config"]["threads"] == 1
    assert "1 worker(s) x 1 thread(s) on " in out
    code, out = cli("resume", "--work", work, "--quiet")
    assert code == 0 and "0 stage run(s)" in out and "1 worker(s) x 1 thread(s) on " in out, out
    # resume --threads is for that resume only, as --jobs is
    code, out = cli("resume", "--work", work, "--threads", 2, "--quiet")
    assert code == 0 and "1 worker(s) x 2 thread(s) on " in out, out
    assert json.loads((work / "run.json").read_text())["config"]["threads"] == 1
    code, out = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--work", work, "--scene", "scene-0103",
                    "--threads", 0)
    assert code == 2 and "--threads" in out, out

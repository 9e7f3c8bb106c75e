"""Write failures through the command line: a read-only folder, a parent that cannot be made, a full disk, a quota.

Each ends in one line naming the path and the cause ("error: <path>: cannot write: No space left on device"), with
the command's exit code for errors, no traceback, and what was computed before byte-identical afterwards. Inside
`run`/`resume` a scene or stage that cannot write is one line of the summary (exit 1).

Read-only folders are read-only bind mounts and full disks tiny tmpfs mounts (chmod does not stop root, as CI runs):
they need root and a kernel that lets it mount, and the tests skip, saying why, where it cannot.

Also: progress bars only on a terminal or with --progress, never with --quiet.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import io
import json
import os
import pty
import re
import select
import shutil
import struct
import subprocess
import sys
import termios
import traceback
from collections.abc import Iterator
from pathlib import Path
from unittest import mock

import pytest
from conftest import cli
from typer.testing import CliRunner

from lptpipe.cli import app, main

SPLIT = "mini_val"
READ_ONLY = "Read-only file system"
FULL = "No space left on device"
BAR = re.compile(r"\d+%\|")  # what a tqdm bar draws, e.g. " 50%|█████     | 1/2"


def lptpipe(*args: object) -> tuple[int, str]:
    """(exit code, stderr) of the `lptpipe` entry point, lptpipe.cli.main, run with ARGS in this process (which has
    imported torch and compiled the numba code already); an exception it lets through is what Python prints."""
    err = io.StringIO()
    with mock.patch.object(sys, "argv", ["lptpipe", *map(str, args)]), contextlib.redirect_stderr(err), \
            contextlib.redirect_stdout(io.StringIO()):
        try:
            main()
            code = 0
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else int(e.code is not None)
        except BaseException:
            err.write(traceback.format_exc())
            code = 1
    return code, err.getvalue()


def lptpipe_process(*args: object) -> tuple[int, str]:
    """(exit code, stderr) of `python -m lptpipe.cli ARGS`: a process of its own, as a user starts it."""
    done = subprocess.run([sys.executable, "-m", "lptpipe.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=300)
    return done.returncode, done.stderr


def assert_one_line(code: int, err: str, expected_code: int, line: str) -> None:
    assert code == expected_code, err
    assert "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == line, err


def snapshot(folder: Path, pattern: str = "*") -> dict[str, bytes]:
    """Every file under `folder` matching `pattern`, by relative path: to check that nothing changed."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob(pattern)) if p.is_file()}


class Mounts:
    """Read-only bind mounts and small tmpfs mounts under a test's tmp dir, all unmounted by the fixture."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.mounted: list[Path] = []

    def _mount(self, what: str, *args: object) -> None:
        done = subprocess.run(["mount", *map(str, args)], capture_output=True, text=True)
        if done.returncode != 0:
            pytest.skip(f"cannot mount {what} here: {done.stderr.strip() or done.returncode}")

    def read_only(self, source: Path) -> Path:
        """`source` seen read-only: at a new path, or in place where `source` is under the test's tmp dir."""
        target = source if source.is_relative_to(self.root) else self._new_dir("ro")
        self._mount("a read-only bind mount", "--bind", source, target)
        self.mounted.append(target)
        self._mount("a read-only bind mount", "-o", "remount,bind,ro", target)
        return target

    def full(self, content: Path | None = None, free: int = 16 * 1024) -> Path:
        """A tmpfs holding a copy of `content` (as its entry of the same name) with about `free` bytes left."""
        target = self._new_dir("tmpfs")
        self._mount("a tmpfs", "-t", "tmpfs", "-o", "size=64m", "tmpfs", target)
        self.mounted.append(target)
        if content is not None:
            shutil.copytree(content, target / content.name)
        stat = os.statvfs(target)
        used = (stat.f_blocks - stat.f_bfree) * stat.f_frsize
        self._mount("a tmpfs", "-o", f"remount,size={max(used + free, 4096)}", target)  # size 0: no limit
        return target

    def _new_dir(self, kind: str) -> Path:
        path = self.root / f"{kind}-{len(self.mounted)}"
        path.mkdir()
        return path

    def unmount_all(self) -> None:
        for path in reversed(self.mounted):
            if subprocess.run(["umount", str(path)], capture_output=True).returncode != 0:
                subprocess.run(["umount", "-l", str(path)], capture_output=True)
        self.mounted.clear()


@pytest.fixture
def mounts(tmp_path: Path) -> Iterator[Mounts]:
    if os.geteuid() != 0:
        pytest.skip("cannot mount a tmpfs or a read-only bind mount here: the tests are not run as root")
    made = Mounts(tmp_path)
    try:
        yield made
    finally:
        made.unmount_all()


@pytest.fixture(scope="module")
def finished_work(mini_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished oracle run of mini_val (its two scenes, the least a submission or a score takes)."""
    work = tmp_path_factory.mktemp("write-failures") / "work"
    code, out = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--work", work, "--split", SPLIT,
                    "--backend", "oracle", "--quiet")
    assert code == 0, out
    return work


@pytest.fixture(scope="module")
def earlier_submission(finished_work: Path) -> Path:
    results = finished_work.parent / "results"
    code, out = cli("submit", "--work", finished_work, "--split", SPLIT, "--out", results)
    assert code == 0, out
    return results


@pytest.fixture
def work_copy(finished_work: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(finished_work, tmp_path / "work"))


# --------------------------------------------------------------------------------------------
# run, resume


def test_run_into_a_read_only_folder_is_one_line(mini_root, mounts, tmp_path) -> None:
    read_only = mounts.read_only(tmp_path)
    code, err = lptpipe("run", "--data", mini_root, "--version", "v1.0-mini", "--work", read_only / "work",
                        "--scene", "scene-0103", "--backend", "oracle", "--quiet")
    assert_one_line(code, err, 2, f"error: {read_only / 'work'}: cannot write: {READ_ONLY}")


def test_run_and_resume_on_a_read_only_work_dir_change_nothing(mini_root, work_copy, mounts) -> None:
    before = snapshot(work_copy)
    mounts.read_only(work_copy)
    code, err = lptpipe("run", "--data", mini_root, "--version", "v1.0-mini", "--work", work_copy, "--split", SPLIT,
                        "--backend", "oracle", "--quiet")
    assert_one_line(code, err, 2, f"error: {work_copy / 'run.json'}: cannot write: {READ_ONLY}")
    # resume writes no run.json: each scene is a failure of the summary, one line each, no traceback pasted.
    code, err = lptpipe("resume", "--work", work_copy, "--quiet")
    assert code == 1 and "Traceback" not in err, err
    for scene in ("scene-0103", "scene-0916"):
        assert f"  {scene}  (scene): {work_copy / scene / 'lptpipe.lock'}: cannot write: {READ_ONLY}" in err, err
    # The counts, the workers and threads, "failures:" and one line per scene.
    assert "2 scene(s) with failures" in err and len(err.strip().splitlines()) == 5, err
    mounts.unmount_all()
    assert snapshot(work_copy) == before


def test_resume_with_one_scene_folder_made_read_only(work_copy, mounts) -> None:
    before = snapshot(work_copy)
    mounts.read_only(work_copy / "scene-0103")
    code, err = lptpipe("resume", "--work", work_copy, "--quiet")
    assert code == 1 and "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert lines[-2:] == ["failures:", f"  scene-0103  (scene): {work_copy / 'scene-0103' / 'lptpipe.lock'}: "
                                       f"cannot write: {READ_ONLY}"], err
    assert "6 up to date" in lines[0] and "1 scene(s) with failures" in lines[0], err
    mounts.unmount_all()
    assert snapshot(work_copy) == before


def test_a_stage_that_fills_the_disk_fails_in_the_summary_and_keeps_the_earlier_outputs(mini_root, finished_work,
                                                                                         mounts) -> None:
    full = mounts.full(finished_work, free=32 * 1024)
    work = full / finished_work.name
    outputs = snapshot(work, "*.parquet")
    code, err = lptpipe("run", "--data", mini_root, "--version", "v1.0-mini", "--work", work, "--split", SPLIT,
                        "--backend", "oracle", "--from", "backproject", "--quiet")
    assert code == 1 and "Traceback" not in err, err
    failed = re.findall(rf"^  (scene-\d+)  (\w+): (\S+): cannot write: {FULL} \[not run: [a-z, ]+\]$", err, re.M)
    assert [scene for scene, _, _ in failed] == ["scene-0103", "scene-0916"], err
    for scene, stage, path in failed:
        assert path == str(work / scene / f"{stage}.parquet"), err  # the output, not its temporary file
        record = json.loads((work / scene / "manifest.json").read_text())["stages"][stage]
        assert record["status"] == "failed" and "Traceback" in record["traceback"], record  # kept for a developer
    assert "traceback in" not in err, err  # a full disk needs none
    assert snapshot(work, "*.parquet") == outputs and not list(work.rglob("*.tmp")), err


# --------------------------------------------------------------------------------------------
# submit


def test_submit_to_a_full_disk_keeps_the_earlier_submission(finished_work, earlier_submission, mounts) -> None:
    before = snapshot(earlier_submission)
    out = mounts.full(earlier_submission, free=8 * 1024) / earlier_submission.name
    code, err = lptpipe("submit", "--work", finished_work, "--split", SPLIT, "--out", out, "--quiet")
    assert_one_line(code, err, 2, f"error: {out}: cannot write: {FULL}")
    assert snapshot(out) == before and sorted(p.name for p in out.iterdir()) == ["mini_val", "panoptic"]


def test_submit_to_a_read_only_folder_keeps_the_earlier_submission(finished_work, earlier_submission, mounts,
                                                                   tmp_path) -> None:
    out = Path(shutil.copytree(earlier_submission, tmp_path / "results"))
    before = snapshot(out)
    mounts.read_only(out)
    code, err = lptpipe("submit", "--work", finished_work, "--split", SPLIT, "--out", out, "--quiet")
    assert_one_line(code, err, 2, f"error: {out}: cannot write: {READ_ONLY}")
    mounts.unmount_all()
    assert snapshot(out) == before


def test_submit_where_its_folder_cannot_be_made(finished_work, mounts, tmp_path) -> None:
    (tmp_path / "ro").mkdir()
    read_only = mounts.read_only(tmp_path / "ro")
    code, err = lptpipe("submit", "--work", finished_work, "--split", SPLIT, "--out", read_only / "new" / "results")
    assert_one_line(code, err, 2, f"error: {read_only / 'new'}: cannot write: {READ_ONLY}")


# --------------------------------------------------------------------------------------------
# eval --out


def _eval(mini_root: Path, results: Path, out: Path, *extra: object) -> list[str]:
    return ["eval", "--data", str(mini_root), "--version", "v1.0-mini", "--split", SPLIT, "--results", str(results),
            "--out", str(out), *map(str, extra)]


def test_eval_out_where_its_folder_cannot_be_made(mini_root, earlier_submission, mounts, tmp_path) -> None:
    (tmp_path / "ro").mkdir()
    read_only = mounts.read_only(tmp_path / "ro")
    code, err = lptpipe_process(*_eval(mini_root, earlier_submission, read_only / "metrics" / "m.json"))
    assert_one_line(code, err, 2, f"error: {read_only / 'metrics'}: cannot write: {READ_ONLY}")


def test_eval_out_on_a_full_disk(mini_root, earlier_submission, mounts) -> None:
    full = mounts.full(free=4096)  # less than the metrics file
    code, err = lptpipe(*_eval(mini_root, earlier_submission, full / "m.json"))
    assert_one_line(code, err, 2, f"error: {full / 'm.json'}: cannot write: {FULL}")
    assert list(full.iterdir()) == []  # no temporary file left


def test_a_quota_is_one_line_too(mini_root, earlier_submission, tmp_path, monkeypatch) -> None:
    # No quota can be set up here; the OSError a quota gives, raised where the metrics file is renamed into place.
    from lptpipe import atomic

    def over_quota(tmp: Path, final: Path) -> None:
        raise OSError(errno.EDQUOT, os.strerror(errno.EDQUOT))

    monkeypatch.setattr(atomic, "commit_file", over_quota)
    code, err = lptpipe(*_eval(mini_root, earlier_submission, tmp_path / "m.json"))
    assert_one_line(code, err, 2, f"error: {tmp_path / 'm.json'}: cannot write: Disk quota exceeded")
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------
# train, synth


def test_train_out_where_its_folder_cannot_be_made(mini_root, mounts, tmp_path) -> None:
    (tmp_path / "ro").mkdir()
    read_only = mounts.read_only(tmp_path / "ro")
    code, err = lptpipe("train", "--out", read_only / "runs" / "a", "--data", mini_root, "--version", "v1.0-mini",
                        "--split", "mini_train", "--config", "efficientlpt-lite", "--iters", "1", "--quiet")
    assert_one_line(code, err, 2, f"error: {read_only / 'runs'}: cannot write: {READ_ONLY}")


def test_train_on_a_full_disk_names_the_checkpoint_and_leaves_no_temporary(mini_root, mounts) -> None:
    full = mounts.full(free=1024 * 1024)  # room for run.json and the log, not for a 16.8 MB checkpoint
    code, err = lptpipe("train", "--out", full / "run", "--data", mini_root, "--version", "v1.0-mini",
                        "--split", "mini_train", "--config", "efficientlpt-lite", "--iters", "1", "--quiet")
    last = err.strip().splitlines()[-1]  # after the line that reports the normalisation statistics
    assert code == 2 and "Traceback" not in err and err.count("error:") == 1, err
    assert last.startswith(f"error: {full / 'run' / 'checkpoints'}/") and FULL in last, err
    assert not [p for p in (full / "run").rglob("*") if ".tmp" in p.name]


def test_synth_into_a_read_only_folder_or_a_full_disk(mounts, tmp_path) -> None:
    (tmp_path / "ro").mkdir()
    read_only = mounts.read_only(tmp_path / "ro")
    code, err = lptpipe("synth", "--out", read_only / "data", "--keyframes", "1", "--scenes", "1", "--quiet")
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"error: {read_only}: ") and READ_ONLY in err, err
    full = mounts.full(free=128 * 1024)
    code, err = lptpipe("synth", "--out", full / "data", "--keyframes", "1", "--scenes", "1", "--quiet")
    assert code == 2 and "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"error: {full / 'data'}: ") and FULL in err, err
    assert list(full.iterdir()) == []  # the half-made dataset is gone


# --------------------------------------------------------------------------------------------
# progress bars: on a terminal, or with --progress; never with --quiet


def test_no_bar_without_a_terminal_one_with_progress_none_with_quiet(mini_root, earlier_submission, work_copy,
                                                                     tmp_path) -> None:
    runner = CliRunner()
    commands = {
        "eval": _eval(mini_root, earlier_submission, tmp_path / "m.json"),
        "resume": ["resume", "--work", str(work_copy)],
        "validate-submission": ["validate-submission", str(earlier_submission), "--data", str(mini_root),
                                "--version", "v1.0-mini", "--split", SPLIT],
    }
    for name, args in commands.items():
        for extra, bar in (([], False), (["--progress"], True), (["--no-progress"], False),
                           (["--progress", "--quiet"], False)):
            result = runner.invoke(app, [*args, *extra])
            assert result.exit_code == 0, (name, extra, result.output)
            assert bool(BAR.search(result.stderr)) == bar, (name, extra, result.stderr)


def test_a_bar_by_default_on_a_terminal(mini_root, earlier_submission, tmp_path) -> None:
    def stderr_on_a_terminal(*extra: str) -> str:
        leader, follower = pty.openpty()
        fcntl.ioctl(follower, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 120, 0, 0))  # tqdm draws nothing in 0 columns
        with subprocess.Popen([sys.executable, "-m", "lptpipe.cli",
                               *_eval(mini_root, earlier_submission, tmp_path / "m.json"), *extra],
                              stdout=subprocess.DEVNULL, stderr=follower) as process:
            os.close(follower)
            chunks = []
            while True:
                ready, _, _ = select.select([leader], [], [], 120)
                try:
                    chunk = os.read(leader, 65536) if ready else b""
                except OSError:  # EIO: the child closed the terminal
                    chunk = b""
                if not chunk:
                    break
                chunks.append(chunk)
            os.close(leader)
        assert process.returncode == 0, b"".join(chunks)
        return b"".join(chunks).decode(errors="replace")

    assert BAR.search(stderr_on_a_terminal())
    assert not BAR.search(stderr_on_a_terminal("--quiet"))


@pytest.mark.parametrize(
    "command", ["run", "resume", "eval", "synth", "submit", "validate-submission", "train", "demo"]
)
def test_every_long_command_takes_quiet_and_progress(command) -> None:
    result = CliRunner().invoke(app, [command, "--help"], env={"COLUMNS": "200", "TERMINAL_WIDTH": "200"})
    assert result.exit_code == 0, result.output
    for option in ("--quiet", "--progress", "--no-progress"):
        assert option in result.output, (command, option)

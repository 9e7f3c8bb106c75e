"""Fixtures shared by the whole test suite.

- `_isolated_cache` (session, autouse): points LPTPIPE_CACHE at a session tmp dir, so no test reads or
  writes the user's cache (the reader's table index lives there).
- `mini_root` (session): a synthetic v1.0-mini dataset, made once per session with
  lptpipe.data.synth.make_dataset(seed=0, keyframes=5, traffic="normal") under pytest's tmp dir:
  the ten real mini scene names, 5 keyframes each, no sweeps, all 16 challenge classes in every
  scene, panoptic and lidarseg labels. Returns the dataroot (Path). Read-only: never modify it.
- `mini_reader` (session): NuScenesReader(mini_root, "v1.0-mini").
- `broken_copy` (function): a callable; each call copies mini_root into a fresh tmp dir (JSON tables
  copied, the big scan and label files hard-linked, or copied where links are impossible) and returns
  the new dataroot. Break that copy freely. Rewrite a hard-linked file by replacing it (write a new file
  and rename, or unlink first), never by writing into it, which would change the shared original.
- `cli(*args)`: (exit code, output) of an lptpipe command.
- `mini_scene` (session): mini_reader's scene-0103; `mini_samples` (session): triplet_sample (image, panoptic)
  of each of its keyframes at the native size, with the stage-default projection. Read-only.
- `assert_same_as_devkit(ours, theirs)`: two metric JSON trees equal to the last bit, keys in the same order.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

# Ray reads it once, at import: with it, the nodes a test starts (ray.cluster_utils) name each other by the loopback
# address, not the machine's, so that the tests' Ray traffic stays on this machine.
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

from lptpipe.data.nuscenes import NuScenesReader

MINI_FIXTURE = {"version": "v1.0-mini", "seed": 0, "keyframes": 5, "traffic": "normal"}


def cli(*args: object) -> tuple[int, str]:
    """(exit code, output) of an lptpipe command, with lptpipe's errors handled as lptpipe.cli.main does."""
    from typer.testing import CliRunner

    from lptpipe.cli import app
    from lptpipe.errors import LptpipeError

    result = CliRunner().invoke(app, [str(a) for a in args])
    if isinstance(result.exception, LptpipeError):
        return 2, result.output + f"error: {result.exception}"
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise result.exception
    return result.exit_code, result.output


def assert_same_as_devkit(ours: dict, theirs: dict, path: str = "") -> int:
    """Same keys in the same order, every number a float equal to the devkit's to the last bit (NaN only against
    NaN); returns how many numbers were compared.

    But PQ_dagger and PTQ_dagger, within 4 ulp: the devkit averages them over a Python set of class names, whose
    order, so the last bit of the mean, changes with PYTHONHASHSEED from one run of the devkit to the next."""
    assert list(ours) == list(theirs), f"{path}: keys {list(ours)} != {list(theirs)}"
    n = 0
    for k, b in theirs.items():
        if isinstance(b, dict):
            n += assert_same_as_devkit(ours[k], b, f"{path}/{k}")
            continue
        a = ours[k]
        assert type(a) is float, f"{path}/{k}: {type(a)}"
        b = float(b)
        tol = 4 * math.ulp(b) if k.endswith("_dagger") else 0.0
        assert math.isnan(a) if math.isnan(b) else abs(a - b) <= tol, f"{path}/{k}: ours {a!r}, devkit {b!r}"
        n += 1
    return n


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory: pytest.TempPathFactory):
    cache = tmp_path_factory.mktemp("lptpipe-cache")
    old = os.environ.get("LPTPIPE_CACHE")
    os.environ["LPTPIPE_CACHE"] = str(cache)
    yield cache
    if old is None:
        os.environ.pop("LPTPIPE_CACHE", None)
    else:
        os.environ["LPTPIPE_CACHE"] = old


@pytest.fixture(scope="session")
def mini_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from lptpipe.data.synth import make_dataset

    return make_dataset(tmp_path_factory.mktemp("synth") / "nuscenes", **MINI_FIXTURE)


@pytest.fixture(scope="session")
def mini_reader(mini_root: Path) -> NuScenesReader:
    return NuScenesReader(mini_root, "v1.0-mini")


def _link_or_copy(src: str, dst: str) -> None:
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


@pytest.fixture
def broken_copy(mini_root: Path, tmp_path: Path) -> Callable[[], Path]:
    counter = iter(range(1_000_000))

    def make() -> Path:
        dst = tmp_path / f"broken-{next(counter)}"
        shutil.copytree(mini_root, dst, copy_function=_link_or_copy, ignore=shutil.ignore_patterns("*.json"))
        for table in mini_root.rglob("*.json"):
            target = dst / table.relative_to(mini_root)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(table, target)
        return dst

    return make


@pytest.fixture(scope="session")
def mini_scene(mini_reader):
    return mini_reader.scene("scene-0103")


@pytest.fixture(scope="session")
def mini_samples(mini_scene) -> list[tuple[np.ndarray, object]]:
    from lptpipe.geometry.projection import ProjectionParams
    from lptpipe.pipeline.params import load_stage_defaults
    from lptpipe.training.sample import triplet_sample

    params = ProjectionParams.from_mapping(load_stage_defaults()["project"])
    return [triplet_sample(mini_scene, t, params) for t in range(len(mini_scene.keyframes))]


@pytest.fixture(scope="session")
def oracle_work(mini_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished oracle run of scene-0103 of mini_root, shared: tests that change it work on a copy."""
    work = tmp_path_factory.mktemp("oracle-0103") / "work"
    code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--scene", "scene-0103", "--work", work,
                       "--backend", "oracle", "--quiet")
    assert code == 0, output
    return work


@pytest.fixture(scope="session")
def truth_frames(mini_scene) -> list:
    """Every keyframe of scene-0103 as render loads it (lptpipe.commands.render.load_frame), its ground truth as the
    prediction: each frame's pred and gt are arrays of their own."""
    from lptpipe.commands.render import load_frame
    from lptpipe.taxonomy import load_taxonomy

    taxonomy = load_taxonomy()
    frames = []
    for scan in mini_scene.keyframes:
        truth = taxonomy.general_label_to_challenge_label(scan.load_panoptic())
        frames.append(load_frame(scan, truth, with_gt=True))
    return frames


def stage_file_digests(work: Path) -> dict[str, str]:
    """sha256 of every stage output of a work dir, by path under it: what two runs that must agree compare."""
    return {str(p.relative_to(work)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(work.rglob("*.parquet"))}


def submission_digests(work: Path, split: str, out: Path) -> dict[str, str]:
    """`lptpipe submit` of a finished work dir into `out`, and the sha256 of each file it wrote."""
    code, output = cli("submit", "--work", work, "--split", split, "--out", out)
    assert code == 0, output
    return {str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(out.rglob("*")) if p.is_file()}


@pytest.fixture(scope="session")
def mini_val_pool_run(mini_root: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, str],
                                                                                           dict[str, str]]:
    """mini_val with the oracle through the local pool (--jobs 2), the reference of the other executors: the
    digests of its stage files and of its submission."""
    work = tmp_path_factory.mktemp("pool") / "work"
    code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--split", "mini_val", "--work", work,
                       "--backend", "oracle", "--jobs", 2, "--quiet")
    assert code == 0, output
    return stage_file_digests(work), submission_digests(work, "mini_val", work.parent / "submission")


@pytest.fixture(scope="session")
def kitti_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic SemanticKITTI root: the valid sequence 08 as `lptpipe synth --format kitti` makes it by default
    (40 scans at 10 Hz), and test sequence 11 (5 scans, no labels)."""
    from lptpipe.data.synth.kitti import make_kitti_dataset

    root = tmp_path_factory.mktemp("kitti") / "semantic-kitti"
    make_kitti_dataset(root, seed=0, sequences=["08"])
    tests = make_kitti_dataset(root.parent / "test-part", seed=0, sequences=["11"], keyframes=5)
    (tests / "sequences" / "11").rename(root / "sequences" / "11")
    return root


@pytest.fixture(scope="session")
def kitti_oracle_work(kitti_root: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished oracle run of the valid split of kitti_root, shared: tests that change it work on a copy."""
    work = tmp_path_factory.mktemp("kitti-oracle") / "work"
    code, output = cli("run", "--data", kitti_root, "--split", "valid", "--work", work, "--backend", "oracle",
                       "--quiet")
    assert code == 0, output
    return work

"""Toy stages, a toy dataset and shared helpers for the pipeline runner's tests (no tests here).

Three stages over real files: `numbers` reads a shared table and one float32 "scan" per triplet and
writes scaled values (one row group per triplet); `square` raises them to a power plus an offset;
`total` reads both and writes one summary row per triplet. `main()` runs the pipeline from a
command line, so tests can run it in a subprocess and kill it at chosen points.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from lptpipe.errors import DatasetError
from lptpipe.overrides import apply_overrides
from lptpipe.pipeline.manifest import STATUS_DONE, SceneManifest
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.pipeline.parquet_io import RowGroupReader, RowGroupWriter, column_numpy
from lptpipe.pipeline.result import RunResult
from lptpipe.pipeline.runner import run_pipeline
from lptpipe.pipeline.stage import Stage, StageContext

SCENES = ("scene-0001", "scene-0002", "scene-0003")
TRIPLETS = 3
POINTS = 40

TOY_STAGES_TOML = """
[numbers]
scale = 2.0
count = 30

[square]
offset = 1.0
power = 2
"""

NUMBERS_SCHEMA = pa.schema([
    ("triplet", pa.int32()), ("index", pa.int32()), ("value", pa.float32()), ("xyz", pa.list_(pa.float32(), 3)),
])
SQUARE_SCHEMA = pa.schema([("triplet", pa.int32()), ("squared", pa.float64())])
TOTAL_SCHEMA = pa.schema([
    ("triplet", pa.int32()), ("count", pa.int64()), ("sum_value", pa.float64()), ("sum_squared", pa.float64()),
])


@dataclass(frozen=True)
class ToyResources:
    """What the toy stages need besides their context, plus hooks that tests use to stop a run."""

    data_dir: Path
    hold: tuple[str, str] | None = None  # (scene, stage): pause after its first row group ...
    hold_dir: Path | None = None  # ... announcing it with <hold_dir>/started, until <hold_dir>/release exists
    die: tuple[str, str] | None = None  # (scene, stage): SIGKILL the process after its first row group
    note: str | None = None  # a note the `total` stage leaves for every scene


def write_scan(path: Path, values: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    np.asarray(values, dtype=np.float32).tofile(path)


def make_toy_data(data_dir: Path, scenes: tuple[str, ...] = SCENES, seed: int = 7) -> Path:
    """A shared table and TRIPLETS scans of POINTS * 4 float32 per scene, all from one seed."""
    rng = np.random.default_rng(seed)
    write_scan(data_dir / "table.bin", rng.normal(size=TRIPLETS).astype(np.float32))
    for scene in scenes:
        for i in range(TRIPLETS):
            write_scan(data_dir / scene / f"scan_{i}.bin", rng.uniform(-1, 1, size=POINTS * 4))
    return data_dir


def toy_params(tmp_dir: Path, overrides: list[str] | tuple[str, ...] = ()) -> dict[str, dict[str, Any]]:
    path = tmp_dir / "toy_stages.toml"
    if not path.exists():
        path.write_text(TOY_STAGES_TOML)
    return apply_overrides(load_stage_defaults(path), list(overrides))


def read_scan(path: Path) -> np.ndarray:
    data = path.read_bytes()
    if len(data) % 16:
        raise DatasetError(path, f"size {len(data)} is not a multiple of 16 bytes (4 float32 per point)")
    return np.frombuffer(data, dtype=np.float32).reshape(-1, 4)


def _hooks(ctx: StageContext, stage: str) -> None:
    res: ToyResources = ctx.resources
    if res.die == (ctx.scene, stage):
        os.kill(os.getpid(), signal.SIGKILL)
    if res.hold == (ctx.scene, stage) and res.hold_dir is not None:
        (res.hold_dir / "started").write_text(str(os.getpid()))
        deadline = time.monotonic() + 60
        while not (res.hold_dir / "release").exists():
            if time.monotonic() > deadline:
                raise TimeoutError("toy stage held for more than 60 s")
            time.sleep(0.01)


def numbers_inputs(scene: str, params: dict[str, Any], res: ToyResources) -> list[Path]:
    return [res.data_dir / "table.bin", *(res.data_dir / scene / f"scan_{i}.bin" for i in range(TRIPLETS))]


def numbers_run(ctx: StageContext) -> None:
    table = np.fromfile(ctx.raw_inputs[0], dtype=np.float32)
    count, scale = ctx.params["count"], ctx.params["scale"]
    with RowGroupWriter(ctx.output, NUMBERS_SCHEMA) as out:
        scans = ctx.raw_inputs[1:]
        for i, path in enumerate(ctx.progress(scans, total=len(scans), desc=f"{ctx.scene} numbers")):
            points = read_scan(path)[:count]
            value = (points[:, 3] * np.float32(scale) + table[i]).astype(np.float32)
            n = len(points)
            out.write({"triplet": np.full(n, i, np.int32), "index": np.arange(n, dtype=np.int32),
                       "value": value, "xyz": points[:, :3]})
            if i == 0:
                _hooks(ctx, "numbers")


def square_run(ctx: StageContext) -> None:
    offset, power = ctx.params["offset"], ctx.params["power"]
    with RowGroupReader(ctx.upstream_path("numbers"), NUMBERS_SCHEMA) as numbers, \
            RowGroupWriter(ctx.output, SQUARE_SCHEMA) as out:
        for i, group in enumerate(numbers.iter_row_groups(columns=["triplet", "value"])):
            value = column_numpy(group, "value").astype(np.float64)
            if np.isnan(value).any():
                raise ValueError(f"NaN value in triplet {i} of scene {ctx.scene}")
            out.write({"triplet": column_numpy(group, "triplet"), "squared": value**power + offset})
            if i == 0:
                _hooks(ctx, "square")


def total_run(ctx: StageContext) -> None:
    with RowGroupReader(ctx.upstream_path("numbers"), NUMBERS_SCHEMA) as numbers, \
            RowGroupReader(ctx.upstream_path("square"), SQUARE_SCHEMA) as square, \
            RowGroupWriter(ctx.output, TOTAL_SCHEMA) as out:
        for i in range(numbers.num_row_groups):
            value = column_numpy(numbers.read_row_group(i, ["value"]), "value").astype(np.float64)
            squared = column_numpy(square.read_row_group(i), "squared")
            out.write({"triplet": np.array([i], np.int32), "count": np.array([len(value)], np.int64),
                       "sum_value": np.array([value.sum()]), "sum_squared": np.array([squared.sum()])})
    if ctx.resources.note:
        ctx.note(ctx.resources.note)


NUMBERS = Stage("numbers", "1", numbers_run, params="numbers", inputs=numbers_inputs)
SQUARE = Stage("square", "1", square_run, upstream=("numbers",), params="square")
TOTAL = Stage("total", "1", total_run, upstream=("numbers", "square"))
STAGES = (NUMBERS, SQUARE, TOTAL)


# Helpers the runner tests share.


def outputs(work: Path) -> dict[str, bytes]:
    return {str(p.relative_to(work)): p.read_bytes() for p in sorted(work.glob("*/*.parquet"))}


def mtimes(work: Path) -> dict[str, int]:
    return {str(p.relative_to(work)): p.stat().st_mtime_ns for p in sorted(work.glob("*/*.parquet"))}


def statuses(result: RunResult) -> dict[str, dict[str, str]]:
    return {s.scene: s.statuses() for s in result.scenes}


def every(status: str, stages=("numbers", "square", "total"), scenes=SCENES) -> dict[str, dict[str, str]]:
    return {scene: dict.fromkeys(stages, status) for scene in scenes}


def manifest(work: Path, scene: str) -> dict[str, Any]:
    return json.loads((work / scene / "manifest.json").read_text())


def main(argv: list[str]) -> int:
    """Run the toy pipeline; print {"ok", "statuses", "errors"} as JSON. Used by subprocess tests."""
    parser = argparse.ArgumentParser()
    parser.add_argument("--work", type=Path, required=True)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--params-dir", type=Path, required=True)
    parser.add_argument("--scene", action="append", default=None)
    parser.add_argument("--set", action="append", default=[])
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--hold", nargs=2, default=None, metavar=("SCENE", "STAGE"))
    parser.add_argument("--hold-dir", type=Path, default=None)
    parser.add_argument("--kill-before-done", default=None, metavar="STAGE",
                        help="SIGKILL this process when the manifest is about to record STAGE as done, "
                             "i.e. after its output was renamed into place")
    args = parser.parse_args(argv)
    if args.kill_before_done:
        save = SceneManifest.save

        def save_or_die(self: SceneManifest) -> None:
            record = self.stages.get(args.kill_before_done)
            if record is not None and record.status == STATUS_DONE:
                os.kill(os.getpid(), signal.SIGKILL)
            save(self)

        SceneManifest.save = save_or_die  # type: ignore[method-assign]
    resources = ToyResources(args.data, tuple(args.hold) if args.hold else None, args.hold_dir)
    result = run_pipeline(STAGES, args.scene or list(SCENES), args.work, toy_params(args.params_dir, args.set),
                          resources=resources, jobs=args.jobs, show_progress=False)
    print(json.dumps({
        "ok": result.ok,
        "statuses": {s.scene: s.statuses() for s in result.scenes},
        "errors": {s.scene: s.error for s in result.scenes if s.error},
    }))
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""What opening nuScenes v1.0-trainval costs: the driver that builds the LIDAR_TOP index, and a worker that loads it.

    python benchmarks/bench_reader_scale.py [--scenes 850] [--tables DIR] [--keep] [--repeat 3]

Writes tables of trainval's size (benchmarks/trainval_tables.py: 850 scenes, about 2.6 million sample_data
records and as many ego poses, no point files) into a temporary folder, or into --tables DIR, where tables of the
same size already there are reused. Then, each in a fresh Python process of its own, timed inside that process:

  a. driver     NuScenesReader(root, version) with an empty $LPTPIPE_CACHE: parses the tables, builds the index
                and writes the cache folder (its size is printed too);
  b. worker     with that cache, what a pool worker or a Ray actor does before its first scene: import
                lptpipe_stages.resources and PipelineResources(...).scene(<first scene>), which reads the index's
                names and that scene's file. The goal (the issue's): ready in < 2 s with a peak under 500 MB;
  c. reference  the same scene from the whole index in one JSON file (json.load), as the reader's cache was
                until it became a folder of one file per scene: what b is compared against.

"import s" is the import alone, "ready s" the import and the call, both time.perf_counter inside the child;
"process s" is the child's whole run as the parent sees it, interpreter start included. b and c run --repeat
times: the median times and the highest peak are shown.

The peak is the child's VmHWM (/proc/self/status: the high-water mark of its own memory map), not getrusage's
ru_maxrss: Linux carries ru_maxrss across fork and exec, so a child would report at least the parent's size at
the time it was started (bench_memory.py says the same).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from machine import cpu_name
from trainval_tables import write_trainval_tables

VERSION = "v1.0-trainval"
GOAL_SECONDS = 2.0
GOAL_MIB = 500e6 / 2**20  # the 500 MB
MARKER = "bench_reader_scale.json"  # beside the tables it wrote: their arguments and counts, for --tables to reuse

PEAK = r"""
def peak_mib():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
"""

DRIVER = PEAK + r"""
import json, sys, time
t0 = time.perf_counter()
from lptpipe.data.nuscenes import NuScenesReader
t_import = time.perf_counter() - t0
reader = NuScenesReader(sys.argv[1], sys.argv[2])
ready = time.perf_counter() - t0
# The figures are only those of a build if this process built the index (an old cache would make them a load's).
assert NuScenesReader.index_builds == 1 and NuScenesReader.index_cache_loads == 0
print(json.dumps({"import_s": t_import, "ready_s": ready, "peak_mib": peak_mib(),
                  "first_scene": reader.scene_names[0], "scenes": len(reader.scene_names)}))
"""

WORKER = PEAK + r"""
import json, sys, time
t0 = time.perf_counter()
from lptpipe_stages.resources import PipelineResources
t_import = time.perf_counter() - t0
scene = PipelineResources(dataroot=sys.argv[1], version=sys.argv[2]).scene(sys.argv[3])
ready = time.perf_counter() - t0
from lptpipe.data.nuscenes import NuScenesReader
assert NuScenesReader.index_cache_loads == 1 and NuScenesReader.index_builds == 0, "the worker did not use the cache"
print(json.dumps({"import_s": t_import, "ready_s": ready, "peak_mib": peak_mib(), "keyframes": len(scene)}))
"""

REFERENCE = PEAK + r"""
import sys, time
t0 = time.perf_counter()
import json
t_import = time.perf_counter() - t0
with open(sys.argv[1]) as f:
    index = json.load(f)
entry = index["scenes"][sys.argv[2]]
ready = time.perf_counter() - t0
print(json.dumps({"import_s": t_import, "ready_s": ready, "peak_mib": peak_mib(),
                  "keyframes": len(entry["keyframes"])}))
"""


def child(code: str, args: list[str], cache: Path) -> dict[str, Any]:
    """Run `code` in a fresh interpreter with $LPTPIPE_CACHE at `cache`; its last stdout line, as JSON, plus
    process_s, its wall time as seen from here."""
    env = dict(os.environ, LPTPIPE_CACHE=str(cache))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", code, *args], env=env, capture_output=True, text=True, check=False)
    process_s = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"child process failed (exit status {proc.returncode}):\n{proc.stderr}")
    return {**json.loads(proc.stdout.strip().splitlines()[-1]), "process_s": process_s}


def repeated(code: str, args: list[str], cache: Path, repeat: int) -> dict[str, Any]:
    """The median time of `repeat` runs and the highest peak: single runs of a second or two vary by a tenth."""
    runs = [child(code, args, cache) for _ in range(repeat)]
    out = dict(runs[0])
    for key in ("import_s", "ready_s", "process_s"):
        out[key] = statistics.median(r[key] for r in runs)
    out["peak_mib"] = max(r["peak_mib"] for r in runs)
    return out


def prepare_tables(root: Path, scenes: int) -> tuple[dict[str, int], str]:
    """The tables under root: reused where this benchmark wrote them for as many scenes (its marker says so), or
    where the folder holds tables it did not write (a real trainval, say: never overwritten), else written.
    Returns the record counts known (those of sample_data and ego_pose only for tables written here) and how
    the tables came to be."""
    wanted = {"version": VERSION, "scenes": scenes}
    try:
        marker = json.loads((root / MARKER).read_text())
    except (OSError, json.JSONDecodeError):
        marker = None
    if marker is not None and marker.get("arguments") == wanted:
        return marker["counts"], f"reused from {root}"
    if marker is None and (root / VERSION / "scene.json").exists():
        counts = {name: len(json.loads((root / VERSION / f"{name}.json").read_text())) for name in ("scene", "sample")}
        if counts["scene"] != scenes:
            print(f"note: {root} holds {counts['scene']} scenes, not {scenes}; measured as it is", flush=True)
        return counts, f"reused from {root} (tables not written by this benchmark)"
    (root / MARKER).unlink(missing_ok=True)  # a marker of another size: the tables below it are replaced
    t0 = time.perf_counter()
    counts = write_trainval_tables(root, VERSION, scenes=scenes)
    seconds = time.perf_counter() - t0
    (root / MARKER).write_text(json.dumps({"arguments": wanted, "counts": counts}, indent=1) + "\n")
    return counts, f"written to {root} in {seconds:.1f} s"


def whole_index_file(folder: Path, out: Path) -> Path:
    """The cache folder's index as the one JSON file of the earlier format (every scene's entry under "scenes")."""
    meta = json.loads((folder / "index.json").read_text())
    scenes = {}
    for i, name in enumerate(meta["scenes"]):
        entry = json.loads((folder / f"scene-{i:05d}.json").read_text())
        entry.pop("name")
        scenes[name] = entry
    out.write_text(json.dumps({**meta, "scenes": scenes}))
    return out


def ram_gib() -> float:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemTotal:"):
                    return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return float("nan")


def goal(m: dict[str, Any]) -> str:
    fast, small = m["ready_s"] < GOAL_SECONDS, m["peak_mib"] < GOAL_MIB
    return (f"{'PASS' if fast else 'FAIL'} < {GOAL_SECONDS:g} s, "
            f"{'PASS' if small else 'FAIL'} < 500 MB ({GOAL_MIB:.0f} MiB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, default=850)
    parser.add_argument("--tables", type=Path, default=None,
                        help="dataset root to write the tables into, or to reuse where they are already there")
    parser.add_argument("--keep", action="store_true", help="keep the temporary tables and the index cache")
    parser.add_argument("--repeat", type=int, default=3, help="runs of the worker and of the reference")
    args = parser.parse_args()
    if args.scenes < 1 or args.repeat < 1:
        parser.error("--scenes and --repeat must be at least 1")

    work = Path(tempfile.mkdtemp(prefix="lptpipe-bench-reader-"))
    root = args.tables if args.tables is not None else work / "data"
    cache = work / "cache"  # always a new, empty one: the driver must build the index, not find it
    cache.mkdir()
    t_start = time.perf_counter()
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores, {ram_gib():.0f} GiB; Python {platform.python_version()}",
          flush=True)
    try:
        counts, how = prepare_tables(root, args.scenes)
        on_disk = sum(p.stat().st_size for p in (root / VERSION).glob("*.json"))
        known = ", ".join(f"{name} {counts[name]:,}" for name in ("scene", "sample", "sample_data", "ego_pose")
                          if name in counts)
        print(f"tables: {known}; {on_disk / 2**30:.2f} GiB of JSON; {how}", flush=True)

        driver = child(DRIVER, [str(root), VERSION], cache)
        folders = [p for p in cache.glob("index-*") if (p / "index.json").is_file()]
        if len(folders) != 1:
            raise SystemExit(f"expected one index cache folder in {cache}, found {len(folders)}")
        first = driver["first_scene"]
        cache_file = whole_index_file(folders[0], work / "whole-index.json")
        size = sum(p.stat().st_size for p in folders[0].iterdir())
        print(f"index cache: {size / 2**20:.1f} MiB in {sum(1 for _ in folders[0].iterdir())} files "
              f"({driver['scenes']} scenes); first scene {first}", flush=True)
        worker = repeated(WORKER, [str(root), VERSION, first], cache, args.repeat)
        reference = repeated(REFERENCE, [str(cache_file), first], cache, args.repeat)

        print()
        print(f"| {'step':<35} | {'import s':>8} | {'ready s':>8} | {'process s':>9} | {'peak MiB':>8} | goal")
        print(f"|{'-' * 37}|{'-' * 10}|{'-' * 10}|{'-' * 11}|{'-' * 10}|{'-' * 40}")
        rows = (("a. driver: build index, write cache", driver, "-"),
                ("b. worker: PipelineResources.scene", worker, goal(worker)),
                ("c. reference: one-file index", reference, goal(reference)))
        for title, m, verdict in rows:
            print(f"| {title:<35} | {m['import_s']:>8.3f} | {m['ready_s']:>8.2f} | {m['process_s']:>9.2f} | "
                  f"{m['peak_mib']:>8.0f} | {verdict}")
        print(f"\nb and c: median of {args.repeat} runs, highest peak; the first scene has {worker['keyframes']} "
              f"keyframes; whole benchmark {time.perf_counter() - t_start:.0f} s")
    finally:
        if args.keep:
            print(f"kept: {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()

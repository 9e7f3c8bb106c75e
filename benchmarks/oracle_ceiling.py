"""The ceiling of the method's non-learned parts: the pipeline with the ground-truth oracle backend.

For each traffic level: a synthetic mini dataset (40 keyframes per scene), `lptpipe run --backend
oracle` on mini_val, `lptpipe submit`, and the official devkit's score. Then a per-stage account of
where points are lost, on the current scan of every triplet (the labels that are submitted):
- projection: current-scan points whose pixel keeps another (closer) point of the triplet;
- KNN: points whose back-projected class differs from the ground truth, kept and hidden apart;
- stitching: for every ground-truth track, consecutive keyframes where it is matched (IoU > 0.5 over
  its points) in both but under different submitted labels (an identity break of the reducer).

    python benchmarks/oracle_ceiling.py [--traffic sparse normal dense] [--keyframes 40] [--set stage.param=v ...]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.pipeline.parquet_io import RowGroupReader, column_numpy
from lptpipe.taxonomy import LABEL_DIVISOR, load_taxonomy
from lptpipe_stages import accumulate, backproject, project, stitch


def lptpipe(*args: str) -> None:
    proc = subprocess.run([sys.executable, "-m", "lptpipe.cli", *args], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"lptpipe {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")


def devkit(data: Path, results: Path, out: Path) -> dict:
    from nuscenes import NuScenes
    from nuscenes.eval.panoptic.evaluate import NuScenesPanopticEval

    nusc = NuScenes(version="v1.0-mini", dataroot=str(data), verbose=False)
    NuScenesPanopticEval(nusc, results_folder=str(results), eval_set="mini_val", task="tracking",
                         min_inst_points=15, out_dir=str(out), verbose=False).evaluate()
    return json.loads((out / "tracking-result.json").read_text())["tracking"]["all"]


def account(data: Path, work: Path) -> dict[str, float]:
    """Where the current scans' points are lost, stage by stage."""
    taxonomy = load_taxonomy()
    reader = NuScenesReader(data, "v1.0-mini")
    n = defaultdict(int)
    for scene in reader.split_scene_names("mini_val"):
        keyframes = reader.scene(scene).keyframes
        gts = [k.load_panoptic() for k in keyframes]
        d = work / scene
        with RowGroupReader(d / "accumulate.parquet", accumulate.SCHEMA) as acc, \
                RowGroupReader(d / "project.parquet", project.SCHEMA) as proj, \
                RowGroupReader(d / "backproject.parquet", backproject.SCHEMA) as bp, \
                RowGroupReader(d / "stitch.parquet", stitch.SCHEMA) as st:
            previous: dict[int, int] = {}
            for t in range(acc.num_row_groups):
                a = acc.read_row_group(t, columns=["scan", "point"])
                current = column_numpy(a, "scan") == t
                gt = gts[t][column_numpy(a, "point")[current]]
                sem_gt = taxonomy.to_challenge(gt)
                scored = sem_gt > 0
                kept = column_numpy(proj.read_row_group(t), "kept")[current]
                sem = column_numpy(bp.read_row_group(t), "semantic")[current]
                wrong = sem != sem_gt
                n["points"] += int(scored.sum())
                n["hidden"] += int((scored & ~kept).sum())
                n["kept_wrong"] += int((scored & kept & wrong).sum())
                n["hidden_wrong"] += int((scored & ~kept & wrong).sum())
                # Identity breaks: a GT track matched in consecutive keyframes under two labels.
                labels = column_numpy(st.read_row_group(t), "label").astype(np.int64)
                thing = scored & (sem_gt <= 10)
                matched: dict[int, int] = {}
                for g in np.unique(gt[thing]):
                    members = gt == g
                    if members.sum() < 15:
                        continue
                    values, counts = np.unique(labels[members], return_counts=True)
                    best = values[np.argmax(counts)]
                    union = members.sum() + (labels == best).sum() - counts.max()
                    if best % LABEL_DIVISOR and counts.max() / union > 0.5:
                        matched[int(g)] = int(best)
                for g, label in matched.items():
                    if g in previous:
                        n["track_steps"] += 1
                        n["id_breaks"] += int(previous[g] != label)
                previous = matched
    return {
        "projection: current points hidden": n["hidden"] / n["points"],
        "KNN: kept points mislabelled": n["kept_wrong"] / n["points"],
        "KNN: hidden points mislabelled": n["hidden_wrong"] / n["points"],
        "KNN: mislabelled rate among hidden": n["hidden_wrong"] / max(n["hidden"], 1),
        "stitching: identity breaks per matched track step": n["id_breaks"] / max(n["track_steps"], 1),
        "stitching: matched track steps": float(n["track_steps"]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--traffic", nargs="+", default=["sparse", "normal", "dense"])
    parser.add_argument("--keyframes", type=int, default=40)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="lptpipe-oracle-"))
    sets = [x for o in args.overrides for x in ("--set", o)]
    for traffic in args.traffic:
        data, work, results = out / f"data-{traffic}", out / f"work-{traffic}", out / f"results-{traffic}"
        if not data.exists():
            lptpipe("synth", "--out", str(data), "--version", "v1.0-mini", "--seed", str(args.seed),
                    "--keyframes", str(args.keyframes), "--traffic", traffic)
        lptpipe("run", "--data", str(data), "--version", "v1.0-mini", "--split", "mini_val", "--work", str(work),
                "--backend", "oracle", "--jobs", "2", "--quiet", *sets)
        lptpipe("submit", "--work", str(work), "--split", "mini_val", "--out", str(results))
        scores = devkit(data, results, out / f"devkit-{traffic}")
        print(f"traffic {traffic} ({args.keyframes} keyframes, seed {args.seed}): "
              + ", ".join(f"{k} {scores[k]:.4f}" for k in ("PQ", "TQ", "PAT", "PTQ", "LSTQ", "mIoU")))
        for name, value in account(data, work).items():
            print(f"    {name}: {value:.4f}" if value < 1 else f"    {name}: {value:.0f}")


if __name__ == "__main__":
    main()

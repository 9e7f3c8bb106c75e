"""Record what the shipped model scores on the test suite's fixture dataset, for
tests/inference/test_inference_shipped_model.py and tests/commands/test_commands_demo.py.

The fixture is the synthetic v1.0-mini dataset of tests/conftest.py (seed 0, 5 keyframes per scene,
normal traffic); the shipped model never saw seed 0. The pipeline runs with the model backend on
mini_val, the evaluator scores it (task tracking), and the headline metrics go to
lptpipe/assets/efficientlpt-lite.check.json beside the checkpoint, with the checkpoint's sha256 and the settings it
recommends. The runs (RUNS): "tracking", as `lptpipe run` runs it (the checkpoint's recommended settings);
"tracking_vote", those and the later-view vote (future data); "tracking_method_defaults", the stage defaults
(--method-defaults); "tracking_range_gate", the stage defaults and the range-gated masks; "tracking_range_gate_vote",
those and the later-view vote. The record names each run's --method-defaults and --set, which the tests read.

    python benchmarks/record_shipped_metrics.py [--checkpoint lptpipe/assets/efficientlpt-lite.safetensors]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from conftest import MINI_FIXTURE  # noqa: E402

from lptpipe.data.nuscenes import NuScenesReader  # noqa: E402
from lptpipe.data.synth import make_dataset  # noqa: E402
from lptpipe.evaluation.evaluate import evaluate  # noqa: E402
from lptpipe.inference.model_backend import DEFAULT_CHECKPOINT  # noqa: E402
from lptpipe.model.checkpoint import read_recommended_settings  # noqa: E402
from lptpipe.pipeline.run_config import RunSettings, record_settings, with_recommended  # noqa: E402
from lptpipe.training.checkpointing import sha256  # noqa: E402
from lptpipe.workdir import WorkDirPredictions, execute  # noqa: E402
from lptpipe_stages import STAGES  # noqa: E402

KEYS = ("PAT", "PQ", "TQ", "PTQ", "LSTQ", "mIoU")
# name -> whether --method-defaults, and the run's --set. One work folder, in this order: each run reruns only the
# stages its settings change (the vote: stitch alone).
RUNS = {
    "tracking": {"method_defaults": False, "set": []},
    "tracking_vote": {"method_defaults": False, "set": ["stitch.later_view_vote=true"]},
    "tracking_method_defaults": {"method_defaults": True, "set": []},
    "tracking_range_gate": {"method_defaults": True, "set": ["infer.range_gate=0.5"]},
    "tracking_range_gate_vote": {"method_defaults": True, "set": ["infer.range_gate=0.5",
                                                                  "stitch.later_view_vote=true"]},
}


def shipped_check(checkpoint: Path, scratch: Path) -> dict:
    """Run the fixture's mini_val with `checkpoint` and return the record the test compares with."""
    data = make_dataset(scratch / "data", **MINI_FIXTURE)
    reader = NuScenesReader(data, "v1.0-mini")
    scenes = reader.split_scene_names("mini_val")
    work = scratch / "work"
    recommended = read_recommended_settings(checkpoint)
    record = {"checkpoint_sha256": sha256(checkpoint), "dataset": {**MINI_FIXTURE, "split": "mini_val"},
              "recommended": list(recommended.settings) if recommended else [], "runs": RUNS}
    for name, run in RUNS.items():
        settings = RunSettings(dataroot=str(data), version="v1.0-mini", scenes=tuple(scenes),
                               overrides=("infer.backend=model", *run["set"]), checkpoint=str(checkpoint))
        settings = with_recommended(settings, STAGES, run["method_defaults"])
        record_settings(work, settings)
        result = execute(work, settings, show_progress=False)
        if not result.ok:
            raise SystemExit(result.summary())
        metrics = evaluate(reader, "mini_val", WorkDirPredictions(work, reader, scenes), task="tracking")
        record[name] = {key: metrics["tracking"]["all"][key] for key in KEYS}
    return record


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="lptpipe-shipped-") as scratch:
        record = shipped_check(args.checkpoint.resolve(), Path(scratch))
    out = args.checkpoint.with_suffix(".check.json")
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record, indent=2))
    print(f"written to {out}")


if __name__ == "__main__":
    main()

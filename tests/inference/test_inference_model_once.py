"""The infer stage loads the network once per process (a pool worker or a Ray actor runs many scenes), and again
only when what it is loaded from or with changes."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from lptpipe.inference.params import InferParams
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe_stages.infer import make_backend
from lptpipe_stages.resources import PipelineResources

SHIPPED = Path(__file__).resolve().parents[2] / "lptpipe" / "assets" / "efficientlpt-lite.safetensors"


def test_the_network_is_loaded_once_per_process_and_again_when_its_file_changes(tmp_path: Path) -> None:
    checkpoint = tmp_path / "model.safetensors"
    shutil.copy2(SHIPPED, checkpoint)
    resources = PipelineResources(dataroot=str(tmp_path), version="v1.0-mini", checkpoint=str(checkpoint))
    defaults = {**load_stage_defaults()["infer"], "backend": "model"}
    first = make_backend(InferParams.from_mapping(defaults), resources)
    assert make_backend(InferParams.from_mapping(defaults), resources) is first  # the next scene: the same network
    gated = make_backend(InferParams.from_mapping({**defaults, "range_gate": 0.5}), resources)
    assert gated is not first and gated.model.fusion.range_gate == 0.5  # other settings: loaded with them
    stat = checkpoint.stat()
    os.utime(checkpoint, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))  # the file replaced
    again = make_backend(InferParams.from_mapping({**defaults, "range_gate": 0.5}), resources)
    assert again is not gated

"""The per-scene manifest, <work>/<scene>/manifest.json: what each stage last did for that scene.

A stage's entry has one of four statuses:
  running  the stage started and has not finished (a run killed mid-stage leaves this): not done;
  done     its output file was renamed into place for `fingerprint`, with the sha256 of its bytes in
           `output_sha256` (None in manifests written before lptpipe recorded it: done, but unverified);
  failed   it raised, or could not be planned; `error` and `traceback` say why;
  damaged  it was done, but its output's bytes no longer have the recorded sha256 (found by a run about to
           read it, `lptpipe status --verify`, submit or eval); `error` says what was found. The next run
           redoes it and every stage after it.
Each entry also says where the stage ran: the executor, the host and, on Ray, the node's id (None in manifests
written before lptpipe recorded them). A stage that never ran has no entry. "Stale" is not stored: it is a done
entry whose fingerprint differs from the one the current stages, parameters and inputs give (see status.py).
The file is rewritten whole through a temporary file and os.replace, so it is never half written.
"""

from __future__ import annotations

import json
import re
import socket
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from lptpipe.atomic import atomic_write_text
from lptpipe.pipeline.errors import WorkFileError

MANIFEST_NAME = "manifest.json"
MANIFEST_TEMP_NAME = "manifest.json.tmp"
MANIFEST_FORMAT = 1

STATUS_RUNNING = "running"
STATUS_DONE = "done"
STATUS_FAILED = "failed"
STATUS_DAMAGED = "damaged"
STATUSES = (STATUS_RUNNING, STATUS_DONE, STATUS_FAILED, STATUS_DAMAGED)

SHA256_HEX = re.compile(r"^[0-9a-f]{64}$")


@dataclass(frozen=True)
class Placement:
    """Where a scene's stages run: the executor (lptpipe.pipeline.executors), the host, and on Ray the node's id
    (several Ray nodes can share a host)."""

    executor: str
    host: str = field(default_factory=socket.gethostname)
    node: str | None = None

    def describe(self, pid: int) -> str:
        """'host (pid N)', with the Ray node's id where there is one: how the summary names a worker."""
        node = f"node {self.node[:12]}, " if self.node else ""
        return f"{self.host} ({node}pid {pid})"


@dataclass
class StageRecord:
    status: str
    fingerprint: str | None
    version: str
    params: dict[str, Any]
    upstream: dict[str, str]  # upstream stage -> the fingerprint it had
    inputs_digest: str | None
    started: str  # ISO 8601, UTC
    output: str  # file name inside the scene dir
    pid: int
    duration_s: float | None = None
    rows: int | None = None
    error: str | None = None
    traceback: str | None = None
    notes: list[str] = field(default_factory=list)
    output_sha256: str | None = None  # of the output file's bytes, when done; None: written before it was recorded
    executor: str | None = None  # Placement's fields; None: written before lptpipe recorded them
    host: str | None = None
    node: str | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: Any, path: Path, stage: str) -> StageRecord:
        if not isinstance(data, dict):
            raise WorkFileError(path, f"entry of stage {stage!r} is not an object")
        try:
            record = cls(**data)
        except TypeError as e:
            raise WorkFileError(path, f"entry of stage {stage!r} does not fit this lptpipe version ({e})") from None
        if record.status not in STATUSES:
            raise WorkFileError(path, f"stage {stage!r} has unknown status {record.status!r}")
        # The fields that name and check its output file: a garbled value must not reach a path or a comparison.
        if not isinstance(record.output, str) or not (record.rows is None or type(record.rows) is int):
            raise WorkFileError(path, f"entry of stage {stage!r} has a malformed output or rows field")
        if not all(v is None or isinstance(v, str) for v in (record.executor, record.host, record.node)):
            raise WorkFileError(path, f"entry of stage {stage!r} has a malformed executor, host or node field")
        if not (record.output_sha256 is None or (isinstance(record.output_sha256, str)
                                                 and SHA256_HEX.match(record.output_sha256))):
            raise WorkFileError(path, f"entry of stage {stage!r} has a malformed output_sha256 field")
        return record


@dataclass
class SceneManifest:
    path: Path
    scene: str
    stages: dict[str, StageRecord] = field(default_factory=dict)

    @classmethod
    def load(cls, scene_dir: Path, scene: str) -> SceneManifest:
        """The scene's manifest, or an empty one if the scene never ran."""
        path = scene_dir / MANIFEST_NAME
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return cls(path, scene)
        except NotADirectoryError:
            raise WorkFileError(scene_dir, "is not a directory; move it away to run the scene") from None
        except UnicodeDecodeError as e:
            raise WorkFileError(path, f"not UTF-8 text ({e}); delete it to rerun the scene from scratch") from None
        except OSError as e:
            raise WorkFileError(path, f"cannot be read ({e.strerror or e})") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise WorkFileError(path, f"not valid JSON ({e}); delete it to rerun the scene from scratch") from None
        if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT or not isinstance(
            data.get("stages"), dict
        ):
            raise WorkFileError(path, f"not an lptpipe scene manifest of format {MANIFEST_FORMAT}")
        if data.get("scene") != scene:
            raise WorkFileError(path, f"belongs to scene {data.get('scene')!r}, not {scene!r}")
        stages = {name: StageRecord.from_json(entry, path, name) for name, entry in data["stages"].items()}
        return cls(path, scene, stages)

    def save(self) -> None:
        data = {
            "format": MANIFEST_FORMAT,
            "scene": self.scene,
            "stages": {name: record.to_json() for name, record in self.stages.items()},
        }
        atomic_write_text(self.path, json.dumps(data, indent=2) + "\n", tmp=self.path.with_name(MANIFEST_TEMP_NAME))

    def get(self, stage: str) -> StageRecord | None:
        return self.stages.get(stage)

    def mark_damaged(self, stage: str, problem: str) -> None:
        """Record that a done stage's output is not the file it wrote, and save: the next run redoes it."""
        record = self.stages[stage]
        record.status = STATUS_DAMAGED
        record.error = problem
        record.traceback = None
        self.save()

"""The lock of a scene's work dir: two runs never write the same scene (a FolderLock, lptpipe.locks)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from lptpipe.locks import FolderLock
from lptpipe.pipeline.errors import SceneLockedError


class SceneLock(FolderLock):
    """`with SceneLock(scene_dir, scene):` holds the scene's lock or raises SceneLockedError."""

    def __init__(self, scene_dir: Path, scene: str) -> None:
        super().__init__(scene_dir)
        self.scene = scene

    def locked_error(self, holder: dict[str, Any]) -> Exception:
        return SceneLockedError(
            f"scene {self.scene} is being processed by another lptpipe run (pid {holder.get('pid', 'unknown')}, "
            f"started {holder.get('started', 'unknown')}); lock file {self.path}"
        )

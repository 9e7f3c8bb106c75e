"""What every stage shares: the resources a run hands to its stages, and the scene's raw inputs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lptpipe.data.nuscenes import NuScenesReader, Scene
from lptpipe.errors import DatasetError

# The tables every stage that reads the dataset depends on: a changed pose or file name must rerun it.
TABLES = ("scene", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor")

_READERS: dict[tuple[str, str, bool, str | None], NuScenesReader] = {}


@dataclass(frozen=True)
class PipelineResources:
    """Handed to every stage by the runner; small and picklable, so worker processes can receive it.

    Each process opens its own reader on first use (the table index is cached on disk, so that is fast, and a
    reader reads only the index entries of the scenes it is asked for).
    """

    dataroot: str
    version: str
    checkpoint: str | None = None  # the model backend's checkpoint (infer.backend = "model")
    allow_symlinks_outside: bool = False  # the run's --allow-symlinks-outside (NuScenesReader's option)
    # Where the readers find the index cache (NuScenesReader's cache_root): on a cluster a folder of the work dir, so
    # that no node builds the index again (minutes and gigabytes on trainval); None: the user's cache folder.
    index_cache: str | None = None

    @property
    def reader(self) -> NuScenesReader:
        key = (str(Path(self.dataroot).resolve()), self.version, self.allow_symlinks_outside, self.index_cache)
        reader = _READERS.get(key)
        if reader is None:
            reader = NuScenesReader(self.dataroot, self.version, allow_symlinks_outside=self.allow_symlinks_outside,
                                    cache_root=self.index_cache)
            _READERS[key] = reader
        return reader

    def scene(self, name: str) -> Scene:
        return self.reader.scene(name)


def table_files(resources: PipelineResources) -> list[Path]:
    table_dir = Path(resources.dataroot) / resources.version
    return [table_dir / f"{name}.json" for name in TABLES]


def keyframe_scan_files(scene: str, resources: PipelineResources) -> list[Path]:
    return [scan.path for scan in resources.scene(scene).keyframes]


def keyframe_label_files(scene: str, resources: PipelineResources) -> list[Path]:
    """The panoptic ground truth of every keyframe; a clear error where there is none (test split)."""
    out = []
    table_dir = Path(resources.dataroot) / resources.version
    for i, scan in enumerate(resources.scene(scene).keyframes):
        if scan.panoptic_path is None:
            raise DatasetError(
                table_dir / "panoptic.json",
                f"scene {scene}: keyframe {i} ({scan.token}) has no panoptic ground truth; the oracle backend "
                "needs ground truth and cannot run on a split without it (test): use --backend model",
            )
        out.append(scan.panoptic_path)
    return out

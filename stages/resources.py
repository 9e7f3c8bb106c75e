"""What every stage shares: the resources a run hands to its stages, and the scene's raw inputs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from lptpipe.data.dataset import Dataset, open_dataset
from lptpipe.data.nuscenes import Scene
from lptpipe.label_space import LabelSpace

_READERS: dict[tuple[str, str, str, bool, str | None], Dataset] = {}


@dataclass(frozen=True)
class PipelineResources:
    """Handed to every stage by the runner; small and picklable, so worker processes can receive it.

    Each process opens its own reader on first use (the nuScenes table index is cached on disk, so that is fast, and
    a reader reads only the index entries of the scenes it is asked for).
    """

    dataroot: str
    version: str  # the nuScenes table version; "" for SemanticKITTI
    checkpoint: str | None = None  # the model backend's checkpoint (infer.backend = "model")
    allow_symlinks_outside: bool = False  # the run's --allow-symlinks-outside (the readers' option)
    # Where the readers find the index cache (NuScenesReader's cache_root): on a cluster a folder of the work dir, so
    # that no node builds the index again (minutes and gigabytes on trainval); None: the user's cache folder.
    index_cache: str | None = None
    dataset_format: str = "nuscenes"  # lptpipe.data.dataset.DatasetFormat

    @property
    def reader(self) -> Dataset:
        key = (self.dataset_format, str(Path(self.dataroot).resolve()), self.version, self.allow_symlinks_outside,
               self.index_cache)
        reader = _READERS.get(key)
        if reader is None:
            reader = open_dataset(self.dataroot, self.dataset_format, self.version,
                                  allow_symlinks_outside=self.allow_symlinks_outside, cache_root=self.index_cache)
            _READERS[key] = reader
        return reader

    @property
    def label_space(self) -> LabelSpace:
        return self.reader.label_space

    def scene(self, name: str) -> Scene:
        return self.reader.scene(name)


def scene_input_files(scene: str, resources: PipelineResources) -> list[Path]:
    """The files besides the scans that a scene's poses and file names come from (nuScenes: the tables)."""
    return resources.reader.scene_input_files(scene)


def keyframe_scan_files(scene: str, resources: PipelineResources) -> list[Path]:
    return [scan.path for scan in resources.scene(scene).keyframes]


def keyframe_label_files(scene: str, resources: PipelineResources) -> list[Path]:
    """The ground truth of every keyframe; a clear error where there is none (test split)."""
    return resources.reader.ground_truth_files(scene)

"""The dataset interface of the pipeline: what a stage may ask of the data it runs on, whichever layout holds it.

Two layouts implement it: nuScenes (lptpipe.data.nuscenes.NuScenesReader: scenes of a table version) and
SemanticKITTI (lptpipe.data.kitti_dataset.KittiDataset: sequences of an odometry root). A stage asks for a scene's
keyframes (each with its points, its poses and its ground truth), the files those come from (for the fingerprints),
and the label space its labels are in; the dataset's sensor names the defaults of the geometry stages
(manifests/sensors.toml). `open_dataset` opens one by format, `detect_format` tells the format from the folders.
"""

from __future__ import annotations

from enum import StrEnum
from pathlib import Path
from typing import Protocol

from lptpipe.data.nuscenes import Scene
from lptpipe.errors import ConfigError, DatasetError
from lptpipe.label_space import LabelSpace


class DatasetFormat(StrEnum):
    nuscenes = "nuscenes"
    kitti = "kitti"


FORMAT_HELP = ("Dataset layout: nuscenes (samples/, v1.0-*/ tables) or kitti (SemanticKITTI: sequences/NN/velodyne/). "
               "Default: told from the folders of --data.")


class Dataset(Protocol):
    """What the stages and commands ask of a dataset (both readers answer it)."""

    format: str
    sensor: str  # a section of manifests/sensors.toml: the projection of this sensor's scans
    dataroot: Path
    version: str  # the nuScenes table version; "" for a layout without versions
    allow_symlinks_outside: bool

    @property
    def location(self) -> Path: ...  # the folder messages name for the dataset

    @property
    def label_space(self) -> LabelSpace: ...

    @property
    def scene_names(self) -> tuple[str, ...]: ...

    def has_ground_truth(self, name: str) -> bool: ...

    def scene(self, name: str) -> Scene: ...

    def split_scene_names(self, split: str) -> list[str]: ...

    def whole_split_scene_names(self, split: str) -> list[str]: ...

    def scene_input_files(self, name: str) -> list[Path]: ...

    def ground_truth_files(self, name: str) -> list[Path]: ...


def detect_format(root: str | Path) -> DatasetFormat:
    """The layout of a dataset root: kitti where it holds sequences/, nuscenes where it holds a v1.0-* table folder;
    DatasetError naming the root where it holds neither."""
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(root, "is a file, not a dataset root" if root.exists() else "dataset root not found")
    if (root / "sequences").is_dir():
        return DatasetFormat.kitti
    if any(p.is_dir() for p in root.glob("v1.0-*")) or (root / "samples").is_dir():
        return DatasetFormat.nuscenes
    raise DatasetError(root, "holds neither a nuScenes layout (samples/, v1.0-*/) nor a SemanticKITTI one "
                             "(sequences/NN/velodyne/); give the dataset root, or --format")


def open_dataset(root: str | Path, format: str | None = None, version: str | None = None, *,
                 allow_symlinks_outside: bool = False, cache_root: str | Path | None = None) -> Dataset:
    """The dataset at `root` in `format` (None: detect_format). nuScenes needs its table version; a KITTI root has
    none, and a version given with it is refused rather than ignored."""
    fmt = DatasetFormat(format) if format is not None else detect_format(root)
    if fmt == DatasetFormat.kitti:
        if version:
            raise ConfigError(f"{root}: a SemanticKITTI root has no table versions; drop --version {version}")
        from lptpipe.data.kitti_dataset import KittiDataset

        return KittiDataset(root, allow_symlinks_outside=allow_symlinks_outside)
    if not version:
        raise ConfigError(f"{root}: a nuScenes dataset needs --version (v1.0-mini, v1.0-trainval or v1.0-test)")
    from lptpipe.data.nuscenes import NuScenesReader

    return NuScenesReader(root, version, allow_symlinks_outside=allow_symlinks_outside, cache_root=cache_root)


def select_scenes(dataset: Dataset, names: list[str]) -> list[str]:
    """The scenes a user named, as the dataset names them (a KITTI sequence "8" is "08"), in the order given and
    once each; ConfigError naming those the dataset lacks."""
    if dataset.format == DatasetFormat.kitti:
        from lptpipe.data.kitti import select_sequences

        return select_sequences(dataset.reader, list(dict.fromkeys(names)))  # type: ignore[attr-defined]
    names = list(dict.fromkeys(names))
    check_scene_names(dataset, names)
    return names


def check_scene_names(dataset: Dataset, scenes: list[str]) -> None:
    """ConfigError naming every scene the dataset lacks, and what it holds."""
    held = dataset.scene_names
    unknown = [s for s in scenes if s not in set(held)]
    if unknown:
        what = "sequence" if dataset.format == DatasetFormat.kitti else "scene"
        raise ConfigError(
            f"{dataset.location}: no {what} named {', '.join(map(repr, unknown))}; it holds {len(held)} {what}s "
            f"({', '.join(held[:5])}{', ...' if len(held) > 5 else ''})"
        )


def label_space_named(name: str) -> LabelSpace:
    """A label space by the name a model config records (lptpipe.model.config.LABEL_SPACES); ConfigError for
    another."""
    from lptpipe.data.kitti import semantic_kitti_label_space
    from lptpipe.label_space import nuscenes_label_space

    spaces = {"nuscenes": nuscenes_label_space, "semantic-kitti": semantic_kitti_label_space}
    if name not in spaces:
        raise ConfigError(f"unknown label space {name!r}; known: {', '.join(spaces)}")
    return spaces[name]()


def sensor_of(format: str) -> str:
    """The sensor of a dataset format (its section of manifests/sensors.toml), without opening a dataset."""
    if DatasetFormat(format) == DatasetFormat.kitti:
        from lptpipe.data.kitti_dataset import KittiDataset

        return KittiDataset.sensor
    from lptpipe.data.nuscenes import NuScenesReader

    return NuScenesReader.sensor

"""Training samples: every (scene, keyframe) triplet of a split, projected exactly as the pipeline projects it.

A sample is the accumulated triplet t-2..t (fewer members at the start of a scene) built by
lptpipe.training.sample.triplet_sample (the pipeline's merge_scans, project_points with the [project]
parameters and the oracle's rasterisation), normalised and resized by prepare_image / resize_panoptic to the
network's input size, and turned into a TrainingTarget by build_target.

The order is an endless stream of epochs; epoch e is a permutation of the samples drawn from
default_rng([seed, e]). Batch i is the stream positions i*B .. i*B+B-1, so the data order is a pure
function of (seed, batch size, iteration): a resumed run continues it exactly. The optional augmentation
(a random heading and a left-right mirror of the triplet's points, before projection) is drawn from the
stream position too, so it resumes exactly as well.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from lptpipe.data.dataset import Dataset, DatasetFormat
from lptpipe.data.nuscenes import Scene
from lptpipe.errors import DatasetError
from lptpipe.geometry.projection import ProjectionParams
from lptpipe.geometry.transforms import yaw_mirror_transform
from lptpipe.training.sample import triplet_sample

# Splits whose scenes have no panoptic ground truth in any nuScenes release.
SPLITS_WITHOUT_GROUND_TRUTH = ("test",)
# Keeps the augmentation's random stream apart from the sample order's (default_rng([seed, epoch])).
AUGMENTATION_STREAM = 0x61756776
# And the image-wise training's anchor and RoI draws apart from both.
DRAW_STREAM = 0x64726177


@dataclass(frozen=True, order=True)
class SampleKey:
    scene: str
    keyframe: int


def split_samples(reader: Dataset, split: str) -> list[SampleKey]:
    """Every keyframe of every scene of `split` that the dataset holds, scenes in the split's order."""
    where = reader.location
    if split in SPLITS_WITHOUT_GROUND_TRUTH:
        others = "train or valid" if reader.format == DatasetFormat.kitti else "train, val or mini_train"
        raise DatasetError(where, f"split {split!r} has no panoptic ground truth; train on {others}")
    names = reader.split_scene_names(split)
    lacking = [name for name in names if not reader.has_ground_truth(name)]
    if lacking:
        what = "labels/" if reader.format == DatasetFormat.kitti else "panoptic.json / panoptic/"
        raise DatasetError(where, f"no panoptic labels ({what}) for {', '.join(lacking[:5])}: training needs the "
                                  f"ground truth")
    keys = []
    for name in names:
        keys += [SampleKey(name, t) for t in range(len(reader.scene(name).keyframes))]
    if not keys:
        raise DatasetError(where, f"split {split!r} has no keyframes")
    return keys


class SampleOrder:
    """The endless, seeded, epoch-wise shuffled stream of sample indices."""

    def __init__(self, num_items: int, seed: int) -> None:
        if num_items < 1:
            raise ValueError("SampleOrder needs at least one sample")
        self.num_items = num_items
        self.seed = seed
        self._epoch = -1
        self._permutation = np.empty(0, dtype=np.int64)

    def permutation(self, epoch: int) -> np.ndarray:
        if epoch != self._epoch:
            self._permutation = np.random.default_rng([self.seed, epoch]).permutation(self.num_items)
            self._epoch = epoch
        return self._permutation

    def at(self, position: int) -> int:
        epoch, offset = divmod(position, self.num_items)
        return int(self.permutation(epoch)[offset])

    def batch(self, iteration: int, batch_size: int) -> list[int]:
        """The sample indices of batch `iteration` (0-based)."""
        start = iteration * batch_size
        return [self.at(p) for p in range(start, start + batch_size)]

    def position(self, iteration: int, batch_size: int) -> dict[str, int]:
        """Where the stream stands before batch `iteration`: recorded in checkpoints."""
        epoch, offset = divmod(iteration * batch_size, self.num_items)
        return {"position": iteration * batch_size, "epoch": epoch, "offset": offset}


@dataclass(frozen=True)
class ViewAugmentation:
    """A random heading (uniform) and left-right mirror (probability 1/2) per stream position.

    Both are symmetries of a spinning lidar's scan: they move or flip columns of the range image and keep
    every point's range, elevation and ring. Each position draws both numbers whichever are on, so turning
    one on does not change the other's draws.
    """

    yaw: bool
    mirror: bool
    seed: int

    def view(self, position: int) -> np.ndarray | None:
        """The 4x4 transform of the sample at stream `position`; None when neither is on."""
        if not (self.yaw or self.mirror):
            return None
        rng = np.random.default_rng([self.seed, AUGMENTATION_STREAM, position])
        heading, flip = float(rng.uniform(-np.pi, np.pi)), bool(rng.random() < 0.5)
        return yaw_mirror_transform(heading if self.yaw else 0.0, flip and self.mirror)


def draw_seed(seed: int, position: int) -> int:
    """The seed of the anchor and RoI draws of the sample at stream `position` (image-wise training): the same
    whichever process and micro-batch the sample falls to."""
    return int(np.random.default_rng([seed, DRAW_STREAM, position]).integers(0, 2**63 - 1))


@dataclass(frozen=True)
class BatchShare:
    """Which part of each batch a process reads: its rank's slice of the batch (ranks in order), in `accumulate`
    micro-batches. One process with accumulate 1 reads whole batches."""

    rank: int = 0
    world_size: int = 1
    accumulate: int = 1

    def micro_batches(self, batch: list[tuple[int, int]]) -> list[list[tuple[int, int]]]:
        size = len(batch) // (self.world_size * self.accumulate)
        mine = batch[self.rank * size * self.accumulate : (self.rank + 1) * size * self.accumulate]
        return [mine[k * size : (k + 1) * size] for k in range(self.accumulate)]


class BatchPlan(torch.utils.data.Sampler):
    """The batches of iterations start .. stop-1, as lists of (sample index, stream position) (a DataLoader
    batch_sampler): the position draws the sample's augmentation. With a BatchShare, this process's micro-batches
    of each iteration instead, `share.accumulate` items per iteration."""

    def __init__(
        self, order: SampleOrder, batch_size: int, start: int, stop: int, share: BatchShare | None = None
    ) -> None:
        self.order = order
        self.batch_size = batch_size
        self.start = start
        self.stop = stop
        self.share = share if share is not None else BatchShare()

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for iteration in range(self.start, self.stop):
            first = iteration * self.batch_size
            indices = self.order.batch(iteration, self.batch_size)
            yield from self.share.micro_batches([(index, first + k) for k, index in enumerate(indices)])

    def __len__(self) -> int:
        return max(0, self.stop - self.start) * self.share.accumulate


class TripletDataset(torch.utils.data.Dataset):
    """Sample i -> (image (5, h, w) float32 tensor, TrainingTarget) at the network's input size.

    `normalisation` may be set after construction (the statistics are computed from native_image(), never
    augmented). dataset[(i, position)] is sample i under the augmentation of stream `position`; dataset[i]
    and a dataset without augmentation give the triplet as the pipeline sees it.
    """

    def __init__(
        self,
        reader: Dataset,
        keys: Sequence[SampleKey],
        projection: ProjectionParams,
        num_scans: int,
        input_size: tuple[int, int],
        normalisation=None,
        augmentation: ViewAugmentation | None = None,
        mask_gap: int = 1,
        draw_seeds: int | None = None,
    ) -> None:
        self.reader = reader
        self.keys = list(keys)
        self.projection = projection
        self.num_scans = num_scans
        self.input_size = input_size
        self.normalisation = normalisation
        self.augmentation = augmentation
        self.mask_gap = mask_gap
        self.draw_seeds = draw_seeds  # the seed whose draw_seed(seed, position) each target carries; None: none
        self._scenes: dict[str, Scene] = {}

    def __len__(self) -> int:
        return len(self.keys)

    def _scene(self, name: str) -> Scene:
        if name not in self._scenes:
            self._scenes[name] = self.reader.scene(name)
        return self._scenes[name]

    def triplet(self, index: int, view: np.ndarray | None = None):
        """(native image (5, H, W), PanopticImage (H, W)) of sample `index`: the pipeline's own triplet,
        its points moved by the 4x4 `view` first where one is given."""
        key = self.keys[index]
        return triplet_sample(
            self._scene(key.scene), key.keyframe, self.projection, num_scans=self.num_scans, view=view,
            label_space=self.reader.label_space,
        )

    def native_image(self, index: int) -> np.ndarray:
        """(5, H, W) float32 native range image of sample `index` (empty pixels: range -1)."""
        return self.triplet(index)[0]

    def __getitem__(self, item: int | tuple[int, int]):
        from lptpipe.model.preprocess import prepare_image, resize_panoptic
        from lptpipe.model.targets import build_target

        if self.normalisation is None:
            raise RuntimeError("TripletDataset: set the normalisation before reading samples")
        index, position = item if isinstance(item, tuple) else (item, None)
        view = None if self.augmentation is None or position is None else self.augmentation.view(position)
        native, panoptic = self.triplet(index, view)
        image = prepare_image(native, self.normalisation, self.input_size)
        semantic, instance = resize_panoptic(panoptic, self.input_size)
        target = build_target(semantic, instance, mask_gap=self.mask_gap, label_space=self.reader.label_space)
        if self.draw_seeds is not None and position is not None:
            target.draw_seed = draw_seed(self.draw_seeds, position)
        return image, target


def collate(batch: list) -> tuple[torch.Tensor, list]:
    images, targets = zip(*batch, strict=True)
    return torch.stack(images), list(targets)


def _worker_init(_worker_id: int) -> None:
    # The samples are pure functions of their key and stream position, so workers need no seeding;
    # one thread each keeps N workers from oversubscribing the cores the training step uses.
    torch.set_num_threads(1)


def batches(
    dataset: TripletDataset,
    order: SampleOrder,
    batch_size: int,
    start: int,
    stop: int,
    workers: int = 0,
    share: BatchShare | None = None,
) -> Iterator[tuple[torch.Tensor, list]]:
    """(images (B, 5, h, w), targets) of iterations start .. stop-1, in order; with a share, this process's
    micro-batches of each iteration, share.accumulate of them per iteration.

    workers=0 reads in this process. With workers, a torch DataLoader reads ahead; it gets its own
    generator so that creating it draws nothing from the global RNG, which the training step uses
    (RPN / RoI sampling) and a resumed run restores.
    """
    plan = BatchPlan(order, batch_size, start, stop, share)
    if workers == 0:
        for draws in plan:
            yield collate([dataset[draw] for draw in draws])
        return
    loader = torch.utils.data.DataLoader(
        dataset,
        batch_sampler=plan,
        num_workers=workers,
        collate_fn=collate,
        worker_init_fn=_worker_init,
        generator=torch.Generator().manual_seed(order.seed),
        prefetch_factor=2,
    )
    yield from loader

"""Where predictions come from: any callable lidar_token -> labels.

A submission folder and a pipeline work dir both feed the evaluator through the same small
protocol, PredictionSource. Labels are challenge class * 1000 + instance id, one per point of the
keyframe, in the scan's point order; uint16 is what the challenge specifies, any integer dtype with
values in range is accepted (the devkit accepts int32 too). `lptpipe eval --results` validates the folder as
the server would first, so there an int32 file is a problem to fix rather than a file scored.
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path
from typing import Protocol

import numpy as np

from lptpipe.data.npz import MissingKeyError, read_npz_array
from lptpipe.errors import PathError
from lptpipe.taxonomy import LABEL_DIVISOR, NUM_CHALLENGE_CLASSES

MAX_LABEL = (NUM_CHALLENGE_CLASSES - 1) * LABEL_DIVISOR + LABEL_DIVISOR - 1  # 16999


class PredictionError(PathError):
    """A prediction is missing or unusable: its file, or the keyframe a callable source failed on, and the
    problem."""


class PredictionSource(Protocol):
    """A source may also have describe(lidar_token) -> str (e.g. the file's path) for error messages."""

    def __call__(self, lidar_token: str) -> np.ndarray:
        """Panoptic labels of the keyframe whose LIDAR_TOP sample_data token is `lidar_token`."""
        ...


def submission_npz_path(results_dir: Path, split: str, lidar_token: str) -> Path:
    return Path(results_dir) / "panoptic" / split / f"{lidar_token}_panoptic.npz"


class SubmissionFolder:
    """Predictions from a challenge results folder: <results>/panoptic/<split>/<token>_panoptic.npz,
    array under key 'data'."""

    def __init__(self, results_dir: str | Path, split: str) -> None:
        self.results_dir = Path(results_dir)
        self.split = split

    def path(self, lidar_token: str) -> Path:
        return submission_npz_path(self.results_dir, self.split, lidar_token)

    def describe(self, lidar_token: str) -> str:
        return str(self.path(lidar_token))

    def __call__(self, lidar_token: str) -> np.ndarray:
        path = self.path(lidar_token)
        try:
            return read_npz_array(path, "data")
        except FileNotFoundError as e:
            raise PredictionError(path, "missing; every keyframe of the split needs a prediction file") from e
        except MissingKeyError as e:
            raise PredictionError(path, f"no array under key 'data' (keys: {', '.join(e.keys) or 'none'})") from e
        except (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error) as e:
            raise PredictionError(path, f"not a readable .npz file ({e})") from e


def check_prediction(labels: object, num_points: int, where: str | Path) -> np.ndarray:
    """The labels as an integer array, or a PredictionError saying what is wrong with them."""
    if not isinstance(labels, np.ndarray):
        raise PredictionError(where, f"labels must be a numpy array, got {type(labels).__name__}")
    if labels.ndim != 1:
        raise PredictionError(where, f"labels must be 1-D, got shape {labels.shape}")
    kind, size = labels.dtype.kind, labels.dtype.itemsize
    # What the devkit can score: 8-bit types overflow at // 1000, uint64 turns class indices into floats.
    if not ((kind == "u" and size in (2, 4)) or (kind == "i" and size >= 2)):
        raise PredictionError(where, f"labels must be uint16 (int16..int64, uint32 are read too), got {labels.dtype}")
    if labels.shape[0] != num_points:
        raise PredictionError(where, f"{labels.shape[0]} labels for a keyframe of {num_points} points")
    if num_points:
        low, high = int(labels.min()), int(labels.max())
        if low < 0:
            raise PredictionError(where, f"negative label {low}")
        if high > MAX_LABEL:
            raise PredictionError(where, f"label {high} has class {high // LABEL_DIVISOR}; classes are 0..16")
    return labels

"""Frames to a video file: mp4 (H.264, through imageio's ffmpeg plugin, the optional extra `video`) or GIF
(Pillow). Written atomically: a failure on the way leaves no file, or the earlier one."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from PIL import Image

from lptpipe.atomic import atomic_write
from lptpipe.errors import ConfigError

VIDEO_KINDS = ("mp4", "gif", "none")
# The rate of each dataset format's keyframes, a video's frames by default: nuScenes annotates 2 scans a second,
# SemanticKITTI every scan of its 10 Hz LiDAR.
KEYFRAME_HZ = {"nuscenes": 2.0, "kitti": 10.0}
INSTALL_HINT = "pip install -e '.[video]'"


def keyframe_rate(dataset_format: str) -> float:
    """Keyframes a second of a dataset format (lptpipe.data.dataset.DatasetFormat)."""
    return KEYFRAME_HZ[str(dataset_format)]


def mp4_supported() -> bool:
    """Whether imageio and its ffmpeg plugin (the optional extra `video`) are there to write mp4."""
    try:
        check_video_support("mp4")
    except ConfigError:
        return False
    return True


def check_video_support(kind: str) -> None:
    """ConfigError, before anything is written, where this machine cannot write videos of `kind`."""
    if kind not in VIDEO_KINDS:
        raise ConfigError(f"--video {kind}: give one of {', '.join(VIDEO_KINDS)}")
    if kind != "mp4":
        return
    try:
        import imageio  # noqa: F401
        import imageio_ffmpeg

        imageio_ffmpeg.get_ffmpeg_exe()
    except (ImportError, RuntimeError) as e:
        raise ConfigError(f"--video mp4 needs imageio and its ffmpeg plugin ({e}): install them with "
                          f"`{INSTALL_HINT}`, or pass --video gif (Pillow only) or --video none") from None


def _write_mp4(tmp: Path, frames: Iterable[np.ndarray], fps: float) -> int:
    import imageio.v2 as imageio

    count = 0
    # Frames come padded to a multiple of 16 (compose.py), which H.264 in yuv420p takes without rescaling. Preset
    # veryfast: half the encoding time of the default (medium) for a file a quarter larger.
    with imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", quality=8,
                            pixelformat="yuv420p", macro_block_size=16, ffmpeg_log_level="error",
                            output_params=["-preset", "veryfast"]) as writer:
        for frame in frames:
            writer.append_data(frame)
            count += 1
    return count


def _write_gif(tmp: Path, frames: Iterable[np.ndarray], fps: float) -> int:
    # One palette for the whole video, from its first frame: the colours are a fixed set, and quantising each
    # frame on its own would make the same track flicker between shades.
    palette = None
    images = []
    for frame in frames:
        image = Image.fromarray(frame, "RGB")
        if palette is None:
            palette = image.quantize(colors=256, method=Image.Quantize.FASTOCTREE)
            images.append(palette)
        else:
            images.append(image.quantize(palette=palette, dither=Image.Dither.NONE))
    if not images:
        raise ValueError("no frames to write")
    images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    return len(images)


def write_video(path: Path, frames: Iterable[np.ndarray], fps: float, kind: str) -> int:
    """Write the (H, W, 3) uint8 frames, all of one size, to `path` as `kind` (mp4 or gif); returns how many."""
    path = Path(path)
    write = {"mp4": _write_mp4, "gif": _write_gif}[kind]
    count = 0

    def run(tmp: Path) -> None:
        nonlocal count
        count = write(tmp, frames, fps)

    # The temporary name keeps the suffix: ffmpeg picks the container from it.
    atomic_write(path, run, tmp=path.with_name(f".{path.stem}.{os.getpid()}.tmp{path.suffix}"))
    return count

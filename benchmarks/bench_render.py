"""`lptpipe render` speed: seconds per bird's-eye frame and per 40-keyframe scene, against a matplotlib reference.

A synthetic v1.0-mini scene (40 keyframes) is generated into a temp dir; each scan is resampled to exactly
--points points (35,000, a real nuScenes scan's size), and the prediction is its ground truth with other ids, an
identity switch, a missed and a false-positive track and 5 % of the points in a wrong class, so every panel has
something to draw. Two renderers draw the same frames (ground truth | prediction | errors, the track ids, the
legends) and write them as PNG:

- lptpipe: lptpipe.render (numba rasterisation, Pillow text and PNG), as `lptpipe render` runs it;
- reference: matplotlib's Agg backend, a scatter of the same points in the same colours per panel, the same ids as
  text, savefig to PNG at the same pixel size.

Per frame: the median over the scene's frames, warm (numba's compile or cache load is timed apart). Per scene:
reading the scans and labels, the scene's colours and errors, every frame and its PNG, and the mp4 (where
imageio is installed) or else the GIF. Run: python benchmarks/bench_render.py [--points 35000] [--keyframes 40]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from lptpipe.data.nuscenes import NuScenesReader
from lptpipe.data.synth import make_dataset
from lptpipe.render.bev import BevGrid, ego_points
from lptpipe.render.frames import ERROR_COLOURS, FrameData, prediction_colours, prepare_scene, render_frame
from lptpipe.render.labels import track_mask
from lptpipe.render.palette import colour_table
from lptpipe.taxonomy import load_taxonomy

PANEL = 576  # lptpipe/commands/render.py PANEL_PIXELS


def resampled(n_points: int, size: int, rng: np.random.Generator) -> np.ndarray:
    """Indices that take a scan of `size` points to exactly n_points (all of them first, then repeats)."""
    if n_points <= size:
        return np.sort(rng.choice(size, n_points, replace=False))
    return np.concatenate([np.arange(size), rng.integers(0, size, n_points - size)])


def perturbed(gt: np.ndarray, t: int, rng: np.random.Generator) -> np.ndarray:
    """A prediction from the ground truth: other ids, a switch from frame 10 on, a track lost and a ghost."""
    pred = gt.astype(np.int64)
    things = track_mask(pred)
    pred[things] = (pred[things] // 1000) * 1000 + 999 - pred[things] % 1000
    ids = np.unique(pred[things])
    if len(ids) > 3:
        if t >= 10:
            pred[pred == ids[0]] = (ids[0] // 1000) * 1000 + 1
        pred[pred == ids[1]] = 11000  # missed, as road
    road = np.flatnonzero(pred // 1000 == 11)[:60]
    pred[road] = 4500  # a false positive car
    noisy = rng.random(len(pred)) < 0.05
    pred[noisy & ~track_mask(pred)] = rng.choice([13000, 14000, 15000, 16000], int((noisy & ~track_mask(pred)).sum()))
    return pred.astype(np.uint16)


def load_scene(reader: NuScenesReader, name: str, n_points: int) -> list[FrameData]:
    tax = load_taxonomy()
    rng = np.random.default_rng(0)
    frames = []
    for t, scan in enumerate(reader.scene(name).keyframes):
        cloud = scan.load_points()
        gt = tax.general_label_to_challenge_label(scan.load_panoptic(cloud.num_points))
        keep = resampled(n_points, cloud.num_points, rng)
        xyz = ego_points(cloud.points[keep], scan.sensor_to_ego)
        xyz[cloud.num_points:] += rng.normal(0, 0.05, (len(keep) - min(len(keep), cloud.num_points), 3))
        frames.append(FrameData(xyz, perturbed(gt[keep], t, rng), gt[keep]))
    return frames


def write_png(path: Path, image: np.ndarray) -> None:
    from lptpipe.commands.render import write_png as write

    write(path, image)


def lptpipe_frame(frame: FrameData, t: int, plan, out: Path) -> np.ndarray:
    image = render_frame(frame, t, len(plan.errors), plan)
    write_png(out / f"{t:03d}.png", image)
    return image


def reference_frame(frame: FrameData, t: int, plan, out: Path, fig_size: tuple[int, int]) -> None:
    """The same three panels with matplotlib: a scatter per panel, the ids as text, savefig."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lptpipe.render.bev import label_centroids

    width, height = fig_size
    fig, axes = plt.subplots(1, 3, figsize=(width / 100, height / 100), dpi=100, facecolor="#0e0e12")
    errors = plan.errors[t]
    error_colours = np.array([ERROR_COLOURS[k] for k in range(len(ERROR_COLOURS))], dtype=np.uint8)
    panels = (
        (frame.gt, colour_table(frame.gt, plan.gt_colours), "ground truth"),
        (frame.pred, colour_table(frame.pred, prediction_colours(frame, plan)), "prediction"),
        (None, error_colours[errors.kind], "errors"),
    )
    r = plan.grid.range_m
    for ax, (labels, colours, caption) in zip(axes, panels, strict=True):
        ax.set_facecolor("#0e0e12")
        order = np.argsort(errors.kind if labels is None else labels // 1000 < 11, kind="stable")
        ax.scatter(-frame.xyz[order, 1], frame.xyz[order, 0], c=colours[order] / 255.0, s=1, marker="s", lw=0)
        if labels is not None:
            ids, centre, counts = label_centroids(frame.xyz[:, :2], labels, track_mask(labels))
            for i, (x, y), n in zip(ids.tolist(), centre.tolist(), counts.tolist(), strict=True):
                if n >= 5 and abs(x) < r and abs(y) < r:
                    ax.text(-y, x, str(i % 1000), color="white", fontsize=7)
        ax.set_xlim(-r, r)
        ax.set_ylim(-r, r)
        ax.set_title(caption, color="white", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(f"{plan.scene} keyframe {t:03d} · {errors.summary()}", color="white", fontsize=9)
    fig.savefig(out / f"ref-{t:03d}.png", dpi=100, facecolor=fig.get_facecolor())
    plt.close(fig)


def write_video(path: Path, frames, fps: float = 2.0) -> str:
    from lptpipe.render.video import write_video as write

    try:
        import imageio_ffmpeg  # noqa: F401

        kind = "mp4"
    except ImportError:
        kind = "gif"
    write(path.with_suffix(f".{kind}"), frames, fps, kind)
    return kind


def main() -> None:
    from machine import cpu_name

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points", type=int, default=35_000)
    parser.add_argument("--keyframes", type=int, default=40)
    parser.add_argument("--range", type=float, default=50.0)
    args = parser.parse_args()
    print(f"machine: {cpu_name()}, {os.cpu_count()} cores, numpy {np.__version__}; one process")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = make_dataset(tmp / "data", version="v1.0-mini", scenes=1, keyframes=args.keyframes)
        reader = NuScenesReader(root, "v1.0-mini")
        name = reader.scene_names[0]
        grid = BevGrid(args.range, PANEL)

        # Warm-up: numba's compile (or its cache's load) and the font, timed apart from the frames.
        start = time.perf_counter()
        warm = load_scene(reader, name, args.points)[:2]
        render_frame(warm[0], 0, 2, prepare_scene(name, warm, grid, compare=True))
        warm_s = time.perf_counter() - start

        out = tmp / "lptpipe"
        (out / name).mkdir(parents=True)
        start = time.perf_counter()
        frames = load_scene(reader, name, args.points)
        load_s = time.perf_counter() - start
        plan = prepare_scene(name, frames, grid, compare=True)
        prepare_s = time.perf_counter() - start - load_s
        per_frame = []

        def drawn():
            for t, frame in enumerate(frames):
                t0 = time.perf_counter()
                image = lptpipe_frame(frame, t, plan, out / name)
                per_frame.append(time.perf_counter() - t0)
                yield image

        kind = write_video(out / name, drawn())
        scene_s = time.perf_counter() - start
        video_s = scene_s - load_s - prepare_s - sum(per_frame)
        size = render_frame(frames[0], 0, len(frames), plan).shape

        ref_out = tmp / "reference"
        ref_out.mkdir()
        reference_frame(frames[0], 0, plan, ref_out, (size[1], size[0]))  # matplotlib's own warm-up
        ref_frame = []
        for t, frame in enumerate(frames):
            t0 = time.perf_counter()
            reference_frame(frame, t, plan, ref_out, (size[1], size[0]))
            ref_frame.append(time.perf_counter() - t0)
        ref_scene_s = load_s + prepare_s + sum(ref_frame) + video_s  # the same reading, colours and video

    ours, theirs = statistics.median(per_frame), statistics.median(ref_frame)
    print(f"scene {name}: {len(frames)} keyframes of {args.points} points, frames {size[1]} x {size[0]} px "
          f"(3 panels of {PANEL} px, range {args.range:g} m); video {kind}")
    print(f"warm-up (numba compile or cache load, font): {warm_s:.2f} s")
    print("\n| | lptpipe | matplotlib reference | ratio |")
    print("|---|---:|---:|---:|")
    print(f"| s per frame (3 panels + PNG), median | {ours:.3f} | {theirs:.3f} | {theirs / ours:.1f}x |")
    print(f"| s per scene of {len(frames)} keyframes (read, colours and errors, frames, PNGs, {kind}) | "
          f"{scene_s:.2f} | {ref_scene_s:.2f} | {ref_scene_s / scene_s:.1f}x |")
    print(f"\nlptpipe's scene: read {load_s:.2f} s, colours and errors {prepare_s:.2f} s, frames "
          f"{sum(per_frame):.2f} s (slowest {max(per_frame):.3f} s), video {video_s:.2f} s")
    print(f"goals: at most 0.2 s a frame ({'met' if ours <= 0.2 else 'missed'}), a {len(frames)}-keyframe scene "
          f"in under 10 s ({'met' if scene_s < 10 else 'missed'})")


if __name__ == "__main__":
    main()

"""The infer stage's model backend: checkpoint resolution, device checks, back to the native size with compact
ids, and the real pipeline (`lptpipe run --backend model`) on a synthetic mini scene with a random-init lite
checkpoint: it runs, its outputs obey the invariants, it is byte-identical run to run, and a new checkpoint reruns
infer and the stages after it only."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import cli

import lptpipe.inference.model_backend as model_backend
from lptpipe.errors import ConfigError
from lptpipe.geometry.projection import ProjectionParams
from lptpipe.inference.backend import TripletInput
from lptpipe.inference.model_backend import ModelBackend, prediction_to_native, resolve_checkpoint
from lptpipe.model.checkpoint import load_checkpoint, save_checkpoint
from lptpipe.model.config import load_model_config
from lptpipe.model.efficientlpt import PanopticPrediction, build_efficientlpt
from lptpipe.model.flip_inference import flip_range_image, unflip_detection
from lptpipe.model.normalisation import normalisation_from_images
from lptpipe.model.preprocess import prepare_image
from lptpipe.panoptic_image import compact_instances
from lptpipe.pipeline.params import load_stage_defaults
from lptpipe.training.sample import triplet_sample

SCENE = "scene-0103"
STAGES = ("accumulate", "project", "infer", "backproject", "segregate", "stitch")


@pytest.fixture(scope="module")
def samples(mini_reader):
    scene = mini_reader.scene(SCENE)
    params = ProjectionParams.from_mapping(load_stage_defaults()["project"])
    return [triplet_sample(scene, t, params) for t in range(len(scene.keyframes))]


def make_checkpoint(path: Path, samples, seed: int) -> Path:
    torch.manual_seed(seed)
    normalisation = normalisation_from_images([image for image, _ in samples])
    save_checkpoint(path, build_efficientlpt(load_model_config("efficientlpt-lite"), normalisation))
    return path


@pytest.fixture(scope="module")
def checkpoint(samples, tmp_path_factory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("model") / "random-lite.safetensors", samples, seed=0)


def triplet_inputs(samples, indices) -> list[TripletInput]:
    return [
        TripletInput(scene=SCENE, triplet=i, image=samples[i][0], pixel_point=np.zeros(1), ground_truth=None)
        for i in indices
    ]


# Resolution and settings ----------------------------------------------------------------------------------------


def test_resolve_checkpoint(tmp_path: Path, checkpoint: Path, monkeypatch) -> None:
    assert resolve_checkpoint(str(checkpoint)) == checkpoint.resolve()
    with pytest.raises(ConfigError, match=r"absent.safetensors: model checkpoint not found \(--checkpoint\)"):
        resolve_checkpoint(tmp_path / "absent.safetensors")
    monkeypatch.setattr(model_backend, "DEFAULT_CHECKPOINT", tmp_path / "assets" / "efficientlpt-lite.safetensors")
    with pytest.raises(ConfigError, match=r"efficientlpt-lite.safetensors: the shipped .* pass --checkpoint"):
        resolve_checkpoint(None)
    monkeypatch.setattr(model_backend, "DEFAULT_CHECKPOINT", checkpoint)
    assert resolve_checkpoint(None) == checkpoint


def test_the_shipped_checkpoint_lives_in_the_package_assets() -> None:
    import lptpipe

    expected = Path(lptpipe.__file__).resolve().parent / "assets" / "efficientlpt-lite.safetensors"
    assert model_backend.DEFAULT_CHECKPOINT == expected


def test_device_and_autocast_settings_are_checked(checkpoint: Path) -> None:
    with pytest.raises(ConfigError, match=r"autocast = true needs infer\.device = cuda"):
        ModelBackend.from_checkpoint(str(checkpoint), device="cpu", autocast=True)
    with pytest.raises(ConfigError, match=r"infer\.device must be 'cpu' or 'cuda'"):
        ModelBackend.from_checkpoint(str(checkpoint), device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="no usable CUDA device"):
            ModelBackend.from_checkpoint(str(checkpoint), device="cuda")
    backend = ModelBackend.from_checkpoint(str(checkpoint))
    assert backend.name == "model" and not backend.needs_ground_truth()
    assert backend.raw_inputs() == [checkpoint.resolve()]
    assert not backend.model.training


# Back to the native size -------------------------------------------------------------------------------------------


def test_compact_instances_drops_vanished_ids_and_keeps_order() -> None:
    semantic = np.array([[4, 4, 7, 11], [0, 8, 8, 16]], dtype=np.int64)
    instance = np.array([[2, 2, 4, 0], [0, 5, 5, 0]], dtype=np.int64)  # ids 1 and 3 vanished
    out = compact_instances(semantic, instance, np.array([7, 4, 1, 7, 8]), np.array([0.9, 0.8, 0.7, 0.6, 0.5]))
    out.validate()
    np.testing.assert_array_equal(out.instance, [[1, 1, 2, 0], [0, 3, 3, 0]])
    np.testing.assert_array_equal(out.instance_class, [4, 7, 8])
    np.testing.assert_allclose(out.instance_score, [0.8, 0.6, 0.5])
    assert (out.semantic.dtype, out.instance.dtype, out.instance_class.dtype, out.instance_score.dtype) == (
        np.uint8, np.uint16, np.uint8, np.float32)


def test_prediction_to_native_shrinks_masks_empty_pixels_and_recompacts() -> None:
    # A 4 x 8 prediction (as B5's 256 x 4096 over a 128 x 2048 image) back to 2 x 4: nearest reads the odd rows
    # and columns, so instance 1 (even pixels only) vanishes; instance 3 sits on a pixel without a point.
    semantic = torch.full((4, 8), 11, dtype=torch.int64)
    instance = torch.zeros((4, 8), dtype=torch.int64)
    semantic[0, 0], instance[0, 0] = 4, 1
    semantic[1, 1:4], instance[1, 1:4] = 7, 2
    semantic[3, 7], instance[3, 7] = 8, 3
    semantic[3, 5], instance[3, 5] = 4, 4
    prediction = PanopticPrediction(semantic, instance, torch.tensor([4, 7, 8, 4]), torch.tensor([0.9, 0.8, 0.7, 0.6]))
    image = np.zeros((5, 2, 4), dtype=np.float32)
    image[0] = 10.0
    image[0, 1, 3] = -1.0  # empty: where instance 3 lands
    out = prediction_to_native(prediction, image)
    np.testing.assert_array_equal(out.semantic, [[7, 7, 11, 11], [11, 11, 4, 0]])
    np.testing.assert_array_equal(out.instance, [[1, 1, 0, 0], [0, 0, 2, 0]])
    np.testing.assert_array_equal(out.instance_class, [7, 4])
    np.testing.assert_allclose(out.instance_score, [0.8, 0.6])


def test_infer_gives_valid_native_panoptic_images_deterministically(samples, checkpoint: Path) -> None:
    backend = ModelBackend.from_checkpoint(str(checkpoint))
    batch = triplet_inputs(samples, [1, 4])
    first = backend.infer(batch)
    second = backend.infer(batch)
    assert len(first) == 2 and backend.infer([]) == []
    total = 0
    for out, again, item in zip(first, second, batch, strict=True):
        out.validate()
        assert out.semantic.shape == out.instance.shape == item.image.shape[1:]
        assert (out.semantic.dtype, out.instance.dtype) == (np.uint8, np.uint16)
        k = out.num_instances
        total += k
        assert sorted(set(np.unique(out.instance)) - {0}) == list(range(1, k + 1))
        empty = item.image[0] < 0
        assert (out.semantic[empty] == 0).all() and (out.instance[empty] == 0).all()
        thing = (out.semantic >= 1) & (out.semantic <= 10)
        np.testing.assert_array_equal(thing, out.instance > 0)
        assert ((out.instance_score > 0) & (out.instance_score <= 1)).all()
        for field in ("semantic", "instance", "instance_class", "instance_score"):
            np.testing.assert_array_equal(getattr(out, field), getattr(again, field))
    assert total > 0  # a random network at score threshold 0 claims instances: the checks above had work to do


def test_a_prediction_does_not_depend_on_what_shares_its_batch(samples, checkpoint: Path) -> None:
    """infer.batch_size is throughput only: the range-guided convs normalise their offsets per image in
    evaluation mode (lptpipe.model.range_guided_conv), the rest of the network is per image anyway."""
    model = load_checkpoint(checkpoint).eval()
    images = torch.stack([prepare_image(samples[i][0], model.normalisation, model.input_size) for i in (1, 4)])
    with torch.no_grad():
        logits, detections = model.detect(images)
        for i in range(2):
            logits_alone, (alone,) = model.detect(images[i : i + 1])
            torch.testing.assert_close(logits[i : i + 1], logits_alone, atol=1e-4, rtol=1e-4)
            assert alone["boxes"].shape[0] > 0
            for key in ("boxes", "scores", "labels", "mask_logits"):
                torch.testing.assert_close(detections[i][key], alone[key], atol=1e-3, rtol=1e-4)


# Through the pipeline -------------------------------------------------------------------------------------------------


def run_model(data: Path, work: Path, checkpoint: Path) -> tuple[int, str]:
    return cli("run", "--data", data, "--version", "v1.0-mini", "--scene", SCENE, "--work", work,
               "--backend", "model", "--checkpoint", checkpoint, "--quiet")


def check_infer_output(work: Path, samples) -> int:
    """Invariants of every triplet's panoptic image in infer.parquet; returns the number of instances."""
    from lptpipe.pipeline.parquet_io import RowGroupReader
    from lptpipe_stages import infer, project

    height, width = project.image_size(work / SCENE / "project.parquet")
    total = 0
    with RowGroupReader(work / SCENE / "infer.parquet", infer.SCHEMA) as reader:
        assert reader.num_row_groups == len(samples)
        for t in range(reader.num_row_groups):
            panoptic = infer.panoptic_from_columns(reader.read_row_group(t), height, width)  # compact ids or error
            panoptic.validate()
            semantic, instance = panoptic.semantic, panoptic.instance
            assert (instance[semantic == 0] == 0).all() and (instance[semantic >= 11] == 0).all()
            assert (instance[(semantic >= 1) & (semantic <= 10)] > 0).all()
            assert ((panoptic.instance_class >= 1) & (panoptic.instance_class <= 10)).all()
            empty = samples[t][0][0] < 0
            assert (semantic[empty] == 0).all()
            total += panoptic.num_instances
    return total


def test_model_backend_through_the_pipeline(mini_root: Path, samples, checkpoint: Path, tmp_path: Path) -> None:
    from lptpipe.pipeline.run_config import RunSettings
    from lptpipe.workdir import execute

    checkpoint = Path(shutil.copy(checkpoint, tmp_path / "model.safetensors"))  # this test rewrites it
    first, second = tmp_path / "first", tmp_path / "second"
    code, output = run_model(mini_root, first, checkpoint)
    assert code == 0, output
    assert check_infer_output(first, samples) > 0
    code, output = run_model(mini_root, second, checkpoint)
    assert code == 0, output
    for stage in STAGES:
        assert (first / SCENE / f"{stage}.parquet").read_bytes() == (second / SCENE / f"{stage}.parquet").read_bytes()

    settings = RunSettings(dataroot=str(mini_root), version="v1.0-mini", scenes=(SCENE,),
                           overrides=("infer.backend=model",), checkpoint=str(checkpoint))
    unchanged = execute(first, settings, show_progress=False)
    assert unchanged.ok and set(unchanged.scene(SCENE).statuses().values()) == {"skipped"}
    # Another network in the same file: the checkpoint's digest is in infer's fingerprint.
    before = (first / SCENE / "infer.parquet").read_bytes()
    make_checkpoint(checkpoint, samples, seed=1)
    rerun = execute(first, settings, show_progress=False)
    assert rerun.ok
    assert rerun.scene(SCENE).statuses() == {
        "accumulate": "skipped", "project": "skipped",
        "infer": "ran", "backproject": "ran", "segregate": "ran", "stitch": "ran",
    }
    assert (first / SCENE / "infer.parquet").read_bytes() != before
    check_infer_output(first, samples)
    # A fusion constant of this run only: infer and the stages after it rerun.
    looser = RunSettings(dataroot=str(mini_root), version="v1.0-mini", scenes=(SCENE,), checkpoint=str(checkpoint),
                         overrides=("infer.backend=model", "infer.fusion_overlap_thresh=1"))
    rerun = execute(first, looser, show_progress=False)
    assert rerun.ok and rerun.scene(SCENE).statuses()["infer"] == "ran"
    assert rerun.scene(SCENE).statuses()["project"] == "skipped"
    check_infer_output(first, samples)
    gated = RunSettings(dataroot=str(mini_root), version="v1.0-mini", scenes=(SCENE,), checkpoint=str(checkpoint),
                        overrides=("infer.backend=model", "infer.fusion_overlap_thresh=1", "infer.range_gate=0.5"))
    rerun = execute(first, gated, show_progress=False)
    assert rerun.ok and rerun.scene(SCENE).statuses()["infer"] == "ran"
    check_infer_output(first, samples)


def test_the_range_gate_redraws_masks_for_a_run(samples, checkpoint: Path) -> None:
    batch = triplet_inputs(samples, [1, 4])
    default = ModelBackend.from_checkpoint(str(checkpoint), fusion={"overlap_thresh": 1.0})
    gated = ModelBackend.from_checkpoint(str(checkpoint), fusion={"overlap_thresh": 1.0},
                                         range_gate={"range_gate": 0.5, "range_gate_fill_width": 1.5})
    assert default.model.fusion.range_gate == 0.0 and gated.model.fusion.range_gate == 0.5
    plain, first, second = default.infer(batch), gated.infer(batch), gated.infer(batch)
    for a, b in zip(first, second, strict=True):
        assert np.array_equal(a.semantic, b.semantic) and np.array_equal(a.instance, b.instance)
    assert any(not np.array_equal(a.instance, b.instance) for a, b in zip(plain, first, strict=True))
    assert sum(p.num_instances for p in first) > 0
    with pytest.raises(ValueError, match="unknown range gate setting 'depth'"):
        ModelBackend.from_checkpoint(str(checkpoint), range_gate={"depth": 1.0})


def test_the_flip_is_its_own_inverse_through_the_network(samples, checkpoint: Path) -> None:
    """The flip test of the flipped scan is the flip test of the scan, flipped: both views are treated
    alike and the merge flips back to the right coordinates."""
    model = load_checkpoint(checkpoint).eval()
    native = samples[1][0]
    image = prepare_image(native, model.normalisation, model.input_size)[None]
    flipped = prepare_image(flip_range_image(native), model.normalisation, model.input_size)[None]
    with torch.no_grad():
        logits, (found,) = model.detect_flipped(image, flipped)
        logits_m, (found_m,) = model.detect_flipped(flipped, image)
    assert found["boxes"].shape[0] > 0
    torch.testing.assert_close(logits, logits_m.flip(-1), atol=1e-4, rtol=1e-4)
    back = unflip_detection(found_m, model.input_size[1])
    order, order_m = torch.argsort(found["scores"]), torch.argsort(back["scores"])
    torch.testing.assert_close(found["scores"][order], back["scores"][order_m], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(found["boxes"][order], back["boxes"][order_m], atol=1e-3, rtol=1e-4)


def test_the_flip_test_merges_both_views_for_a_run(samples, checkpoint: Path) -> None:
    batch = triplet_inputs(samples, [1, 4])
    plain = ModelBackend.from_checkpoint(str(checkpoint), fusion={"overlap_thresh": 1.0})
    both = ModelBackend.from_checkpoint(str(checkpoint), fusion={"overlap_thresh": 1.0}, flip_test=True)
    first, second, alone = both.infer(batch), both.infer(batch), plain.infer(batch)
    for a, b in zip(first, second, strict=True):
        assert np.array_equal(a.semantic, b.semantic) and np.array_equal(a.instance, b.instance)
    assert any(not np.array_equal(a.semantic, b.semantic) for a, b in zip(alone, first, strict=True))
    assert sum(p.num_instances for p in first) > 0
    for prediction, item in zip(first, batch, strict=True):
        assert prediction.semantic.shape == item.image.shape[1:]
        assert np.all(prediction.semantic[item.image[0] < 0] == 0)  # empty pixels stay void


def test_fusion_constants_can_be_replaced_for_a_run(samples, checkpoint: Path) -> None:
    batch = triplet_inputs(samples, [1, 4])
    default = ModelBackend.from_checkpoint(str(checkpoint))
    loose = ModelBackend.from_checkpoint(str(checkpoint), fusion={"overlap_thresh": 1.0})
    strict = ModelBackend.from_checkpoint(str(checkpoint), fusion={"score_thresh": 1.0})
    assert default.model.fusion.overlap_thresh == 0.1 and loose.model.fusion.overlap_thresh == 1.0
    counts = {name: sum(p.num_instances for p in backend.infer(batch))
              for name, backend in [("default", default), ("loose", loose), ("strict", strict)]}
    # A random network's overlapping masks: the overlap filter drops most of them, 1.0 drops none that wins a pixel;
    # no score reaches 1.0.
    assert counts["loose"] > counts["default"] > 0 and counts["strict"] == 0, counts
    with pytest.raises(ValueError, match="unknown fusion setting 'overlap'; known: score_thresh, overlap_thresh"):
        ModelBackend.from_checkpoint(str(checkpoint), fusion={"overlap": 1.0})


def test_a_checkpoint_trained_on_another_projection_is_refused_before_any_work(mini_root: Path, samples,
                                                                                tmp_path: Path) -> None:
    import json

    torch.manual_seed(0)
    model = build_efficientlpt(load_model_config("efficientlpt-lite"), normalisation_from_images([samples[0][0]]))
    trained = {**load_stage_defaults()["project"], "height": 64, "fov_up_deg": 3.0}
    checkpoint = tmp_path / "other-projection.safetensors"
    data = {"version": "v1.0-trainval", "split": "train", "num_scans": 2}
    save_checkpoint(checkpoint, model, metadata={"projection": json.dumps(trained), "data": json.dumps(data)})
    code, output = run_model(mini_root, tmp_path / "work", checkpoint)
    assert code == 2 and "the network was trained on range images this run's projection does not make" in output
    assert ("accumulate.num_scans 2 in training, 3 here; project.fov_up_deg 3.0 in training, 11.1683 here; "
            "project.height 64 in training, 128 here") in output, output
    assert ("--set accumulate.num_scans=2 --set project.fov_up_deg=3.0 --set project.height=64" in output
            and "stage run(s)" not in output)
    assert not (tmp_path / "work").exists()
    # With the projection it was trained on, the run goes ahead.
    code, output = cli("run", "--data", mini_root, "--version", "v1.0-mini", "--scene", SCENE, "--work",
                       tmp_path / "work", "--backend", "model", "--checkpoint", checkpoint, "--quiet",
                       "--set", "project.height=64", "--set", "project.fov_up_deg=3.0", "--set",
                       "accumulate.num_scans=2", "--only", "accumulate")
    assert code == 0, output

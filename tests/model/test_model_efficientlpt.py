"""The composed EfficientLPT: shapes at every level (lite; B5 as a slow test), gradients from every loss, output
invariants, determinism, and learning (a lite network overfits one synthetic triplet)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from lptpipe.model.config import load_model_config
from lptpipe.model.efficientlpt import EfficientLPT, PanopticPrediction, build_efficientlpt
from lptpipe.model.normalisation import Normalisation, normalisation_from_images
from lptpipe.model.preprocess import prepare_image, resize_panoptic
from lptpipe.model.semantic_loss import IGNORE_LABEL
from lptpipe.model.targets import TrainingTarget, build_target

LITE = "efficientlpt-lite"
CAR, PEDESTRIAN = 4, 7  # challenge ids
MIN_INSTANCE_PIXELS = 20  # at the lite input size: the instances the overfit test must recover


@pytest.fixture(scope="module")
def normalisation(mini_samples) -> Normalisation:
    return normalisation_from_images([image for image, _ in mini_samples])


def lite_model(normalisation: Normalisation, seed: int = 0) -> EfficientLPT:
    torch.manual_seed(seed)
    return build_efficientlpt(load_model_config(LITE), normalisation, generator=torch.Generator().manual_seed(seed))


def network_sample(sample, size: tuple[int, int]) -> tuple[np.ndarray, TrainingTarget]:
    """The native image and its training target at `size`."""
    image, panoptic = sample
    return image, build_target(*resize_panoptic(panoptic, size))


def count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def test_lite_shapes_at_every_level(mini_samples, normalisation) -> None:
    model = lite_model(normalisation).eval()
    config = model.config
    images = torch.stack([prepare_image(image, normalisation, config.input_size) for image, _ in mini_samples[:2]])
    assert images.shape == (2, 5, 64, 1024)
    with torch.no_grad():
        dense = model.dense(images)
        proposals, losses = model.rpn(dense.pyramid, config.input_size)
        detections = model.roi_heads(dense.pyramid, proposals, dense.semantic_feature, config.input_size)
        predictions = model(images)
    assert {k: tuple(v.shape) for k, v in dense.pyramid.items()} == {
        "p4": (2, 64, 16, 256), "p8": (2, 64, 8, 128), "p16": (2, 64, 4, 64), "p32": (2, 64, 2, 32)}
    assert {k: tuple(v.shape) for k, v in dense.range_features.items()} == {
        "r4": (2, 8, 16, 256), "r8": (2, 8, 8, 128), "r16": (2, 16, 4, 64), "r32": (2, 128, 2, 32)}
    assert dense.semantic_logits.shape == (2, 16, 64, 1024)
    assert dense.semantic_feature.shape == (2, 128, 16, 256)
    assert losses == {} and all(p.shape[1] == 4 and 0 < p.shape[0] <= 300 for p in proposals)
    for detection in detections:
        d = detection["boxes"].shape[0]
        assert 0 < d <= 100
        assert detection["mask_logits"].shape == (d, 14, 14) and detection["labels"].max() < 10
    assert len(predictions) == 2
    for p in predictions:
        assert isinstance(p, PanopticPrediction)
        assert p.semantic.shape == p.instance.shape == (64, 1024)
        assert p.semantic.dtype == p.instance.dtype == p.instance_class.dtype == torch.int64
        assert p.instance_score.dtype == torch.float32
    assert 3.5e6 < count(model) < 5e6  # the lite TOML says "about 4.2 M"


def check_prediction_invariants(p: PanopticPrediction) -> None:
    k = p.num_instances
    assert p.instance_class.shape == p.instance_score.shape == (k,)
    ids = torch.unique(p.instance)
    assert ids.tolist() == list(range(0 if bool((p.instance == 0).any()) else 1, k + 1))  # compact 1..K
    thing = (p.semantic >= 1) & (p.semantic <= 10)
    assert torch.equal(thing, p.instance > 0)  # every thing pixel is in an instance, no stuff or void pixel is
    assert bool(((p.instance_class >= 1) & (p.instance_class <= 10)).all())
    if k:
        assert torch.equal(p.semantic[p.instance > 0], p.instance_class[p.instance[p.instance > 0] - 1])
    assert bool(((p.semantic == 0) | (p.semantic <= 16)).all())
    assert bool((p.instance[p.semantic == 0] == 0).all()) and bool((p.instance[p.semantic >= 11] == 0).all())
    assert bool((p.instance_score[:-1] >= p.instance_score[1:]).all())  # best score first


def test_output_invariants_and_eval_determinism(mini_samples, normalisation) -> None:
    model = lite_model(normalisation, seed=3).eval()
    images = torch.stack([prepare_image(image, normalisation, model.input_size) for image, _ in mini_samples[-2:]])
    with torch.no_grad():
        first = model(images)
        second = model(images)
    assert sum(p.num_instances for p in first) > 0  # a random network still claims instances (score 0.0)
    for a, b in zip(first, second, strict=True):
        check_prediction_invariants(a)
        for field in ("semantic", "instance", "instance_class", "instance_score"):
            assert torch.equal(getattr(a, field), getattr(b, field))


def test_every_parameter_gets_a_gradient_from_the_training_losses(mini_samples, normalisation) -> None:
    model = lite_model(normalisation).train()
    size = model.input_size
    batch = [network_sample(s, size) for s in mini_samples[2:4]]
    assert all(t.num_instances > 0 for _, t in batch)
    images = torch.stack([prepare_image(image, normalisation, size) for image, _ in batch])
    losses = model(images, [t for _, t in batch])
    assert set(losses) == {"loss_semantic", "loss_rpn_cls", "loss_rpn_box"} | {
        f"loss_s{s}_{kind}" for s in (1, 2, 3) for kind in ("cls", "box", "mask")}
    values = {k: float(v.detach()) for k, v in losses.items()}
    assert all(math.isfinite(v) and v > 0 for v in values.values()), values
    sum(losses.values()).backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not bool((p.grad != 0).any())]
    assert missing == []
    with pytest.raises(ValueError, match="training mode needs targets"):
        model(images)
    with pytest.raises(ValueError, match="2 targets for a batch of 1"):
        model(images[:1], [t for _, t in batch])
    with pytest.raises(ValueError, match=r"expected images \(B, 5, h, w\)"):
        model(images[:, :4])


B5_SCRIPT = """
import json, time
import torch


def peak_gb():  # VmHWM: getrusage's ru_maxrss would carry pytest's own peak over fork + exec
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmHWM:")) / 2**20

from lptpipe.model.config import load_model_config
from lptpipe.model.efficientlpt import build_efficientlpt
from lptpipe.model.normalisation import Normalisation
torch.manual_seed(0)
config = load_model_config("efficientlpt-b5")
model = build_efficientlpt(config, Normalisation((12.0, 20.0, 0.0, 0.0, -1.0), (12.0, 20.0, 10.0, 12.0, 2.0)))
image = torch.randn(1, 5, 256, 4096, generator=torch.Generator().manual_seed(6))
# BatchNorm statistics of this image: a random B5 with its initial running statistics blows its activations up
# to ~1e6 in eval mode, and the RPN then decodes no box of positive size.
norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
for m in norms:
    m.momentum = 1.0
with torch.no_grad():
    model.train().dense(image)
for m in norms:
    m.momentum = 0.1
model.eval()
start = time.perf_counter()
with torch.no_grad():
    dense = model.dense(image)
    proposals, _ = model.rpn(dense.pyramid, config.input_size)
    detections = model.roi_heads(dense.pyramid, proposals, dense.semantic_feature, config.input_size)
    prediction = model.panoptic_prediction(dense.semantic_logits[0], detections[0])
seconds = time.perf_counter() - start
shapes = {k: list(v.shape) for k, v in {**dense.pyramid, **dense.range_features}.items()}
shapes["logits"] = list(dense.semantic_logits.shape)
shapes["feature"] = list(dense.semantic_feature.shape)
shapes["semantic"] = list(prediction.semantic.shape)
print(json.dumps({
    "seconds": seconds,
    "peak_gb": peak_gb(),
    "parameters": sum(p.numel() for p in model.parameters()),
    "proposals": proposals[0].shape[0],
    "detections": detections[0]["boxes"].shape[0],
    "mask_logits": list(detections[0]["mask_logits"].shape),
    "instances": prediction.num_instances,
    "shapes": shapes,
}))
"""


@pytest.mark.slow
def test_b5_full_forward_at_256_by_4096() -> None:
    # A fresh interpreter, so the peak memory is this forward's (the B5 backbone count is checked in
    # test_model_efficientnet.py).
    run = subprocess.run([sys.executable, "-c", B5_SCRIPT], capture_output=True, text=True, check=True)
    report = json.loads(run.stdout.strip().splitlines()[-1])
    print(f"B5 full forward 1x5x256x4096: {report['seconds']:.1f} s, peak RSS {report['peak_gb']:.2f} GB, "
          f"{report['parameters'] / 1e6:.1f} M parameters")
    assert report["shapes"] == {
        "p4": [1, 256, 64, 1024], "p8": [1, 256, 32, 512], "p16": [1, 256, 16, 256], "p32": [1, 256, 8, 128],
        "r4": [1, 8, 64, 1024], "r8": [1, 8, 32, 512], "r16": [1, 16, 16, 256], "r32": [1, 128, 8, 128],
        "logits": [1, 16, 256, 4096], "feature": [1, 512, 64, 1024], "semantic": [256, 4096],
    }
    assert 0 < report["proposals"] <= 1000 and 0 < report["detections"] <= 100
    assert report["mask_logits"] == [report["detections"], 28, 28]
    assert 78e6 < report["parameters"] < 81e6
    assert report["peak_gb"] < 8.0


def mean_iou(predicted: torch.Tensor, target: torch.Tensor) -> tuple[float, dict[int, float]]:
    """Mean IoU over the classes present in the target, ignored pixels left out; and the per-class IoUs."""
    valid = target != IGNORE_LABEL
    ious = {}
    for c in torch.unique(target[valid]).tolist():
        p, t = (predicted == c) & valid, target == c
        ious[c] = float((p & t).sum()) / float((p | t).sum())
    return float(np.mean(list(ious.values()))), ious


def semantic_bound(target: torch.Tensor, steps: int = 300) -> tuple[float, dict[int, float]]:
    """The mIoU the semantic head's output form can reach at all: the best free stride-4 logit map, bilinearly
    upsampled as the head upsamples its logits, fitted to the target alone."""
    size = tuple(target.shape)
    free = torch.zeros(1, 16, -(-size[0] // 4), -(-size[1] // 4), requires_grad=True)
    optimiser = torch.optim.Adam([free], lr=0.5)
    for _ in range(steps):
        logits = torch.nn.functional.interpolate(free, size=size, mode="bilinear", align_corners=False)
        loss = torch.nn.functional.cross_entropy(logits, target[None], ignore_index=IGNORE_LABEL)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return mean_iou(logits.detach()[0].argmax(0), target)


def qualifying(target: TrainingTarget, labelled: torch.Tensor, challenge_class: int) -> list[int]:
    """Ground-truth instances of a class with MIN_INSTANCE_PIXELS labelled pixels that do not straddle the
    image seam (directly behind the car an object is cut in two and its tight box spans the whole width)."""
    width = target.masks.shape[-1]
    return [
        k for k in range(target.num_instances)
        if int(target.labels[k]) == challenge_class - 1
        and int((target.masks[k] & labelled).sum()) >= MIN_INSTANCE_PIXELS
        and float(target.boxes[k, 2] - target.boxes[k, 0]) <= width / 2
    ]


def best_instance_iou(prediction: PanopticPrediction, mask: torch.Tensor, labelled: torch.Tensor, cls: int) -> float:
    """Best IoU, over labelled pixels (void pixels count for neither, as in PQ), of a predicted instance of
    challenge class cls with the ground-truth mask."""
    mask = mask & labelled
    best = 0.0
    for j in torch.nonzero(prediction.instance_class == cls).flatten().tolist():
        predicted = (prediction.instance == j + 1) & labelled
        best = max(best, float((predicted & mask).sum()) / float((predicted | mask).sum()))
    return best


OVERFIT_STEPS = 200


@pytest.mark.slow
def test_lite_overfits_one_synthetic_triplet(mini_samples) -> None:
    # The full triplet (3 merged scans) of the keyframe with the most cars and pedestrians large enough to count.
    size = load_model_config(LITE).input_size
    candidates = []
    for t in range(2, len(mini_samples)):
        image, target = network_sample(mini_samples[t], size)
        labelled = target.semantic != IGNORE_LABEL
        cars, pedestrians = qualifying(target, labelled, CAR), qualifying(target, labelled, PEDESTRIAN)
        candidates.append((min(len(cars), 1) + min(len(pedestrians), 1), len(cars) + len(pedestrians), -t))
    t = -max(candidates)[2]
    image, target = network_sample(mini_samples[t], size)
    labelled = target.semantic != IGNORE_LABEL
    cars, pedestrians = qualifying(target, labelled, CAR), qualifying(target, labelled, PEDESTRIAN)
    assert cars and pedestrians

    normalisation = normalisation_from_images([image])
    model = lite_model(normalisation).train()
    images = prepare_image(image, normalisation, size)[None]
    optimiser = torch.optim.AdamW(model.parameters(), lr=4e-3, weight_decay=0.0)
    warmup = 20

    def factor(step: int) -> float:  # linear warm-up from 0.1, then cosine down to 0.05
        if step < warmup:
            return 0.1 + 0.9 * step / warmup
        return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * (step - warmup) / (OVERFIT_STEPS - warmup)))

    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, factor)
    first = None
    for _ in range(OVERFIT_STEPS):
        losses = model(images, [target])
        loss = sum(losses.values())
        first = float(loss.detach()) if first is None else first
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        schedule.step()
    with torch.no_grad():
        for _ in range(5):  # BatchNorm running statistics of the final weights (momentum 0.1 lags them)
            model.dense(images)
    model.eval()
    with torch.no_grad():
        dense = model.dense(images)
        proposals, _ = model.rpn(dense.pyramid, size)
        detections = model.roi_heads(dense.pyramid, proposals, dense.semantic_feature, size)[0]
        prediction = model(images)[0]
    check_prediction_invariants(prediction)

    # Semantics: the stride-4 logits, bilinearly upsampled, cannot draw what is finer than 4 px; on this triplet
    # the best any network could do is about 0.84 mIoU (pedestrians about 0.4: a walking pedestrian seen by
    # three scans is interleaved with the background row by row). Require 85 % of that.
    miou, ious = mean_iou(dense.semantic_logits[0].argmax(0), target.semantic)
    bound, bound_ious = semantic_bound(target.semantic)
    print(f"keyframe {t}: loss {first:.2f} -> {float(loss.detach()):.2f}; mIoU {miou:.3f} of a possible {bound:.3f}")
    assert float(loss.detach()) < 0.3 * first
    assert miou >= 0.85 * bound, (ious, bound_ious)

    # Cars: each one matched by a predicted car instance at mask IoU > 0.5 (the PQ matching rule).
    car_ious = [best_instance_iou(prediction, target.masks[k], labelled, CAR) for k in cars]
    print("cars", [round(v, 2) for v in car_ious])
    assert min(car_ious) > 0.5, car_ious
    # Pedestrians: each one detected (a pedestrian box at IoU > 0.5, score > 0.5); their masks are capped like
    # their semantics, so a majority must reach mask IoU > 0.25 in the panoptic output.
    from lptpipe.model.box_ops import box_iou

    is_pedestrian = (detections["labels"] == PEDESTRIAN - 1) & (detections["scores"] > 0.5)
    box_ious = box_iou(target.boxes[pedestrians], detections["boxes"][is_pedestrian])
    assert box_ious.shape[1] > 0 and bool((box_ious.max(dim=1).values > 0.5).all()), box_ious.max(dim=1).values
    pedestrian_ious = [best_instance_iou(prediction, target.masks[k], labelled, PEDESTRIAN) for k in pedestrians]
    print("pedestrians", [round(v, 2) for v in pedestrian_ious])
    assert sum(v > 0.25 for v in pedestrian_ious) > len(pedestrian_ious) / 2, pedestrian_ious

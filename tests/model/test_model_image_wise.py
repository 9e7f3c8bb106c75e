"""Image-wise training (EfficientLPT.set_per_triplet, training.per_triplet): the loss of a batch is the mean of its
images' losses, each computed as if the image were alone, so that a batch split over processes or micro-batches
trains as the whole. Batch norm is held in evaluation mode here: its batch statistics are the one thing that
couples images, and the distributed run shares them through a synchronised batch norm instead."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from lptpipe.model.config import load_model_config
from lptpipe.model.efficientlpt import build_efficientlpt
from lptpipe.model.normalisation import normalisation_from_images
from lptpipe.model.preprocess import prepare_image, resize_panoptic
from lptpipe.model.semantic_loss import semantic_ohem_loss
from lptpipe.model.targets import TrainingTarget, build_target


def _frozen_batchnorm_train_mode(model: torch.nn.Module) -> torch.nn.Module:
    model.train()
    for module in model.modules():
        if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
            module.eval()
    return model


@pytest.fixture(scope="module")
def image_wise_case(mini_samples):
    normalisation = normalisation_from_images([image for image, _ in mini_samples])
    config = dataclasses.replace(load_model_config("efficientlpt-lite"), input_height=32, input_width=256)
    torch.manual_seed(0)
    model = _frozen_batchnorm_train_mode(build_efficientlpt(config, normalisation))
    model.set_per_triplet(True)
    images, targets = [], []
    for seed, (image, panoptic) in zip((11, 12), mini_samples[1:3], strict=True):
        images.append(prepare_image(image, normalisation, config.input_size))
        target = build_target(*resize_panoptic(panoptic, config.input_size))
        targets.append(TrainingTarget(target.semantic, target.boxes, target.labels, target.masks, draw_seed=seed))
    assert all(t.num_instances > 0 for t in targets)
    return model, torch.stack(images), targets


def _losses_and_grads(model, images, targets) -> tuple[dict[str, float], list[torch.Tensor]]:
    model.zero_grad(set_to_none=False)
    losses = model(images, targets)
    sum(losses.values()).backward()
    grads = [p.grad.detach().clone() if p.grad is not None else torch.zeros_like(p) for p in model.parameters()]
    return {k: v.item() for k, v in losses.items()}, grads


def test_a_batch_loss_and_gradient_are_the_mean_of_its_images(image_wise_case) -> None:
    model, images, targets = image_wise_case
    batch_losses, batch_grads = _losses_and_grads(model, images, targets)
    alone = [_losses_and_grads(model, images[i : i + 1], [targets[i]]) for i in range(2)]
    for name, value in batch_losses.items():
        mean = (alone[0][0][name] + alone[1][0][name]) / 2
        assert value == pytest.approx(mean, rel=1e-5, abs=1e-7), name
    worst = max(float((g - (a + b) / 2).abs().max()) for g, a, b in zip(batch_grads, alone[0][1], alone[1][1],
                                                                         strict=True))
    assert worst < 1e-5
    assert any(float(g.abs().max()) > 1e-3 for g in batch_grads)  # the comparison is not between zeros


def test_an_images_draws_follow_its_seed_not_its_batch(image_wise_case) -> None:
    model, images, targets = image_wise_case
    first = _losses_and_grads(model, images[:1], [targets[0]])[0]
    again = _losses_and_grads(model, images[:1], [targets[0]])[0]
    reseeded = TrainingTarget(targets[0].semantic, targets[0].boxes, targets[0].labels, targets[0].masks,
                              draw_seed=99)
    other = _losses_and_grads(model, images[:1], [reseeded])[0]
    assert first == again
    assert first["loss_rpn_cls"] != other["loss_rpn_cls"]  # the anchors drawn come from the seed


def test_image_wise_training_needs_a_draw_seed_per_target(image_wise_case) -> None:
    model, images, targets = image_wise_case
    unseeded = TrainingTarget(targets[1].semantic, targets[1].boxes, targets[1].labels, targets[1].masks)
    with pytest.raises(ValueError, match=r"needs every target's draw_seed; targets \[1\]"):
        model(images, [targets[0], unseeded])


def test_the_image_wise_ohem_picks_each_images_hardest_pixels() -> None:
    # Image 0 is easy everywhere, image 1 hard in one pixel: over the batch the top 25 % all come from image 1.
    logits = torch.zeros(2, 2, 2, 2)
    logits[0, 0] = 5.0
    logits[1, 0] = 5.0
    logits[1, 0, 0, 0] = -5.0
    labels = torch.zeros(2, 2, 2, dtype=torch.int64)
    losses = torch.nn.functional.cross_entropy(logits, labels, reduction="none")
    assert semantic_ohem_loss(logits, labels, top_fraction=0.25).item() == pytest.approx(
        float(losses[1].flatten().sort(descending=True).values[:2].mean()))
    assert semantic_ohem_loss(logits, labels, top_fraction=0.25, per_image=True).item() == pytest.approx(
        (float(losses[0, 0, 0]) + float(losses[1, 0, 0])) / 2)

"""Proximity Convolution Module: neighbour choice, border padding, range recovery, output of known weights."""

from __future__ import annotations

import math

import pytest
import torch

from lptpipe.model.proximity_conv import ProximityConv, nearest_window_positions

# Metric range of a 5x5 image. Seen from the centre (10 m) the 8 nearest are 9.5 (diff 0.5), then 11..17.
HAND_RANGE = [
    [30.0, 31.0, 32.0, 33.0, 34.0],
    [35.0, 11.0, 12.0, 36.0, 37.0],
    [38.0, 13.0, 10.0, 14.0, 39.0],
    [40.0, 15.0, 16.0, 17.0, 41.0],
    [42.0, 43.0, 44.0, 45.0, 9.5],
]
# Window positions (row * 5 + col) of 10, 9.5, 11, 12, 13, 14, 15, 16, 17.
HAND_POSITIONS = [12, 24, 6, 7, 11, 13, 16, 17, 18]
HAND_VALUES = [10.0, 9.5, 11.0, 12.0, 13.0, 14.0, 15.0, 16.0, 17.0]


def single_channel_pcm(mean: float, std: float) -> ProximityConv:
    pcm = ProximityConv(1, 1, mean, std)
    with torch.no_grad():
        pcm.weight.copy_(torch.arange(1.0, 10.0).view(1, 9))
    return pcm


def test_centre_pixel_picks_the_nine_range_nearest_in_score_order() -> None:
    metric = torch.tensor(HAND_RANGE).view(1, 1, 5, 5)
    positions = nearest_window_positions(metric).view(1, 9, 5, 5)
    assert positions[0, :, 2, 2].tolist() == HAND_POSITIONS


def test_known_weights_give_the_hand_computed_output() -> None:
    # weights 1..9 by proximity rank: 10*1 + 9.5*2 + 11*3 + ... + 17*9 = 645 in metres.
    assert sum(w * v for w, v in zip(range(1, 10), HAND_VALUES, strict=True)) == 645.0
    mean, std = 12.0, 4.0
    pcm = single_channel_pcm(mean, std)
    normalised = (torch.tensor(HAND_RANGE) - mean) / std
    out = pcm(normalised.view(1, 1, 5, 5))
    # The map is applied to the normalised values: (645 - 12 * 45) / 4.
    assert out[0, 0, 2, 2].item() == pytest.approx(26.25, abs=1e-5)


def test_range_is_recovered_from_the_normalised_channel_with_the_stored_stats() -> None:
    mean, std = 12.12, 12.32
    metric = torch.tensor(HAND_RANGE).view(1, 1, 5, 5)
    pcm = ProximityConv(1, 4, mean, std)
    recovered = pcm.metric_range((metric - mean) / std)
    torch.testing.assert_close(recovered, metric, atol=1e-5, rtol=0)
    assert pcm.state_dict()["range_mean"].item() == pytest.approx(mean)
    assert pcm.state_dict()["range_std"].item() == pytest.approx(std)


def test_empty_pixel_reads_the_mean_range() -> None:
    # Normalised 0 (an empty pixel) is mean = 20 m: nearest to a 20.5 m centre, ahead of a 21 m pixel.
    mean, std = 20.0, 5.0
    metric = torch.full((1, 1, 5, 5), 80.0)
    metric[0, 0, 2, 2] = 20.5
    metric[0, 0, 2, 3] = 21.0
    image = (metric - mean) / std
    image[0, 0, 0, 0] = 0.0  # empty pixel, window position 0 of the centre
    positions = nearest_window_positions(ProximityConv(1, 1, mean, std).metric_range(image)).view(1, 9, 5, 5)
    assert positions[0, :3, 2, 2].tolist() == [12, 0, 13]


def test_ties_keep_window_order() -> None:
    metric = torch.full((1, 1, 5, 5), 7.0)
    positions = nearest_window_positions(metric).view(1, 9, 5, 5)
    assert positions[0, :, 2, 2].tolist() == [12, 0, 1, 2, 3, 4, 5, 6, 7]


def test_border_padding_reads_zero_metres_and_zero_values() -> None:
    # Constant 10 m image: at the corner (0, 0) the 16 padded positions score 10, so the 3x3 in-image block wins.
    metric = torch.full((1, 1, 5, 5), 10.0)
    positions = nearest_window_positions(metric).view(1, 9, 5, 5)
    assert positions[0, :, 0, 0].tolist() == [12, 13, 14, 17, 18, 19, 22, 23, 24]
    # A 1 m corner pixel among 100 m pixels: padding (0 m, score 1) beats the image (score 99); padded taps are 0.
    mean, std = 50.0, 10.0
    metric = torch.full((1, 1, 5, 5), 100.0)
    metric[0, 0, 0, 0] = 1.0
    positions = nearest_window_positions(metric).view(1, 9, 5, 5)
    assert positions[0, :, 0, 0].tolist() == [12, 0, 1, 2, 3, 4, 5, 6, 7]
    pcm = single_channel_pcm(mean, std)
    out = pcm((metric - mean) / std)
    assert out[0, 0, 0, 0].item() == pytest.approx((1.0 - mean) / std * 1.0, abs=1e-6)


def reference_pcm(image: torch.Tensor, weight: torch.Tensor, mean: float, std: float) -> torch.Tensor:
    """Pixel-by-pixel PCM with Python sorting, independent of the vectorised code."""
    _, channels, height, width = image.shape
    out = torch.zeros(1, weight.shape[0], height, width, dtype=torch.float64)
    metric = image[0, 0].double() * std + mean

    def value(c: int, r: int, q: int) -> float:
        return float(image[0, c, r, q]) if 0 <= r < height and 0 <= q < width else 0.0

    def range_at(r: int, q: int) -> float:
        return float(metric[r, q]) if 0 <= r < height and 0 <= q < width else 0.0

    for row in range(height):
        for col in range(width):
            scored = []
            for pos in range(25):
                r, q = row + pos // 5 - 2, col + pos % 5 - 2
                score = -1.0 if pos == 12 else abs(range_at(r, q) - float(metric[row, col]))
                scored.append((score, pos))
            chosen = [pos for _, pos in sorted(scored)[:9]]
            taps = [value(c, row + p // 5 - 2, col + p % 5 - 2) for c in range(channels) for p in chosen]
            out[0, :, row, col] = weight.double() @ torch.tensor(taps, dtype=torch.float64)
    return out


def test_matches_a_pixel_by_pixel_reference_on_a_random_image() -> None:
    generator = torch.Generator().manual_seed(3)
    mean, std = 12.0, 9.0
    image = torch.randn(1, 5, 6, 7, generator=generator)
    # Quantised ranges create ties, which must follow window order like the reference's sort.
    image[:, 0] = torch.round(image[:, 0] * 2) / 2
    pcm = ProximityConv(5, 6, mean, std)
    out = pcm(image)
    torch.testing.assert_close(out.double(), reference_pcm(image, pcm.weight.detach(), mean, std), atol=1e-5, rtol=0)


def test_shapes_batch_and_init_bound() -> None:
    torch.manual_seed(0)
    pcm = ProximityConv(5, 48, 12.12, 12.32)
    assert pcm.weight.shape == (48, 45)
    # kaiming-uniform(a=sqrt(5)) over the code's (5, 48, 3, 3) tensor: bound 1 / sqrt(48 * 9).
    bound = 1.0 / math.sqrt(48 * 9)
    assert pcm.weight.abs().max().item() <= bound
    assert pcm.weight.abs().max().item() > 0.9 * bound
    images = torch.randn(2, 5, 8, 16)
    out = pcm(images)
    assert out.shape == (2, 48, 8, 16)
    torch.testing.assert_close(out[1:], pcm(images[1:]))
    with pytest.raises(ValueError, match="expected"):
        pcm(torch.randn(1, 4, 8, 8))
    with pytest.raises(ValueError, match="range_std"):
        ProximityConv(5, 8, 0.0, 0.0)


def test_weight_gets_a_gradient() -> None:
    pcm = ProximityConv(5, 8, 10.0, 5.0)
    pcm(torch.randn(1, 5, 6, 6)).square().sum().backward()
    assert pcm.weight.grad is not None and pcm.weight.grad.abs().sum() > 0

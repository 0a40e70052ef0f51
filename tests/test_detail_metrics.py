"""Detail metrics (evaluate/detail.py) on toy normal maps with known answers."""

from __future__ import annotations

import math

import numpy as np
import torch

from gdna_cli.evaluate.detail import (
    SpectrumConfig,
    TwoSampleConfig,
    as_maps,
    foreground_patches,
    radial_log_power,
    spectrum_distance,
    two_sample_accuracy,
)

R = 32


def height_maps(n: int, seed: int, rough: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Normal maps (n, 3, R, R) of random smooth height fields (a few long waves), plus white-noise roughness of
    amplitude ``rough``, on a disc mask (n, R, R)."""
    g = torch.Generator().manual_seed(seed)
    y, x = torch.meshgrid(torch.arange(R, dtype=torch.float64), torch.arange(R, dtype=torch.float64), indexing="ij")
    maps = []
    for _ in range(n):
        h = torch.zeros(R, R, dtype=torch.float64)
        for _ in range(3):
            k = torch.rand(2, generator=g, dtype=torch.float64) * 2 * math.pi / 16
            h += 2.0 * torch.sin(k[0] * x + k[1] * y + 6.28 * torch.rand(1, generator=g, dtype=torch.float64))
        h += rough * torch.randn(R, R, generator=g, dtype=torch.float64)
        gy, gx = torch.gradient(h)
        n_ = torch.stack([-gx, -gy, torch.ones_like(h)])
        maps.append(n_ / n_.norm(dim=0, keepdim=True))
    masks = ((x - R / 2 + 0.5) ** 2 + (y - R / 2 + 0.5) ** 2 < (0.45 * R) ** 2).expand(n, R, R)
    maps = torch.stack(maps) * masks[:, None]
    return maps.float(), masks.clone()


def test_ring_power_of_white_noise_is_flat_and_of_a_wave_peaks_at_its_frequency():
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(400, 3, 16, 16, generator=g)
    curve = radial_log_power(noise)
    assert curve.shape == (8,) and float(curve[1:-1].std()) < 0.05  # (the Hann window tilts the first ring)
    x = torch.arange(16, dtype=torch.float64)
    wave = torch.sin(2 * math.pi * 5 * x / 16)[None, None, None, :].expand(1, 3, 16, 16)
    assert int(radial_log_power(wave).argmax()) + 1 == 5


def test_patches_are_only_taken_fully_inside_the_mask():
    maps = torch.randn(1, 3, 32, 32)
    mask = torch.zeros(1, 32, 32, dtype=torch.bool)
    mask[0, :16, :24] = True
    patches = foreground_patches(maps, mask, 16, 8)
    assert len(patches) == 2  # the patches at columns 0 and 8 of the first row
    assert torch.equal(patches[1], maps[0, :, :16, 8:24])


def test_background_does_not_count():
    a, ma = height_maps(8, 0)
    garbage = torch.where(ma[:, None], a, torch.randn_like(a) * 5)
    cfg = SpectrumConfig(patch=8, stride=4)
    assert spectrum_distance(a, ma, garbage, ma, cfg) == 0.0


def test_spectrum_distance_is_small_within_a_distribution_and_grows_with_roughness():
    cfg = SpectrumConfig(patch=8, stride=4)
    a, ma = height_maps(24, 0)
    b, mb = height_maps(24, 1)  # the same process, other draws
    same = spectrum_distance(a, ma, b, mb, cfg)
    rough = [spectrum_distance(a, ma, *height_maps(24, 2, rough=r), cfg) for r in (0.05, 0.2, 0.8)]
    assert same < 0.15
    assert rough[0] < rough[1] < rough[2] and rough[2] > 10 * same


def test_two_sample_accuracy_is_chance_for_one_distribution_and_high_for_two():
    cfg = TwoSampleConfig(epochs=25)
    a, _ = height_maps(64, 0)
    b, _ = height_maps(64, 1)
    c, _ = height_maps(64, 2, rough=0.5)
    same = two_sample_accuracy(a, b, cfg)
    apart = two_sample_accuracy(a, c, cfg)
    assert 0.3 <= same <= 0.7
    assert apart >= 0.9


def test_images_decode_to_unit_normals_and_masks():
    img = np.zeros((1, 4, 4, 3), np.uint8)
    img[0, 1:3, 1:3] = (128, 128, 255)
    maps, masks = as_maps(img)
    assert int(masks.sum()) == 4 and maps.shape == (1, 3, 4, 4)
    assert torch.allclose(maps[0, :, 1, 1], torch.tensor([0.0, 0.0, 1.0]), atol=0.01)
    assert float(maps[0, :, 0, 0].abs().sum()) == 0.0

"""Detail metrics on sets of normal maps, with no pretrained weights (FID's Inception weights cannot be had here).

Maps are camera-space normals (N, 3, R, R) with foreground masks (N, R, R) (background pixels ignored).

- **Spectrum distance** (:func:`spectrum_distance`): every fully-foreground square patch of ``patch`` pixels
  (on a grid of stride ``stride``) is windowed (Hann) per channel after removing its mean; the power of its
  2D FFT is averaged in rings of integer radius 1 .. patch/2 (DC left out) and summed over channels; a set's
  curve is the mean over its patches of log10 power. The distance is the RMS difference of two sets' curves
  over the rings. Patches keep silhouettes out of it: only the texture of the surface counts. 0 for one set
  against itself; larger when one set is smoother or rougher than the other at some scale.
- **Two-sample test** (:func:`two_sample_accuracy`): a small CNN, trained from scratch to tell set A
  (label 1) from set B (label 0) on a random half of each, is scored on the other halves. About 50 %:
  the sets are indistinguishable to it; 100 %: apart. The halves are balanced (the smaller set's size).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclasses.dataclass(frozen=True)
class SpectrumConfig:
    patch: int = 16  # ours: 16 px = ~25 cm at 128 px per ~2 m frame; fits in a torso, thigh or back
    stride: int = 8  # ours: patches overlap by half
    eps: float = 1e-12  # log10 floor of the power


@dataclasses.dataclass(frozen=True)
class TwoSampleConfig:
    channels: tuple[int, ...] = (16, 32, 64)  # ours: three stride-2 3x3 convs, then global average pooling
    epochs: int = 30  # ours: passes over the training halves
    batch: int = 16
    lr: float = 1e-3  # Adam
    seed: int = 0


# --------------------------------------------------------------------------------------
# Radially averaged power spectra
# --------------------------------------------------------------------------------------


def foreground_patches(maps: torch.Tensor, masks: torch.Tensor, patch: int, stride: int) -> torch.Tensor:
    """All patches (P, 3, patch, patch) of the maps that lie entirely in the foreground. maps: (N, 3, R, R); masks: (N, R, R)."""
    tiles = maps.unfold(2, patch, stride).unfold(3, patch, stride)  # (N, 3, a, b, p, p)
    full = masks.float().unfold(1, patch, stride).unfold(2, patch, stride).amin((-1, -2)) > 0  # (N, a, b)
    tiles = tiles.permute(0, 2, 3, 1, 4, 5)  # (N, a, b, 3, p, p)
    return tiles[full]


def radial_log_power(patches: torch.Tensor, eps: float = SpectrumConfig.eps) -> torch.Tensor:
    """Mean over patches of log10 ring-averaged power, summed over channels. (P, C, p, p) -> (p // 2,) rings 1 .. p/2."""
    p = patches.shape[-1]
    x = patches.double() - patches.double().mean((-1, -2), keepdim=True)
    window = torch.hann_window(p, periodic=False, dtype=torch.float64)
    x = x * (window[:, None] * window[None, :])
    power = torch.fft.fft2(x).abs().square().sum(1) / (p * p)  # (P, p, p), channels summed
    f = torch.fft.fftfreq(p, d=1.0 / p, dtype=torch.float64)
    radius = torch.sqrt(f[:, None] ** 2 + f[None, :] ** 2).round().long()
    rings = []
    for r in range(1, p // 2 + 1):
        ring = radius == r
        rings.append(power[:, ring].mean(-1))
    return torch.log10(torch.stack(rings, -1) + eps).mean(0)


def spectrum_curve(maps: torch.Tensor, masks: torch.Tensor, config: SpectrumConfig = SpectrumConfig()) -> torch.Tensor:
    """A set's curve (patch // 2,); NaN when no patch of the set is fully in the foreground."""
    patches = foreground_patches(maps, masks, config.patch, config.stride)
    if len(patches) == 0:
        return torch.full((config.patch // 2,), math.nan, dtype=torch.float64)
    return radial_log_power(patches, config.eps)


def spectrum_distance(a_maps, a_masks, b_maps, b_masks, config: SpectrumConfig = SpectrumConfig()) -> float:
    """RMS difference of the two sets' curves (log10 power units)."""
    return curve_distance(spectrum_curve(a_maps, a_masks, config), spectrum_curve(b_maps, b_masks, config))


def curve_distance(a: torch.Tensor, b: torch.Tensor) -> float:
    """RMS difference of two spectrum curves (rings,) (log10 power units)."""
    return float(torch.sqrt(((a - b) ** 2).mean()))


# --------------------------------------------------------------------------------------
# Classifier two-sample test
# --------------------------------------------------------------------------------------


class SmallCNN(nn.Module):
    """(N, 3, R, R) -> (N,) logits: stride-2 3x3 convs with LeakyReLU, global average pooling, a linear layer."""

    def __init__(self, channels: tuple[int, ...], in_channels: int = 3):
        super().__init__()
        dims = (in_channels, *channels)
        self.convs = nn.ModuleList(nn.Conv2d(a, b, 3, stride=2, padding=1) for a, b in zip(dims[:-1], dims[1:]))
        self.out = nn.Linear(dims[-1], 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv in self.convs:
            x = F.leaky_relu(conv(x), 0.2)
        return self.out(x.mean((-1, -2)))[:, 0]


def two_sample_accuracy(a: torch.Tensor, b: torch.Tensor, config: TwoSampleConfig = TwoSampleConfig()) -> float:
    """Held-out accuracy of a CNN trained to tell set a (N, 3, R, R) from set b (M, 3, R, R), in [0, 1].

    Both sets are cut to the smaller size n, shuffled (seeded) and split in halves: n // 2 of each train
    (the rest test). Masked maps are given with their background already zero.
    """
    g = torch.Generator().manual_seed(config.seed)
    n = min(len(a), len(b))
    if n < 4:
        raise ValueError(f"the two-sample test needs at least 4 maps per set, got {n}")
    a = a[torch.randperm(len(a), generator=g)[:n]].float()
    b = b[torch.randperm(len(b), generator=g)[:n]].float()
    half = n // 2
    train_x = torch.cat([a[:half], b[:half]])
    train_y = torch.cat([torch.ones(half), torch.zeros(half)])
    test_x = torch.cat([a[half:], b[half:]])
    test_y = torch.cat([torch.ones(n - half), torch.zeros(n - half)])
    torch.manual_seed(config.seed)
    net = SmallCNN(tuple(config.channels), a.shape[1])
    opt = torch.optim.Adam(net.parameters(), lr=config.lr)
    for _ in range(config.epochs):
        order = torch.randperm(len(train_x), generator=g)
        for s in range(0, len(order), config.batch):
            rows = order[s:s + config.batch]
            loss = F.binary_cross_entropy_with_logits(net(train_x[rows]), train_y[rows])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    with torch.no_grad():
        predicted = (net(test_x) > 0).float()
    return float((predicted == test_y).float().mean())


def as_maps(images: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Normal-map images (N, R, R, 3) uint8 (gdna render's encoding, black background) -> maps (N, 3, R, R), masks (N, R, R)."""
    from gdna_cli.render import decode_normals

    n = torch.from_numpy(decode_normals(np.asarray(images)))
    mask = torch.from_numpy(np.asarray(images).any(-1))
    n = torch.where(mask[..., None], F.normalize(n, dim=-1), torch.zeros_like(n))
    return n.permute(0, 3, 1, 2).contiguous(), mask

"""A residual discriminator on normal maps (StyleGAN2's "resnet" discriminator, as gDNA takes it from GSN).

(B, 3, S, S) camera-space normal maps (background 0) ->
  1x1 conv to channels[0] -> blocks [3x3 conv, 3x3 conv, 2x2 average pool, plus a pooled 1x1 skip, / sqrt 2]
  halving S down to 4 x 4 -> minibatch standard deviation -> 3x3 conv -> linear -> linear -> (B,) logits.

Weights use StyleGAN's equalised learning rate: stored as N(0, 1) and scaled by 1/sqrt(fan_in) at run time,
so that Adam's step is the same relative size in every layer (the reference's lr 2e-3 assumes it).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

LEAKY_SLOPE = 0.2  # StyleGAN's LeakyReLU slope
# StyleGAN2 multiplies every LeakyReLU output by sqrt(2) to keep unit variance.
ACTIVATION_GAIN = math.sqrt(2.0)


def _act(x: torch.Tensor) -> torch.Tensor:
    return F.leaky_relu(x, LEAKY_SLOPE) * ACTIVATION_GAIN


class EqualConv2d(nn.Module):
    """A conv with equalised learning rate. (B, C_in, H, W) -> (B, C_out, H, W) (same padding)."""

    def __init__(self, c_in: int, c_out: int, kernel: int, bias: bool = True):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(c_out, c_in, kernel, kernel))
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None
        self.scale = 1.0 / math.sqrt(c_in * kernel * kernel)
        self.padding = kernel // 2

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x, self.weight * self.scale, self.bias, padding=self.padding)


class EqualLinear(nn.Module):
    """A linear layer with equalised learning rate. (B, in) -> (B, out)."""

    def __init__(self, d_in: int, d_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(d_out, d_in))
        self.bias = nn.Parameter(torch.zeros(d_out))
        self.scale = 1.0 / math.sqrt(d_in)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight * self.scale, self.bias)


class ResidualDown(nn.Module):
    """(B, C_in, S, S) -> (B, C_out, S/2, S/2): two 3x3 convs and a pool, plus a pooled 1x1 skip, over sqrt 2."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv0 = EqualConv2d(c_in, c_in, 3)
        self.conv1 = EqualConv2d(c_in, c_out, 3)
        self.skip = EqualConv2d(c_in, c_out, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        main = F.avg_pool2d(_act(self.conv1(_act(self.conv0(x)))), 2)
        return (main + self.skip(F.avg_pool2d(x, 2))) / math.sqrt(2.0)


def minibatch_stddev(x: torch.Tensor, group: int, channels: int = 1) -> torch.Tensor:
    """Append the standard deviation over groups of samples (StyleGAN). (B, C, H, W) -> (B, C + channels, H, W).

    The group is the largest divisor of B not above ``group``; C must split into ``channels`` parts.
    """
    b, c, h, w = x.shape
    g = max(d for d in range(1, min(group, b) + 1) if b % d == 0)
    y = x.reshape(g, -1, channels, c // channels, h, w)  # sample i is in group slot i // (B / g), as StyleGAN2
    y = (y.var(dim=0, unbiased=False) + 1e-8).sqrt()  # (B/g, channels, C/channels, H, W)
    y = y.mean(dim=(2, 3, 4))  # (B/g, channels)
    y = y.reshape(-1, channels, 1, 1).repeat(g, 1, h, w)  # (B, channels, H, W)
    return torch.cat([x, y], dim=1)


class NormalMapDiscriminator(nn.Module):
    """forward(maps (B, 3, S, S)) -> logits (B,), with S = 4 * 2^(len(channels) - 1)."""

    def __init__(self, channels: tuple[int, ...], mbstd_group: int = 4, mbstd_channels: int = 1, in_channels: int = 3):
        super().__init__()
        self.mbstd_group, self.mbstd_channels = mbstd_group, mbstd_channels
        self.from_maps = EqualConv2d(in_channels, channels[0], 1)
        self.blocks = nn.ModuleList(ResidualDown(a, b) for a, b in zip(channels[:-1], channels[1:]))
        last = channels[-1]
        self.head_conv = EqualConv2d(last + mbstd_channels, last, 3)
        self.head_fc = EqualLinear(last * 4 * 4, last)
        self.out = EqualLinear(last, 1)

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        x = _act(self.from_maps(maps))
        for block in self.blocks:
            x = block(x)
        x = minibatch_stddev(x, self.mbstd_group, self.mbstd_channels)
        x = _act(self.head_conv(x))
        x = _act(self.head_fc(x.flatten(1)))
        return self.out(x)[:, 0]


def make_discriminator(detail) -> NormalMapDiscriminator:
    """The discriminator of a :class:`gdna_cli.config.DetailConfig`."""
    return NormalMapDiscriminator(tuple(detail.disc_channels), detail.mbstd_group, detail.mbstd_channels)

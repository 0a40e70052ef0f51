"""The 3D style-based feature generator (gDNA): a learned constant volume modulated by AdaIN.

const (C0, D0, H0, W0) -> [trilinear x2, Conv3d 3x3x3, AdaIN(z), LeakyReLU] x n -> (C_out, D, H, W).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from gdna_cli.model.nets.conv import conv3x3

LEAKY_SLOPE = 0.2  # StyleGAN's LeakyReLU slope
CHANNELS_LAST = torch.channels_last_3d


class AdaIN(nn.Module):
    """Instance norm whose scale and bias come from a linear map of the style code."""

    def __init__(self, channels: int, z_dim: int):
        super().__init__()
        self.norm = nn.InstanceNorm3d(channels, affine=False)
        self.style = nn.Linear(z_dim, 2 * channels)
        # The weight keeps nn.Linear's random init (StyleGAN's affine style layer): with the codes
        # starting at zero, a zero weight would be a saddle point where neither the codes nor the
        # weight get a gradient. The bias starts the modulation at the identity.
        with torch.no_grad():
            self.style.bias[:channels] = 1.0
            self.style.bias[channels:] = 0.0

    def forward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        scale, bias = self.style(z).chunk(2, dim=-1)
        return self.norm(x) * scale[:, :, None, None, None] + bias[:, :, None, None, None]


class StyleGenerator3D(nn.Module):
    """forward(z (B, Z)) -> feature volume (B, channels[-1], D0*2^n, H0*2^n, W0*2^n)."""

    def __init__(self, z_dim: int, channels: tuple[int, ...], base_shape: tuple[int, int, int]):
        super().__init__()
        self.const = nn.Parameter(torch.randn(1, channels[0], *base_shape))
        self.norm0 = AdaIN(channels[0], z_dim)
        self.convs = nn.ModuleList(nn.Conv3d(c_in, c_out, 3, padding=1) for c_in, c_out in zip(channels[:-1], channels[1:]))
        self.norms = nn.ModuleList(AdaIN(c, z_dim) for c in channels[1:])

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        # Channels-last volumes throughout (the output is returned in the default layout): on the
        # CPU the trilinear upsampling and its backward are several times faster in that layout,
        # and so is the convolutions' weight gradient (nets/conv.py); the same values up to rounding.
        x = self.const.expand(z.shape[0], -1, -1, -1, -1).contiguous(memory_format=CHANNELS_LAST)
        x = F.leaky_relu(self.norm0(x, z), LEAKY_SLOPE)
        for conv, norm in zip(self.convs, self.norms):
            x = F.interpolate(x.contiguous(memory_format=CHANNELS_LAST), scale_factor=2, mode="trilinear",
                              align_corners=False)
            x = conv3x3(x.contiguous(memory_format=CHANNELS_LAST), conv.weight, conv.bias)
            x = F.leaky_relu(norm(x, z), LEAKY_SLOPE)
        return x.contiguous()

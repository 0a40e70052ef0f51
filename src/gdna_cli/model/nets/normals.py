"""The detail stage's normal network (gDNA): canonical unit normals from the encoded canonical point,
the occupancy network's feature ``f`` at that point and the detail code ``z_detail``.

The detail never moves the geometry: it is a normal field on the coarse surface. Posed normals
come from the canonical ones through the inverse-transpose of the blended bone transform
(:func:`gdna_cli.model.deformer.normals_from_jacobian` with the blended rotation).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from gdna_cli.config import DetailConfig, ModelConfig
from gdna_cli.model.nets.mlp import ImplicitMLP, encoded_size, positional_encoding

NORMAL_MODES = ("direct", "residual")


class NormalNet(nn.Module):
    """forward(x (..., 3), features (..., F), z_detail (..., Z), base (..., 3) or None) -> unit normals (..., 3).

    ``x`` is the size-neutral canonical point the occupancy network saw (``CanonicalQuery.neutral``),
    ``features`` its last hidden layer there (``CanonicalQuery.features``). In ``mode`` "direct" (the
    reference) the MLP's output, normalised, is the normal; in "residual" it is an offset added to
    ``base`` (the coarse normal, required), the last layer starting at zero so that an untrained network
    returns the coarse normals.
    """

    def __init__(self, feature_dim: int, z_dim: int, width: int, depth: int, skip: int | None, frequencies: int,
                 activation: str = "softplus", softplus_beta: float = 100.0, weight_norm: bool = True,
                 mode: str = "direct"):
        super().__init__()
        if mode not in NORMAL_MODES:
            raise ValueError(f"unknown normal mode {mode!r}")
        self.frequencies = frequencies
        self.mode = mode
        self.mlp = ImplicitMLP(encoded_size(frequencies) + feature_dim + z_dim, 3, width, depth, skip,
                               activation=activation, softplus_beta=softplus_beta, weight_norm=weight_norm)
        if mode == "residual":
            with torch.no_grad():
                out = self.mlp.out
                if weight_norm:  # weight = g * v / |v|: a zero magnitude g starts the layer at zero
                    out.parametrizations.weight.original0.zero_()
                    out.bias.zero_()
                else:
                    out.weight.zero_()
                    out.bias.zero_()

    def forward(self, x: torch.Tensor, features: torch.Tensor, z_detail: torch.Tensor,
                base: torch.Tensor | None = None) -> torch.Tensor:
        inputs = torch.cat([positional_encoding(x, self.frequencies), features.to(x.dtype), z_detail.to(x.dtype)], -1)
        out, _ = self.mlp(inputs)
        if self.mode == "residual":
            if base is None:
                raise ValueError("a residual normal network needs the coarse normals")
            out = base + out
        return F.normalize(out, dim=-1)


def make_normal_net(model: ModelConfig, detail: DetailConfig) -> NormalNet:
    """The normal network of a model's configuration: f is the occupancy network's last hidden layer."""
    return NormalNet(model.occupancy_width, model.z_detail_dim, detail.normal_width, detail.normal_depth,
                     detail.normal_skip, detail.normal_encoding_frequencies, activation=detail.normal_activation,
                     softplus_beta=model.softplus_beta, weight_norm=detail.normal_weight_norm, mode=detail.normal_mode)


def posed_normals(canonical: torch.Tensor, inverse_transpose: torch.Tensor) -> torch.Tensor:
    """Posed unit normals n' = M n / |M n| with M = (sum_i w_i R_i)^-T. canonical: (..., 3); M: (..., 3, 3) -> (..., 3)."""
    return F.normalize((inverse_transpose @ canonical[..., None])[..., 0], dim=-1)

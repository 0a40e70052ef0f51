"""Implicit MLPs over 3D points with positional encoding (SNARF/gDNA style).

All modules take points as (..., 3) and conditioning as (..., C) broadcast to the points.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F


def positional_encoding(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """[x, sin(2^k pi x), cos(2^k pi x)] for k < frequencies. (..., 3) -> (..., 3 + 6 * frequencies)."""
    if frequencies == 0:
        return x
    scales = (2.0 ** torch.arange(frequencies, device=x.device, dtype=x.dtype)) * math.pi
    xs = x[..., None, :] * scales[:, None]  # (..., F, 3)
    return torch.cat([x, torch.sin(xs).flatten(-2), torch.cos(xs).flatten(-2)], dim=-1)


def encoded_size(frequencies: int) -> int:
    return 3 + 6 * frequencies


# Elements per pass of Softplus's graph-free form: 1 MB of float32 stays in cache between its five passes (on
# 221k x 64 elements, one pass over the whole tensor took 127 ms against F.softplus's 86; in pieces of this size 86).
SOFTPLUS_PIECE = 262144


class Softplus(nn.Softplus):
    """``nn.Softplus`` (threshold 20), evaluated without a graph as relu(x) - log(sigmoid(beta |x|)) / beta.

    The same function: log(1 + e^(beta x)) / beta = relu(x) + log(1 + e^(-beta |x|)) / beta, and
    log(1 + e^-a) = -log(sigmoid(a)). Above the threshold sigmoid rounds to 1, so the result is x, as torch's.
    Its values stay normal, where F.softplus's exp(beta x) of a large negative x is a denormal: without
    ``torch.set_flush_denormal`` (as in ``gdna sample``) F.softplus took 2.9 ms for 8192 x 64 float32 on one
    Zen 3 core against 1.6 ms for this, with flushing 1.7 against 1.5 (issue 21). Softplus is most of the
    skinning field's time, which the root search and every vertex's weights evaluate. Within 7.7e-9 of float64
    (F.softplus: 1.6e-8). Where a graph is recorded, and for other dtypes, it is F.softplus.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if (x.requires_grad and torch.is_grad_enabled()) or x.dtype not in (torch.float32, torch.float64):
            return super().forward(x)
        flat = x.reshape(-1)
        out = torch.empty_like(flat)
        for start in range(0, flat.numel(), SOFTPLUS_PIECE):
            piece, into = flat[start : start + SOFTPLUS_PIECE], out[start : start + SOFTPLUS_PIECE]
            torch.abs(piece, out=into).mul_(self.beta).sigmoid_().log_().mul_(-1.0 / self.beta).add_(piece.relu())
        return out.view(x.shape)


def make_activation(name: str, softplus_beta: float) -> nn.Module:
    if name == "softplus":
        return Softplus(beta=softplus_beta)
    if name == "relu":
        return nn.ReLU(inplace=True)  # on a fresh linear output: 4 ms of 29 per 4096 occupancy queries (issue 21)
    raise ValueError(f"unknown activation {name!r}")


class ImplicitMLP(nn.Module):
    """An MLP with one skip connection re-injecting the input, optional weight norm.

    forward(inputs (..., in_dim)) -> (output (..., out_dim), last hidden feature (..., width)).
    ``geometric_init`` (Atzmon & Lipman 2020) starts the first output near a sphere of radius
    ``init_radius``'s level set (used for occupancy logits: negative inside is flipped by the
    caller); otherwise default init.
    """

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        width: int,
        depth: int,
        skip_layer: int | None,
        activation: str = "softplus",
        softplus_beta: float = 100.0,
        weight_norm: bool = True,
        geometric_init: bool = False,
        init_radius: float = 0.5,
        xyz_dims: int = 3,
    ):
        super().__init__()
        self.skip_layer = skip_layer
        self.layers = nn.ModuleList()
        dims = [in_dim] + [width] * depth
        for i in range(depth):
            d_in = dims[i] + (in_dim if skip_layer is not None and i == skip_layer and i > 0 else 0)
            lin = nn.Linear(d_in, dims[i + 1])
            if geometric_init:
                nn.init.normal_(lin.weight, 0.0, math.sqrt(2) / math.sqrt(dims[i + 1]))
                nn.init.zeros_(lin.bias)
                if i == 0 and in_dim > xyz_dims:  # only the raw xyz drive the initial sphere
                    nn.init.zeros_(lin.weight[:, xyz_dims:])
            self.layers.append(nn.utils.parametrizations.weight_norm(lin) if weight_norm else lin)
        self.out = nn.Linear(width, out_dim)
        if geometric_init:
            nn.init.normal_(self.out.weight, mean=math.sqrt(math.pi) / math.sqrt(width), std=1e-4)
            nn.init.constant_(self.out.bias, -init_radius)
        if weight_norm:
            self.out = nn.utils.parametrizations.weight_norm(self.out)
        self.act = make_activation(activation, softplus_beta)

    def forward(self, inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = inputs
        for i, layer in enumerate(self.layers):
            if self.skip_layer is not None and i == self.skip_layer and i > 0:
                h = torch.cat([h, inputs], dim=-1) / math.sqrt(2)
            h = self.act(layer(h))
        return self.out(h), h

    # -- inputs split into points and a per-subject condition -----------------------------
    # The first layer of [points, condition] is W_p points + W_c condition + b. The condition
    # part is the same for every point of a subject, so it is computed once per subject
    # (:meth:`condition`) and added per row (:meth:`forward_conditioned`): the same function
    # without an (M, condition) copy of the codes per row and their share of the first matmul.

    def condition(self, cond: torch.Tensor) -> torch.Tensor:
        """cond: (..., C), the last C inputs -> (..., width): W_c cond + b of the first layer."""
        first = self._split_first_layer()
        return F.linear(cond, first.weight[:, first.weight.shape[1] - cond.shape[-1] :], first.bias)

    def forward_conditioned(self, points: torch.Tensor, cond: torch.Tensor, index: torch.Tensor | None = None
                            ) -> tuple[torch.Tensor, torch.Tensor]:
        """forward(cat([points, c], -1)) where cond = :meth:`condition` (c).

        points: (..., P) the first P inputs. cond: with ``index`` (M,), (S, width) one row per
        subject and points (M, P); without, (..., width) broadcastable to the points.
        Returns (output (..., out_dim), last hidden feature (..., width)).
        """
        first = self._split_first_layer()
        lead = points.shape[:-1]
        rows = points.reshape(-1, points.shape[-1])
        if index is not None:
            bias = cond.index_select(0, index)
        elif cond.dim() == 2 and cond.shape[0] == 1:
            bias = cond  # broadcast by addmm
        else:
            bias = cond.expand(*lead, cond.shape[-1]).reshape(-1, cond.shape[-1])
        h = self.act(torch.addmm(bias, rows, first.weight[:, : points.shape[-1]].T))
        for layer in self.layers[1:]:
            h = self.act(layer(h))
        out = self.out(h)  # explicit widths: -1 is ambiguous for zero rows
        return out.reshape(*lead, out.shape[-1]), h.reshape(*lead, h.shape[-1])

    def _split_first_layer(self) -> nn.Linear:
        if self.skip_layer is not None and self.skip_layer > 0:
            raise ValueError("a conditioned forward needs an MLP without a skip connection")
        return self.layers[0]


class SkinningField(nn.Module):
    """Skinning weights w(x, z_shape) = softmax(temperature * logits) over the bones.

    forward(x (M, 3), z (M, Z)) -> (M, J). ``frequencies`` > 0 feeds a positional encoding of x
    instead of raw xyz (SNARF feeds raw xyz, which is too smooth for a small CPU-sized net).
    """

    def __init__(self, num_bones: int, z_dim: int, width: int, depth: int, temperature: float,
                 activation: str = "softplus", softplus_beta: float = 100.0, frequencies: int = 0):
        super().__init__()
        self.temperature = temperature
        self.frequencies = frequencies
        self.mlp = ImplicitMLP(encoded_size(frequencies) + z_dim, num_bones, width, depth, skip_layer=None,
                               activation=activation, softplus_beta=softplus_beta, weight_norm=False)

    def forward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.forward_conditioned(x, self.condition(z))

    def condition(self, z: torch.Tensor) -> torch.Tensor:
        """z: (S, Z) codes -> (S, width), their part of the first layer (see ImplicitMLP.condition)."""
        return self.mlp.condition(z)

    def forward_conditioned(self, x: torch.Tensor, cond: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """forward(x, z[index]) from cond = condition(z): x (M, 3), cond (S, width), index (M,); or x (..., 3), cond
        (..., width) without index -> (..., J)."""
        logits, _ = self.mlp.forward_conditioned(positional_encoding(x, self.frequencies), cond, index)
        return F.softmax(self.temperature * logits, dim=-1)


class SizeWarp(nn.Module):
    """Body-size warp x -> x + disp(x, betas): from the beta-shaped canonical space to a size-neutral one.

    forward(x (M, 3), betas (M, 6)) -> (M, 3). The betas enter scaled by ``beta_scale``
    (reference: betas / 10). Initialised to the identity (zero last layer).
    """

    def __init__(self, num_betas: int, width: int, depth: int, beta_scale: float,
                 activation: str = "softplus", softplus_beta: float = 100.0):
        super().__init__()
        self.beta_scale = beta_scale
        self.mlp = ImplicitMLP(3 + num_betas, 3, width, depth, skip_layer=None, activation=activation,
                               softplus_beta=softplus_beta, weight_norm=False)
        nn.init.zeros_(self.mlp.out.weight)
        nn.init.zeros_(self.mlp.out.bias)

    def forward(self, x: torch.Tensor, betas: torch.Tensor) -> torch.Tensor:
        return self.forward_conditioned(x, self.condition(betas))

    def condition(self, betas: torch.Tensor) -> torch.Tensor:
        """betas: (S, 6) -> (S, width), their part of the first layer (see ImplicitMLP.condition)."""
        return self.mlp.condition(betas * self.beta_scale)

    def forward_conditioned(self, x: torch.Tensor, cond: torch.Tensor, index: torch.Tensor | None = None) -> torch.Tensor:
        """forward(x, betas[index]) from cond = condition(betas): x (M, 3), cond (S, width), index (M,); or x (..., 3),
        cond (..., width) without index -> (..., 3)."""
        disp, _ = self.mlp.forward_conditioned(x, cond, index)
        return x + disp

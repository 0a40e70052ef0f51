"""The canonical fields of gDNA wired together, and posed queries built on the deformer.

Spaces: *posed* (the scan), *canonical* (the subject's own body shape in the legs-spread
canonical pose) and *size-neutral* (canonical warped by the body-size warp, where the
occupancy, feature and skinning fields live). For a subject with betas and bone transforms
``T`` (canonical -> posed, (B, J, 4, 4)) the forward map of a canonical point is
d(x) = sum_i w_i(warp(x, betas), z_shape) T_i x.
"""

from __future__ import annotations

import dataclasses

import torch
import torch.nn as nn

from gdna_cli.config import ModelConfig
from gdna_cli.model import deformer
from gdna_cli.model.grids import sample_rows, sample_volume, smoothstep_in_cells, voxel_rows
from gdna_cli.model.nets.generator import StyleGenerator3D
from gdna_cli.model.nets.mlp import ImplicitMLP, SizeWarp, SkinningField, encoded_size, positional_encoding


@dataclasses.dataclass
class PosedQuery:
    """Posed occupancy at query points: logits (B, N) and the canonical roots behind them."""

    logits: torch.Tensor
    roots: deformer.Roots
    candidate_logits: torch.Tensor  # (B, N, K), invalid and repeated candidates at ``invalid_logit``


@dataclasses.dataclass
class CanonicalQuery:
    """The occupancy network at canonical points: logits (B, N), last hidden features (B, N, width) and the
    size-neutral points (B, N, 3) it saw."""

    logits: torch.Tensor
    features: torch.Tensor
    neutral: torch.Tensor


class GDNAModel(nn.Module):
    """Generator, occupancy, skinning and warp fields plus the auto-decoder latent tables."""

    def __init__(self, config: ModelConfig, num_bones: int, num_betas: int, num_latents: int, bone_names: tuple[str, ...]):
        super().__init__()
        self.config = config
        c = config
        self.generator = StyleGenerator3D(c.z_shape_dim, c.generator_channels, c.generator_base)
        feat = c.generator_channels[-1] + c.shared_grid_channels
        self.shared_grid = (nn.Parameter(torch.zeros(1, c.shared_grid_channels, *c.shared_grid_shape))
                            if c.shared_grid_channels else None)
        self.occupancy = ImplicitMLP(
            encoded_size(c.encoding_frequencies) + feat, 1, c.occupancy_width, c.occupancy_depth, c.occupancy_skip,
            activation=c.occupancy_activation, softplus_beta=c.softplus_beta, weight_norm=c.weight_norm,
        )
        self.skinning = SkinningField(num_bones, c.z_shape_dim, c.skinning_width, c.skinning_depth, c.skinning_temperature,
                                      activation=c.skinning_activation, softplus_beta=c.softplus_beta,
                                      frequencies=c.skinning_encoding_frequencies)
        self.warp = SizeWarp(num_betas, c.warp_width, c.warp_depth, c.warp_beta_scale,
                             activation=c.skinning_activation, softplus_beta=c.softplus_beta)
        self.z_shape = nn.Embedding(num_latents, c.z_shape_dim)
        self.z_detail = nn.Embedding(num_latents, c.z_detail_dim)
        nn.init.zeros_(self.z_shape.weight)  # reference: auto-decoder codes start at zero
        nn.init.zeros_(self.z_detail.weight)
        self.register_buffer("box_min", torch.tensor(c.box_min), persistent=False)
        self.register_buffer("box_max", torch.tensor(c.box_max), persistent=False)
        self.register_buffer("init_bones", torch.tensor([bone_names.index(b) for b in c.init_bones]), persistent=False)
        self.broyden = deformer.BroydenConfig(max_iter=c.broyden_iters, tol=c.broyden_tol, diverge=c.broyden_diverge)

    # -- canonical fields ----------------------------------------------------------------
    def features(self, z_shape: torch.Tensor) -> torch.Tensor:
        """z_shape: (B, Z) -> feature volume (B, C, D, H, W) over the canonical box."""
        return self.generator(z_shape)

    def occupancy_logits(self, x: torch.Tensor, betas: torch.Tensor, volume: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Canonical occupancy logits and features. x: (B, N, 3); betas: (B, 6) -> (B, N), (B, N, width)."""
        query = self.canonical_query(x, betas, volume)
        return query.logits, query.features

    def canonical_query(self, x: torch.Tensor, betas: torch.Tensor, volume: torch.Tensor) -> CanonicalQuery:
        """The occupancy network at canonical points: logits (B, N), its last hidden feature ``f`` (B, N, width)
        (the detail stage's normal network reads it) and the size-neutral points (B, N, 3) it saw.

        x: (B, N, 3); betas: (B, 6); volume: (B, C, D, H, W).
        """
        xn = self.warp.forward_conditioned(x, self.warp.condition(betas)[:, None])
        return self._query_warped(xn, sample_volume(volume, xn, self.box_min, self.box_max))

    def occupancy_rows(self, x: torch.Tensor, subject: torch.Tensor, betas: torch.Tensor, volume: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`occupancy_logits` of rows of several subjects in one pass of each network.

        x: (M, 3) canonical; subject: (M,) long; betas: (B, 6); volume: (B, C, D, H, W) -> (M,), (M, width).
        """
        xn = self.warp.forward_conditioned(x, self.warp.condition(betas), subject)
        # by gather (voxel_rows copies the generator's volume, which it returns in the default layout, into rows):
        # 18k rows of a cpu-small step with gradients 41 -> 18 ms against one grid_sample over the subjects stacked
        # along depth (2026-12-18)
        feat = sample_rows(voxel_rows(volume), tuple(volume.shape[2:]), xn, subject, self.box_min, self.box_max)
        query = self._query_warped(xn, feat)
        return query.logits, query.features

    def _query_warped(self, xn: torch.Tensor, feat: torch.Tensor) -> CanonicalQuery:
        """The occupancy network at size-neutral points. xn: (..., 3); feat: (..., C) their generated features."""
        if self.shared_grid is not None:  # one lookup for all subjects' rows
            xs = xn.reshape(1, -1, 3)
            if self.config.shared_grid_smoothstep:
                xs = smoothstep_in_cells(xs, self.box_min, self.box_max, self.config.shared_grid_shape)
            shared = sample_volume(self.shared_grid, xs, self.box_min, self.box_max)
            feat = torch.cat([feat, shared.reshape(*xn.shape[:-1], shared.shape[-1]).to(feat.dtype)], -1)
        logit, hidden = self.occupancy(torch.cat([positional_encoding(xn, self.config.encoding_frequencies), feat], -1))
        return CanonicalQuery(logit[..., 0], hidden, xn)

    def skinning_weights(self, x: torch.Tensor, betas: torch.Tensor, z_shape: torch.Tensor) -> torch.Tensor:
        """x: (B, N, 3) canonical -> (B, N, J)."""
        b, n, _ = x.shape
        subject = torch.arange(b, device=x.device).repeat_interleave(n)
        return self.weights_fn(betas, z_shape)(x.reshape(-1, 3), subject).reshape(b, n, -1)

    def weights_fn(self, betas: torch.Tensor, z_shape: torch.Tensor) -> deformer.WeightsFn:
        """The skinning field as the deformer's row function (x (M, 3), subject (M,)) -> (M, J)."""

        warp_cond, skinning_cond = self.warp.condition(betas), self.skinning.condition(z_shape)  # once per subject

        def fn(x: torch.Tensor, subject: torch.Tensor) -> torch.Tensor:
            return self.skinning.forward_conditioned(self.warp.forward_conditioned(x, warp_cond, subject), skinning_cond,
                                                     subject)

        return fn

    # -- posed queries -------------------------------------------------------------------
    def posed_occupancy(
        self, x_posed: torch.Tensor, transforms: torch.Tensor, betas: torch.Tensor, z_shape: torch.Tensor,
        volume: torch.Tensor, with_gradients: bool = True, bf16: bool = False, grid_band: deformer.GridBand | None = None,
    ) -> PosedQuery:
        """Occupancy of posed points: the max over valid canonical roots (SNARF/gDNA).

        x_posed: (B, N, 3); transforms: (B, J, 4, 4) canonical -> posed; betas: (B, 6); z_shape: (B, Z).
        ``bf16`` runs the occupancy network under bfloat16 autocast (the root search stays float32). ``grid_band``:
        the skinning grid's field evaluated near the bodies only (:func:`deformer.build_skinning_grid`).

        With gradients, the max passes its gradient to one candidate per point: the roots of
        points with several distinct roots are evaluated first without gradients to find it,
        then only the winning root of each point is corrected (implicit differentiation) and
        evaluated with gradients. The same loss and gradients as differentiating through every
        candidate, with the roots that lose the max (a third of them in training) left out of
        the backward pass and the correction, and points with one root evaluated once. The
        returned ``candidate_logits`` carry no gradient.
        """
        weights_fn = self.weights_fn(betas, z_shape)
        with torch.no_grad():
            grid = deformer.build_skinning_grid(weights_fn, transforms, self.box_min, self.box_max, self.config.skinning_grid,
                                                grid_band)
            roots = deformer.search_roots(x_posed, transforms, self.init_bones, deformer.grid_blended_fn(grid), self.broyden)
        b, n, k, _ = roots.x.shape
        unique = deformer.unique_roots(roots.x, roots.valid, self.config.duplicate_root_tol)  # (B, N, K)
        count = unique.sum(-1, keepdim=True)
        rows = (unique & (count > 1) if with_gradients else unique).reshape(-1).nonzero(as_tuple=True)[0]
        subject = torch.arange(b, device=x_posed.device).repeat_interleave(n * k)
        x = roots.x.reshape(-1, 3)
        logits = torch.full((b * n * k,), self.config.invalid_logit, device=x_posed.device, dtype=x_posed.dtype)
        with torch.no_grad(), torch.autocast(x_posed.device.type, dtype=torch.bfloat16, enabled=bf16):
            row_logits = self._logits_rows(x[rows], subject[rows], betas, volume)
        candidates = logits.index_put((rows,), row_logits).reshape(b, n, k)
        if not with_gradients:
            return PosedQuery(candidates.max(dim=-1).values, roots, candidates)
        # the winning candidate: the max among several roots, else the only one (argmax: the first True)
        pick = torch.where(count[..., 0] > 1, candidates.max(dim=-1).indices, unique.int().argmax(-1))
        points = (count.reshape(-1) > 0).nonzero(as_tuple=True)[0]  # points with a root, in B*N
        winners = points * k + pick.reshape(-1)[points]
        xw = deformer.implicit_correction(x[winners], roots.jac_inv.reshape(-1, 3, 3)[winners], subject[winners], weights_fn,
                                          transforms)
        with torch.autocast(x_posed.device.type, dtype=torch.bfloat16, enabled=bf16):
            winner_logits = self._logits_rows(xw, subject[winners], betas, volume)
        candidates = candidates.reshape(-1).index_put((winners,), winner_logits.detach()).reshape(b, n, k)
        posed = torch.full((b * n,), self.config.invalid_logit, device=x_posed.device, dtype=x_posed.dtype)
        return PosedQuery(posed.index_put((points,), winner_logits).reshape(b, n), roots, candidates)

    def _logits_rows(self, x: torch.Tensor, subject: torch.Tensor, betas: torch.Tensor, volume: torch.Tensor) -> torch.Tensor:
        """Occupancy logits of canonical points given by rows, in x's dtype (also under autocast).

        x: (M, 3), subject: (M,) -> (M,).
        """
        return self.occupancy_rows(x, subject, betas, volume)[0].to(x.dtype)

"""Stage one (coarse shape, skinning, body-size warp): its losses, warm-ups, optimiser and schedule.

One step over a batch of scans:
  posed occupancy BCE at 2000 near-surface + 250 uniform points per scan
  + (first aux_steps steps, the reference's first epoch) bone occupancy (points on bones are inside)
    and joint skinning (half on each adjacent bone at joints)
  + (ours, first body_skinning_steps steps) the skinning prior around the body
  + warp loss (shaped canonical body vertices -> the neutral body's) + latent L2,
weighted as in the reference (config.TrainConfig). Adam, gradient clipping, cosine schedule.

B scans in a batch, N query points per scan, J bones, C feature channels.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from gdna_cli.config import Config, TrainConfig
from gdna_cli.model.targets import BodyTargets

# --------------------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------------------


def step_losses(core, batch: dict, targets: BodyTargets, config: Config, step: int, generator: torch.Generator,
                grid_band=None) -> dict:
    """All stage-one losses for one batch at a step (0-based). grid_band: the batch's skinning-grid band
    (:class:`StageOneLoss`; None: the whole grid).

    batch: "index" (B,), "betas" (B, 6), "bone_transforms" (B, J, 4, 4), "points" (B, N, 3),
    "occupancy" (B, N). Returns a dict of scalar tensors incl. 'total' and 'valid_roots' (the
    share of points with a valid root).
    """
    t = config.train
    index = batch["index"]
    betas = batch["betas"]
    losses, found, z, volume = occupancy_loss(core, batch, targets, t.bf16_autocast, grid_band)
    total = t.w_occupancy * losses["occupancy"]
    if step < t.aux_steps:
        losses.update(auxiliary_losses(core, targets, index, betas, z, volume))
        total = total + t.w_bone_occupancy * losses["bone_occupancy"] + t.w_joint_skinning * losses["joint_skinning"]
    if step < t.body_skinning_steps and t.w_body_skinning > 0 and targets.prior_points.shape[1] > 0:
        losses["body_skinning"] = body_skinning_loss(core, targets, index, betas, z, t.warp_vertices, generator)
        total = total + t.w_body_skinning * losses["body_skinning"]
    losses["warp"] = warp_loss(core, targets, index, betas, t.warp_vertices, generator)
    losses["latent"] = (z**2).sum(-1).mean()
    total = total + t.w_warp * losses["warp"] + t.w_latent * losses["latent"]
    losses["total"] = total
    losses["valid_roots"] = found.float().mean().detach()
    return losses


def occupancy_loss(core, batch: dict, targets: BodyTargets, bf16: bool, grid_band=None
                   ) -> tuple[dict, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Posed occupancy BCE over the points with a valid root.

    Points without any valid root carry no gradient (their logit is a constant): they are left
    out, so the loss measures what the model can learn at this step.
    Returns {"occupancy": ()}, found (B, N), the shape codes z (B, Z) and the feature volume
    (B, C, D, H, W), which the other losses reuse.
    """
    index, betas = batch["index"], batch["betas"]
    transforms = batch["bone_transforms"] @ torch.linalg.inv(targets.canonical[index])  # canonical -> posed
    z = core.z_shape(index)
    with torch.autocast(betas.device.type, dtype=torch.bfloat16, enabled=bf16):
        volume = core.features(z).float()
    query = core.posed_occupancy(batch["points"], transforms, betas, z, volume, bf16=bf16, grid_band=grid_band)
    found = query.roots.valid.any(-1)
    losses = {"occupancy": F.binary_cross_entropy_with_logits(query.logits[found], batch["occupancy"][found])}
    return losses, found, z, volume


def auxiliary_losses(core, targets: BodyTargets, index: torch.Tensor, betas: torch.Tensor, z: torch.Tensor,
                     volume: torch.Tensor) -> dict:
    """The reference's first-epoch auxiliaries: points on bones are inside; joints skin half to each adjacent bone.

    index: (B,); betas: (B, 6); z: (B, Z); volume: (B, C, D, H, W) -> {"bone_occupancy": (), "joint_skinning": ()}.
    """
    bone_logits, _ = core.occupancy_logits(targets.bone_points[index], betas, volume)
    losses = {"bone_occupancy": F.binary_cross_entropy_with_logits(bone_logits, torch.ones_like(bone_logits))}
    w = core.skinning_weights(targets.joint_points[index], betas, z)
    losses["joint_skinning"] = F.mse_loss(w, targets.joint_weights.expand_as(w))  # as SNARF's joint loss
    return losses


def body_skinning_loss(core, targets: BodyTargets, index: torch.Tensor, betas: torch.Tensor, z: torch.Tensor,
                       count: int, generator: torch.Generator) -> torch.Tensor:
    """MSE between the learned weights and the skinning prior at ``count`` random prior points (ours).

    index: (B,); betas: (B, 6); z: (B, Z) -> ().
    """
    pick = torch.randint(targets.prior_points.shape[1], (count,), generator=generator)
    w_body = core.skinning_weights(targets.prior_points[index][:, pick], betas, z)
    return F.mse_loss(w_body, targets.prior_weights[index][:, pick])


def warp_loss(core, targets: BodyTargets, index: torch.Tensor, betas: torch.Tensor, count: int,
              generator: torch.Generator) -> torch.Tensor:
    """MSE between warped shaped body vertices and the neutral body's (reference). index, betas: (B,), (B, 6) -> ()."""
    pick = torch.randint(targets.body_vertices.shape[1], (count,), generator=generator)
    warped = core.warp(targets.body_vertices[index][:, pick], betas[:, None].expand(-1, count, -1))
    return F.mse_loss(warped, targets.neutral_vertices[pick].expand_as(warped))


class StageOneLoss(torch.nn.Module):
    """The model with its stage-one losses as one module, so that DDP wraps a single forward.

    forward(batch, step) -> the dict of :func:`step_losses`.
    """

    def __init__(self, core, targets: BodyTargets, config: Config, generator: torch.Generator):
        super().__init__()
        self.core = core
        self.targets = targets
        self.config = config
        self.generator = generator
        self.bands = scan_grid_bands(core, targets, config.train.skinning_grid_band)

    def forward(self, batch: dict, step: int) -> dict:
        band = None
        if self.bands is not None:
            from gdna_cli.model.deformer import stack_bands

            band = stack_bands([self.bands[int(i)] for i in batch["index"]], self.bands[0][1].shape[0],
                               batch["points"].device)
        return step_losses(self.core, batch, self.targets, self.config, step, self.generator, band)


def scan_grid_bands(core, targets: BodyTargets, band: float) -> list | None:
    """Per training scan, the skinning grid's voxels within ``band`` m of its canonical body and each voxel's nearest
    of them (deformer.voxel_band); None for band 0 (the whole grid)."""
    if band <= 0:
        return None
    from gdna_cli.model.deformer import voxel_band
    from gdna_cli.model.grids import grid_points

    grid = grid_points(core.box_min, core.box_max, core.config.skinning_grid).cpu().numpy()
    return [voxel_band(grid, v.cpu().numpy(), band) for v in targets.body_vertices]


# --------------------------------------------------------------------------------------
# Warm-ups (ours): before step one
# --------------------------------------------------------------------------------------


def warm_up(core, targets: BodyTargets, betas: torch.Tensor, config: Config) -> None:
    """Both warm-ups of a fresh run, skinning then occupancy, each with its own seeded generator. betas: (S, 6)."""
    seed = config.train.seed
    warm_up_skinning(core, targets, betas, config, torch.Generator().manual_seed(seed + 2))
    warm_up_occupancy(core, targets, betas, config, torch.Generator().manual_seed(seed + 3))


def warm_up_skinning(core, targets: BodyTargets, betas: torch.Tensor, config: Config, generator: torch.Generator) -> float:
    """Fit the size warp and the skinning field (nothing else) to the body before step one.

    Ours, not the reference's: with random initial weights the first correspondences are
    meaningless and the occupancy cannot start to learn. A few hundred cheap steps fit the warp
    to its loss and the skinning field, on warped points, to the skinning prior (body weights
    around the body), so the search finds sensible roots from step one. With the warp still the
    identity, one field could not serve bodies of different sizes. betas: (S, 6), one row per
    scan. Returns the final prior MSE (NaN when there is nothing to fit).
    """
    t = config.train
    if t.skinning_warmup_steps <= 0 or targets.prior_points.shape[1] == 0:
        return float("nan")
    opt = torch.optim.Adam([*core.skinning.parameters(), *core.warp.parameters()], lr=t.skinning_warmup_lr)
    z = core.z_shape.weight.detach()
    loss = torch.tensor(float("nan"))
    for _ in range(t.skinning_warmup_steps):
        who = warmup_subjects(len(betas), t.warmup_subjects, generator, betas.device)
        pick = torch.randint(targets.prior_points.shape[1], (t.warp_vertices,), generator=generator)
        with torch.no_grad():
            x = core.warp(targets.prior_points[who][:, pick], betas[who][:, None].expand(-1, len(pick), -1))
        w = core.skinning(x, z[who][:, None].expand(-1, len(pick), -1))
        loss = F.mse_loss(w, targets.prior_weights[who][:, pick])
        total = loss + t.w_warp * warp_loss(core, targets, who, betas[who], t.warp_vertices, generator)
        _descend(opt, total)
    return float(loss.detach())


def warmup_subjects(count: int, per_step: int, generator: torch.Generator, device: torch.device) -> torch.Tensor:
    """The scans of one warm-up step: all ``count`` of them when there are at most ``per_step``, else a random
    ``per_step`` (drawing nothing from ``generator`` in the first case, so small runs keep their draws). -> (k,) long."""
    if count <= per_step:
        return torch.arange(count, device=device)
    return torch.randperm(count, generator=generator)[:per_step].to(device)


def warm_up_occupancy(core, targets: BodyTargets, betas: torch.Tensor, config: Config, generator: torch.Generator) -> float:
    """Fit the occupancy field, the generator (latent codes at zero) and the shared grid to the naked canonical bodies.

    Ours, not the reference's (whose bone-occupancy loss is a weak form of it): the occupancy
    then starts from a body and training only has to learn the clothes and hair. betas: (S, 6).
    Returns the final BCE (NaN when there is nothing to fit).
    """
    t = config.train
    if t.occupancy_warmup_steps <= 0 or targets.occupancy_points.shape[1] == 0:
        return float("nan")
    opt = _occupancy_warmup_optimizer(core, t)
    z = core.z_shape.weight.detach()
    if bool(z.any()):
        raise ValueError("the occupancy warm-up expects the latent codes at their zero initialisation")
    loss = torch.tensor(float("nan"))
    count = config.sampling.near_per_step
    for _ in range(t.occupancy_warmup_steps):
        who = warmup_subjects(len(betas), t.warmup_subjects, generator, betas.device)
        pick = torch.randint(targets.occupancy_points.shape[1], (count,), generator=generator)
        volume = core.features(z[:1]).expand(len(who), -1, -1, -1, -1)  # the codes are all zero here
        logits, _ = core.occupancy_logits(targets.occupancy_points[who][:, pick], betas[who], volume)
        loss = F.binary_cross_entropy_with_logits(logits, targets.occupancy_labels[who][:, pick])
        _descend(opt, loss)
    return float(loss.detach())


def _occupancy_warmup_optimizer(core, t: TrainConfig) -> torch.optim.Adam:
    """Adam over the occupancy field and the generator; the shared grid keeps its ratio to the networks' rate (lr_grid / lr)."""
    groups = [{"params": [*core.occupancy.parameters(), *core.generator.parameters()], "lr": t.occupancy_warmup_lr}]
    if core.shared_grid is not None:
        groups.append({"params": [core.shared_grid], "lr": t.occupancy_warmup_lr * t.lr_grid / t.lr})
    return torch.optim.Adam(groups)


def _descend(opt: torch.optim.Optimizer, loss: torch.Tensor) -> None:
    """One optimiser step on a scalar loss."""
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


# --------------------------------------------------------------------------------------
# Optimiser and schedule
# --------------------------------------------------------------------------------------


def learning_rate(step: int, config: Config, base: float | None = None) -> float:
    """The cosine schedule at a step (0-based) for a group whose initial rate is ``base`` (default: ``train.lr``)."""
    t = config.train
    progress = min(step / max(t.lr_decay_steps, 1), 1.0)
    return (t.lr if base is None else base) * (t.lr_min_ratio + (1 - t.lr_min_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def make_optimizer(core, config: Config) -> torch.optim.Adam:
    """Adam over the networks at ``train.lr``, the latent codes at ``train.lr_latent`` and the
    shared feature grid (when the model has one) at ``train.lr_grid``.

    Each group keeps its initial rate as ``base_lr`` for :func:`set_learning_rates`.
    """
    t = config.train
    latents = [core.z_shape.weight, core.z_detail.weight]
    grids = [core.shared_grid] if core.shared_grid is not None else []
    ids = {id(p) for p in latents + grids}
    networks = [p for p in core.parameters() if id(p) not in ids]
    groups = [{"params": networks, "lr": t.lr, "base_lr": t.lr},
              {"params": latents, "lr": t.lr_latent, "base_lr": t.lr_latent}]
    if grids:
        groups.append({"params": grids, "lr": t.lr_grid, "base_lr": t.lr_grid})
    return torch.optim.Adam(groups)


def set_learning_rates(optimizer: torch.optim.Optimizer, step: int, config: Config) -> None:
    """Every group's rate at a step (0-based): the cosine schedule from the group's ``base_lr``."""
    for group in optimizer.param_groups:
        group["lr"] = learning_rate(step, config, group["base_lr"])

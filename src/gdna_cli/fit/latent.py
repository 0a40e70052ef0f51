"""Latent fitting: the model's shape code, with betas, pose and the global transform, fitted so that the
model's posed occupancy explains a scan (``gdna fit`` without ``--body-only``; issue 18).

The fit starts from the body registration (:mod:`gdna_cli.fit.register`) in the normalised frame
(metres, Z up, facing -Y: the model's posed frame) and optimises, per candidate start,

- the shape code ``z = mean + (eps * scale) @ basis + off``: eps in the span of the training codes
  (the PCA latent prior of :mod:`gdna_cli.model.prior`), off orthogonal to it; the Mahalanobis term
  ``|eps|^2 + |off / off_span_sd|^2`` keeps the code where the model has seen people;
- the betas (through the rest joints, linear in betas around each round's start, and the size warp);
- the local rotations, a rotation of the whole body about its root and a translation.

Data terms: the binary cross-entropy of the posed occupancy (the max over the canonical
correspondences the deformer finds) at the labelled points of :mod:`gdna_cli.fit.targets`, and of
the canonical occupancy at *probes*: canonical points where the model is inside or near its own
surface, posed by its skinning, labelled by the scan away from its surface
(:class:`gdna_cli.fit.targets.SpaceLabels`). The first sees where the scan is, the second where the
model has material the scan has not.

The correspondences are searched once per round (the Fast-SNARF grid search) and then *tracked*:
at every step each root takes one Newton step ``x <- x - J^-1 (d(x) - x')`` with the search's
inverse Jacobian, which is also what carries the implicit gradient of the root to the pose, betas
and code. So a step costs the skinning and occupancy networks on the tracked roots and the
generator, not a new search.

Candidates: the prior mean and the training codes that explain the scan best at the registered
pose (``nearest_codes``), batched for ``prune_round`` short rounds; then only the one with the lowest
loss goes on. Shapes: B candidates, N points, M tracked roots, J bones, K prior directions, Z code size.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from gdna_cli.body import BodyModel, forward_kinematics
from gdna_cli.model import deformer
from gdna_cli.rotations import matrix_to_rotvec, rotvec_to_matrix


@dataclasses.dataclass(frozen=True)
class LatentFitConfig:
    """Every setting of the latent fit, each with its origin (measured on synth seed 777: docs/fitting.md)."""

    # -- labelled points (gdna_cli.fit.targets) ----------------------------------------
    surface_samples: int = 40_000  # ours: ~7 mm between area-weighted samples on a clothed 1.8 m person
    # ours: a mesh with at most this share of open edges is closed (winding-number labels); debris
    # triangles (each 3 open edges) of 1% of the faces make it open.
    max_open_edges: float = 1e-3
    # gDNA's training samples are N(0, 1 cm) around the surface; ours: half at 5 mm (the surface's
    # position) and half at 2 cm (the clothes' extent).
    near_sigmas: tuple[float, ...] = (0.005, 0.02)
    box_samples: int = 4_000  # ours: points uniform in the scan's box (gDNA trains on 1:8 uniform:near)
    box_padding: float = 0.1  # as SamplingConfig.uniform_padding (m)
    outside_offsets: tuple[float, ...] = (0.01, 0.03)  # ours: free space along the normal of open scans (m)
    inside_offset: float = 0.005  # ours: just inside the surface of open scans (m): thin cloth has ~1 cm
    normal_neighbours: int = 12  # ours: point-cloud normals from the 12 nearest samples (~1 cm around)
    # ours: samples farther than this from the registered body are no part of the person (debris)
    max_body_distance: float = 0.3
    # -- candidates ---------------------------------------------------------------------
    nearest_codes: int = 3  # ours: the training codes of lowest loss at the registered pose, next to the mean
    score_points: int = 4_000  # ours: labelled points that rank the training codes
    # ours: with more training codes than this, all are first ranked on the first pre_score_points of those points
    # and only this many of lowest loss on all of them (256 codes x 4000 points: 28 s a fit, 1 thread; docs/fitting.md)
    pre_score_keep: int = 16
    pre_score_points: int = 500
    prune_round: int = 1  # ours: rounds all candidates run before only the best goes on
    candidate_steps: int = 6  # ours: tracked steps per round while several candidates run (steps_per_round after)
    # -- optimisation --------------------------------------------------------------------
    rounds: int = 6  # ours: a correspondence search per round
    steps_per_round: int = 15  # ours: tracked Adam steps between searches
    points_per_round: int = 4_000  # ours: labelled points per round (fresh each round)
    lr_latent: float = 0.1  # ours: Adam step of eps (prior standard deviations)
    # ours: a third of the registration's refine stage: 0.01 moved the height value of tune scans by 0.17 (the
    # size warp taken for a shape control) where the registration had it right
    lr_betas: float = 0.003
    lr_pose: float = 0.01  # ours: as the registration's refine stage (rad)
    lr_rot: float = 0.005  # ours: as the registration's refine stage (rad)
    lr_transl: float = 0.003  # ours: as the registration's refine stage (m)
    lr_decay: float = 0.8  # ours: every round's rates are this times the previous round's
    weight_prior: float = 1e-3  # ours: weight of the code's Mahalanobis term |eps|^2
    # ours: after every step the code is put back inside the ball of this many prior standard deviations per
    # direction (sqrt(|eps|^2 / K)), just wider than the farthest training code (run v5-long: 256 codes at 0.77 to
    # 1.40). Seen on held-out seed 4321: two fits diverged to 2.48 and 2.26 (docs/runs/fit4321_v5long). 0: no bound.
    max_code_sd: float = 1.5
    # ours: standard deviation of the code off the training codes' span (0: the code stays in the span);
    # its Mahalanobis term |off / off_span_sd|^2 has weight_prior too.
    off_span_sd: float = 0.0
    lr_off_span: float = 0.01  # ours: Adam step of the off-span part (code units)
    weight_pose: float = 1.0  # ours: squared change (rad^2) of the local rotations from the registration's
    weight_betas: float = 0.1  # ours: squared change of the betas from the registration's
    # ours: the betas the model's fit starts from and keeps lie within the model's training betas (their range over
    # the training scans, widened by this much; None: Anny's whole range, 0 to 1). The model's skinning and size warp
    # are conditioned on the betas and were never trained outside that range: on held-out seed 4321 the 2 fits that
    # ran worst (s0003_p00, s0006_p00) had registered ages of 0.44 and 0.43 against the training set's 0.62 to 0.95,
    # and ended with their codes at max_code_sd (docs/fitting.md, "Betas within the training range").
    training_betas_margin: float | None = 0.0
    betas_fd_step: float = 0.05  # as RegistrationConfig.betas_fd_step
    # ours: a tracked root whose residual |d(x) - x'| exceeds this (m) is dropped until the next search
    track_tolerance: float = 0.02
    # -- probes of the model's own shape (gdna_cli.fit.targets.SpaceLabels) ----------------------
    # ours: canonical points where the model is inside or near its surface, posed by its skinning and
    # labelled by the scan away from its surface: the fit-to-scan side (shards, sheets between the
    # legs, bulk the scan does not have), which points near the scan do not see.
    probe_points: int = 1500  # per candidate and round
    probe_spacing: float = 0.05  # ours: the canonical lattice the probes are drawn from (m), jittered in its cells
    probe_min_logit: float = -2.0  # ours: lattice nodes at or above this logit are inside or near the surface
    probe_free_distance: float = 0.02  # ours: probes nearer the scan than this (m) get no label
    probe_label_spacing: float = 0.025  # as RegistrationConfig.grid_spacing: the winding lattice of the labels
    weight_probe: float = 1.0  # ours: weight of the probes' BCE next to the near-surface BCE
    # -- the body's core (ours) ----------------------------------------------------------------
    # Canonical points on the registered body's bone axes, deeper than core_min_depth (m) below its skin, are
    # inside any clothed person: their BCE against "inside" keeps the code from emptying the canonical shape
    # (held-out 4321 s0003_p01, a deep crouch: without it the fitted code decoded to a few scattered blobs).
    core_per_bone: int = 8  # samples along each bone (gdna_cli.body.BodyModel.canonical_bone_samples)
    core_min_depth: float = 0.015  # ours: a finger's radius is ~8 mm; limbs and the torso keep theirs
    weight_core: float = 1.0  # ours: as weight_probe
    # -- output ----------------------------------------------------------------------------
    resolution: int = 128  # ours: MISE resolution of the fitted avatar (32 x a power of two)
    # ours: fitted.ply is "posed", MISE of the posed occupancy through the deformer (what the fit optimises), or
    # "reposed", the canonical avatar reposed by its vertex weights, whose faces between vertices of very different
    # weights stretch into sheets (held-out 4321 s0003_p00: a flat sheet from the arm to the hip). Both are measured.
    fitted_surface: Literal["posed", "reposed"] = "posed"
    posed_box_padding: float = 0.1  # ours: the posed MISE box is the reposed avatar's grown by this (m)
    # -- metrics and the poor-fit flag ------------------------------------------------------
    metric_samples: int = 30_000  # ours: area-uniform samples of the scan and of the fit (~8 mm apart)
    # ours: a fit is poor when either mean distance exceeds this (m): on synth seed 777 the body alone
    # is 10-15 mm off a clothed scan and the full fit less; a person fitted to a cube is ~100 mm off.
    poor_distance_m: float = 0.025
    poor_fscore: float = 0.3  # ours: ... or fewer than this share of both surfaces lie within 1 cm of the other
    # ours: ... or fewer than this share of the labelled points have a canonical correspondence (off the body)
    poor_found: float = 0.9
    # ours: ... or the code is farther than this many prior standard deviations from the mean, on average per
    # direction (sqrt(|eps|^2 / K)): the training codes themselves lie at about 1. With max_code_sd set below it, a
    # code cannot get this far, and one that ends at max_code_sd counts instead: of 50 held-out fits of default
    # model v5 (seeds 4321, 3141, 8642; 2026-12-25), the 8 whose codes ended at the bound were 13 to 46 mm off their
    # scans (Chamfer, mean 23.7), the other 42 had a mean of 7.7 mm.
    poor_code_sd: float = 3.0
    # ours: ... or the fit is farther from the scan than the registered body alone by more than this (m) both ways
    # (on held-out seed 4321 with model v4, 7 of 20 fits were, by 1 to 21 mm: docs/runs/fit4321_v4b).
    poor_versus_body_m: float = 0.001
    # ours: a poor fit (the reasons above) that started from a training code is fitted again from the prior mean
    # alone, and the one of lower Chamfer distance to the scan is kept (issue 18: on held-out seed 4321, 3 of the
    # 5 poor fits of v5-long started from one long-coat code and ran to the code bound)
    retry_poor_from_mean: bool = True
    seed: int = 0


@dataclasses.dataclass
class LatentState:
    """Per candidate (B): eps (B, K) code coordinates; betas (B, 6); pose (B, J, 3) local rotations
    (root entry unused); rot0 (B, 3, 3) and delta (B, 3): the root rotation exp(delta) rot0; transl (B, 3)."""

    eps: torch.Tensor
    off: torch.Tensor
    betas: torch.Tensor
    pose: torch.Tensor
    rot0: torch.Tensor
    delta: torch.Tensor
    transl: torch.Tensor
    labels: list[str]

    def select(self, idx: list[int]) -> LatentState:
        t = lambda x: x.detach()[idx].clone()  # noqa: E731
        return LatentState(t(self.eps), t(self.off), t(self.betas), t(self.pose), t(self.rot0), t(self.delta),
                           t(self.transl), [self.labels[i] for i in idx])

    def root(self) -> torch.Tensor:
        """(B, 3, 3) the root rotation exp(delta) rot0."""
        return rotvec_to_matrix(self.delta) @ self.rot0

    def rotvec(self) -> torch.Tensor:
        """(B, J, 3): the pose with the root's rotation vector (the pose-file convention; not for gradients:
        the rotation-to-vector map has none that are safe everywhere)."""
        root = matrix_to_rotvec(self.root())
        return torch.cat([root[:, None], self.pose[:, 1:]], 1)


@dataclasses.dataclass
class LatentFit:
    """The result: z_shape (Z,), betas (6,), rotvec (J, 3) with the root, transl (3,) (normalised frame),
    loss, the candidate that won, code_sd (sqrt(|eps|^2 / K): the code's distance from the prior mean in
    standard deviations per direction), and per-round history [{"round", "labels", "loss" (B,), "data" (B,),
    "found" (B,), ...}]."""

    z_shape: np.ndarray
    betas: np.ndarray
    rotvec: np.ndarray
    transl: np.ndarray
    loss: float
    label: str
    code_sd: float
    history: list[dict]
    seconds: float


# --------------------------------------------------------------------------------------
# The code, the body and the transforms
# --------------------------------------------------------------------------------------


def code_from_eps(prior: dict, eps: torch.Tensor, off: torch.Tensor | None = None) -> torch.Tensor:
    """z (B, Z) = mean + (eps * scale) @ basis (+ the part of off (B, Z) orthogonal to the basis). eps: (B, K)."""
    z = prior["mean"] + (eps * prior["scale"]) @ prior["basis"]
    return z if off is None else z + off_span(prior, off)


def off_span(prior: dict, off: torch.Tensor) -> torch.Tensor:
    """The part (B, Z) of off (B, Z) orthogonal to the prior's span."""
    return off - (off @ prior["basis"].T) @ prior["basis"]


def bound_code(eps: torch.Tensor, max_sd: float) -> torch.Tensor:
    """Scale each row of eps (B, K) in place back into the ball sqrt(|eps|^2 / K) <= max_sd (0: no bound)."""
    if max_sd > 0 and eps.shape[1] > 0:
        limit = max_sd * eps.shape[1] ** 0.5
        eps.mul_((limit / eps.norm(dim=1, keepdim=True).clamp_min(1e-12)).clamp(max=1.0))
    return eps


def eps_from_code(prior: dict, z: torch.Tensor) -> torch.Tensor:
    """Coordinates (B, K) of codes z (B, Z) in the prior's span (the rest is dropped)."""
    return ((z - prior["mean"]) @ prior["basis"].T) / prior["scale"]


def canonical_to_posed(body: BodyModel, joints: torch.Tensor, rotvec: torch.Tensor, transl: torch.Tensor) -> torch.Tensor:
    """Bone transforms (B, J, 4, 4) from the canonical pose to a pose. joints: (B, J, 3) rest joints;
    rotvec: (B, J, 3) with the root; transl: (B, 3)."""
    posed = forward_kinematics(rotvec, transl, joints, body.parents)
    canon = forward_kinematics(body.canonical_rotvec().to(joints).expand(joints.shape[0], -1, -1),
                               torch.zeros_like(transl), joints, body.parents)
    return posed @ rigid_inverse(canon)


def canonical_to_posed_root(body: BodyModel, joints: torch.Tensor, root: torch.Tensor, pose: torch.Tensor,
                            transl: torch.Tensor) -> torch.Tensor:
    """:func:`canonical_to_posed` with the root rotation as a matrix root (B, 3, 3) (differentiable everywhere);
    pose: (B, J, 3) local rotations (the root entry is ignored).

    The root turns the whole posed body about the posed root head h0 + t: A = G A', A' the transforms
    with no root rotation, G = [R | c - R c], c = h0 + t.
    """
    pose0 = torch.cat([torch.zeros_like(pose[:, :1]), pose[:, 1:]], 1)
    unrooted = canonical_to_posed(body, joints, pose0, transl)
    c = joints[:, 0] + transl
    g = torch.zeros_like(unrooted[:, 0])
    g[:, :3, :3] = root
    g[:, :3, 3] = c - (root @ c[..., None])[..., 0]
    g[:, 3, 3] = 1.0
    return g[:, None] @ unrooted


def rigid_inverse(m: torch.Tensor) -> torch.Tensor:
    """Inverses (..., 4, 4) of rigid transforms (..., 4, 4)."""
    rt = m[..., :3, :3].transpose(-1, -2)
    out = torch.zeros_like(m)
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ m[..., :3, 3:])[..., 0]
    out[..., 3, 3] = 1.0
    return out


# --------------------------------------------------------------------------------------
# Correspondences: searched per round, tracked per step
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class TrackedRoots:
    """Canonical roots of posed points, one row per distinct valid candidate.

    x: (M, 3); jac_inv: (M, 3, 3); subject, point, candidate: (M,) long; target: (M, 3) the posed points.
    """

    x: torch.Tensor
    jac_inv: torch.Tensor
    subject: torch.Tensor
    point: torch.Tensor
    candidate: torch.Tensor
    target: torch.Tensor


@torch.no_grad()
def search(model, x_posed: torch.Tensor, transforms: torch.Tensor, betas: torch.Tensor, z: torch.Tensor) -> TrackedRoots:
    """The deformer's grid search for posed points (B, N, 3); transforms (B, J, 4, 4); betas (B, 6); z (B, Z)."""
    weights_fn = model.weights_fn(betas, z)
    grid = deformer.build_skinning_grid(weights_fn, transforms, model.box_min, model.box_max, model.config.skinning_grid)
    roots = deformer.search_roots(x_posed, transforms, model.init_bones, deformer.grid_blended_fn(grid), model.broyden)
    keep = deformer.unique_roots(roots.x, roots.valid, model.config.duplicate_root_tol)
    # a singular Broyden estimate (inf) would turn the tracked step and, through 0 * inf, every gradient to NaN
    keep &= torch.isfinite(roots.jac_inv).flatten(-2).all(-1) & torch.isfinite(roots.x).all(-1)
    b, n, k = keep.nonzero(as_tuple=True)
    return TrackedRoots(roots.x[b, n, k], roots.jac_inv[b, n, k], b, n, k, x_posed[b, n])


def track(model, roots: TrackedRoots, transforms: torch.Tensor, betas: torch.Tensor, z: torch.Tensor
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """One Newton step of every root at the current transforms, betas and codes (differentiable in them).

    Returns the new roots (M, 3) and their residuals |d(x) - x'| (M,) before the step.
    """
    w = model.weights_fn(betas, z)(roots.x, roots.subject)
    d = deformer.apply_affine(deformer.blend_rows(w, transforms, roots.subject), roots.x)
    residual = d - roots.target
    return roots.x - deformer.matvec(roots.jac_inv, residual), residual.detach().norm(dim=-1)


def row_logits(model, x: torch.Tensor, subject: torch.Tensor, betas: torch.Tensor, volume: torch.Tensor) -> torch.Tensor:
    """Canonical occupancy logits (M,) of rows x (M, 3) of subjects (M,) with betas (B, 6), volumes (B, C, D, H, W)."""
    out = x.new_zeros(len(x))
    for s, rows in deformer.per_subject(subject):
        logit, _ = model.occupancy_logits(x[rows][None], betas[s:s + 1], volume[s:s + 1])
        out = out.index_put((rows,), logit[0])
    return out


def point_logits(model, roots: TrackedRoots, x: torch.Tensor, keep: torch.Tensor, betas: torch.Tensor,
                 volume: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """(B, N) posed logits: the max over each point's kept roots (``invalid_logit`` where none).

    x: (M, 3) roots; keep: (M,) bool; shape: (B, N, K) of the search.
    """
    b, n, k = shape
    flat = (roots.subject * n + roots.point) * k + roots.candidate
    rows = keep.nonzero(as_tuple=True)[0]
    logits = x.new_full((b * n * k,), model.config.invalid_logit)
    logits = logits.index_put((flat[rows],), row_logits(model, x[rows], roots.subject[rows], betas, volume))
    return logits.reshape(b, n, k).max(-1).values


def data_loss(logits: torch.Tensor, labels: torch.Tensor, invalid: float) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) mean BCE over the points with a root, and (B,) the share of such points. logits: (B, N); labels: (N,)."""
    found = logits > invalid
    bce = F.binary_cross_entropy_with_logits(logits, labels.expand_as(logits), reduction="none")
    count = found.sum(1).clamp_min(1)
    return (bce * found).sum(1) / count, found.float().mean(1)


# --------------------------------------------------------------------------------------
# Candidates
# --------------------------------------------------------------------------------------


MEAN_LABEL = "prior mean"  # the start candidate at the prior's mean
# ours: codes per generator call when ranking (oneDNN's batched convolutions: 18 ms a code at 8 against 29 ms one
# at a time, cpu-small, 1 thread)
RANK_BATCH = 8


@torch.no_grad()
def rank_codes(model, codes: torch.Tensor, x: torch.Tensor, labels: torch.Tensor, transforms: torch.Tensor,
               betas: torch.Tensor, search_code: torch.Tensor) -> torch.Tensor:
    """(C,) data loss of each code (C, Z) at one pose: roots searched once with ``search_code`` (1, Z).

    x: (1, N, 3) posed points; labels: (N,); transforms: (1, J, 4, 4); betas: (1, 6).
    """
    roots = search(model, x, transforms, betas, search_code)
    n, k = x.shape[1], model.init_bones.numel()
    keep = torch.ones(len(roots.x), dtype=torch.bool)
    out = []
    for start in range(0, len(codes), RANK_BATCH):
        volumes = model.features(codes[start:start + RANK_BATCH])
        for volume in volumes.split(1):
            logits = point_logits(model, roots, roots.x, keep, betas, volume, (1, n, k))
            out.append(data_loss(logits, labels, model.config.invalid_logit)[0][0])
    return torch.stack(out)


def start_candidates(modelfile, model, x: torch.Tensor, labels: torch.Tensor, transforms: torch.Tensor,
                     betas: torch.Tensor, config: LatentFitConfig) -> tuple[torch.Tensor, list[str]]:
    """The prior mean and the ``config.nearest_codes`` training codes of lowest loss on the points x (1, N, 3)
    (a random draw): eps (B, K) and labels. Past ``pre_score_keep`` codes, a first ranking on the first
    ``pre_score_points`` points keeps that many for the ranking on all N."""
    prior = tensor_prior(modelfile, x.device)
    mean = prior["mean"][None]
    codes = modelfile.train_latents["z_shape"].to(x.device)
    names = [MEAN_LABEL]
    eps = [torch.zeros(1, prior["scale"].numel(), device=x.device)]
    if config.nearest_codes > 0 and prior["scale"].numel() > 0:
        pool = torch.arange(len(codes), device=x.device)
        if len(codes) > config.pre_score_keep:
            m = config.pre_score_points
            first = rank_codes(model, codes, x[:, :m], labels[:m], transforms, betas, mean)
            pool = torch.argsort(first)[:config.pre_score_keep]
        losses = rank_codes(model, codes[pool], x, labels, transforms, betas, mean)
        for i in pool[torch.argsort(losses)[:config.nearest_codes]].tolist():
            eps.append(eps_from_code(prior, codes[i:i + 1]))
            names.append(f"training code {i} ({modelfile.train_ids[i]})")
    return torch.cat(eps), names


def tensor_prior(modelfile, device, code: str = "z_shape") -> dict:
    """The model file's PCA prior of ``code`` (z_shape or z_detail) as float32 tensors on ``device``."""
    p = modelfile.prior("pca")[code]
    return {k: torch.as_tensor(p[k], dtype=torch.float32, device=device) for k in ("mean", "basis", "scale")}


# --------------------------------------------------------------------------------------
# The fit
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class Context:
    """What every step of a fit shares: the model, the body, the prior (mean (Z,), basis (K, Z), scale (K,)),
    the registration's betas0 (1, 6) and rotvec0 (1, J, 3), and the rest joints linear in betas around
    each round's start (:meth:`linearise`): lin_betas (B, 6), joints0 (B, J, 3), djoints (B, 6, J, 3)."""

    model: torch.nn.Module
    body: BodyModel
    prior: dict
    betas0: torch.Tensor
    rotvec0: torch.Tensor
    config: LatentFitConfig
    lin_betas: torch.Tensor | None = None
    joints0: torch.Tensor | None = None
    djoints: torch.Tensor | None = None
    core: torch.Tensor | None = None  # (1, C, 3) canonical points inside the body (:func:`body_core`)
    betas_low: float | torch.Tensor = 0.0  # (6,) or a number: the betas are kept within [betas_low, betas_high]
    betas_high: float | torch.Tensor = 1.0

    def linearise(self, betas: torch.Tensor) -> None:
        """Re-take the rest joints' linearisation at betas (B, 6) (Anny's exact joints there)."""
        from gdna_cli.fit.register import linearise_unique

        lin = linearise_unique(self.body, betas.detach().cpu(), self.config.betas_fd_step)
        device = betas.device
        self.lin_betas = betas.detach().clone()
        self.joints0, self.djoints = lin.joints0.contiguous().to(device), lin.djoints.contiguous().to(device)

    def joints(self, betas: torch.Tensor) -> torch.Tensor:
        """Rest joints (B, J, 3) of betas (B, 6)."""
        return self.joints0 + torch.einsum("bk,bkjc->bjc", betas - self.lin_betas, self.djoints)

    def transforms(self, state: LatentState) -> torch.Tensor:
        return canonical_to_posed_root(self.body, self.joints(state.betas), state.root(), state.pose, state.transl)

    def code(self, state: LatentState) -> torch.Tensor:
        return code_from_eps(self.prior, state.eps, state.off if self.config.off_span_sd > 0 else None)

    def regularisers(self, state: LatentState) -> torch.Tensor:
        """(B,) the code's Mahalanobis term, the pose and betas terms, weighted."""
        c = self.config
        mahalanobis = (state.eps ** 2).sum(1)
        if c.off_span_sd > 0:
            mahalanobis = mahalanobis + (off_span(self.prior, state.off) ** 2).sum(1) / c.off_span_sd ** 2
        return (c.weight_prior * mahalanobis
                + c.weight_pose * ((state.pose[:, 1:] - self.rotvec0[:, 1:]) ** 2).sum((1, 2))
                + c.weight_betas * ((state.betas - self.betas0) ** 2).sum(1))


@dataclasses.dataclass
class Probes:
    """Canonical probe points (B, P, 3) of each candidate and their labels (B, P) (mask (B, P): labelled)."""

    x: torch.Tensor
    labels: torch.Tensor
    mask: torch.Tensor


def probe_lattice(model, spacing: float) -> torch.Tensor:
    """(G, 3) nodes of a lattice of ``spacing`` (m) over the model's canonical box."""
    lo, hi = model.box_min, model.box_max
    axes = [torch.arange(float(lo[i]), float(hi[i]) + 1e-9, spacing, device=lo.device) for i in range(3)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


@torch.no_grad()
def draw_probes(ctx: Context, state: LatentState, lattice: torch.Tensor, space: Callable[[np.ndarray], np.ndarray],
                gen: torch.Generator) -> Probes:
    """Probes of every candidate: lattice nodes (G, 3) inside or near its canonical surface, jittered within
    their cells, posed by its skinning at its pose and labelled by ``space`` (posed points (P, 3) -> (P,),
    NaN: no label)."""
    c, model = ctx.config, ctx.model
    z = ctx.code(state)
    volume = model.features(z)
    b, p = len(z), c.probe_points
    xs = []
    for i in range(b):
        logits = torch.cat([model.occupancy_logits(lattice[s:s + PROBE_CHUNK][None], state.betas[i:i + 1],
                                                   volume[i:i + 1])[0][0] for s in range(0, len(lattice), PROBE_CHUNK)])
        near = lattice[logits >= c.probe_min_logit]
        near = lattice if len(near) == 0 else near
        pick = torch.randint(len(near), (p,), generator=gen).to(near.device)
        jitter = (torch.rand(p, 3, generator=gen).to(near.device) - 0.5) * c.probe_spacing
        xs.append(near[pick] + jitter)
    x = torch.stack(xs)  # (B, P, 3)
    subject = torch.arange(b, device=x.device).repeat_interleave(p)
    rows = x.reshape(-1, 3)
    w = model.weights_fn(state.betas, z)(rows, subject)
    posed = deformer.apply_affine(deformer.blend_rows(w, ctx.transforms(state), subject), rows)
    labels = torch.as_tensor(space(posed.cpu().double().numpy()), dtype=torch.float32, device=x.device).reshape(b, p)
    mask = torch.isfinite(labels)
    return Probes(x, torch.where(mask, labels, torch.zeros_like(labels)), mask)


# Canonical lattice nodes per occupancy call when drawing probes.
PROBE_CHUNK = 32768


@torch.no_grad()
def body_core(body: BodyModel, betas: torch.Tensor, per_bone: int, min_depth: float) -> torch.Tensor:
    """(1, C, 3) canonical points on the bones of the body of betas (1, 6) at least min_depth (m) from its
    canonical vertices: inside the naked body, so inside any clothed person of that body."""
    points, _ = body.canonical_bone_samples(betas, per_bone)
    skin = body.canonical_vertices(betas)
    depth = torch.cdist(points[0], skin[0]).min(1).values
    return points[:, depth >= min_depth]


def core_loss(model, core: torch.Tensor, betas: torch.Tensor, volume: torch.Tensor) -> torch.Tensor:
    """(B,) mean BCE of the canonical occupancy at the body's core points (1, C, 3) against "inside"."""
    logits, _ = model.occupancy_logits(core.expand(len(volume), -1, -1), betas, volume)
    return F.binary_cross_entropy_with_logits(logits, torch.ones_like(logits), reduction="none").mean(1)


def probe_loss(model, probes: Probes, betas: torch.Tensor, volume: torch.Tensor) -> torch.Tensor:
    """(B,) mean BCE of the canonical occupancy at the labelled probes."""
    logits, _ = model.occupancy_logits(probes.x, betas, volume)
    bce = F.binary_cross_entropy_with_logits(logits, probes.labels, reduction="none")
    return (bce * probes.mask).sum(1) / probes.mask.sum(1).clamp_min(1)


def step_losses(ctx: Context, state: LatentState, roots: TrackedRoots, labels: torch.Tensor, shape: tuple[int, int, int],
                probes: Probes | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B,) total and data losses, the tracked roots (M, 3) and (B,) the share of points with a root.

    labels: (N,); shape: (B, N, K) of the round's search; probes: the round's probes or None. The data
    loss is the near-surface BCE plus ``weight_probe`` x the probes' BCE and ``weight_core`` x the body
    core's (``ctx.core``).
    """
    model = ctx.model
    transforms = ctx.transforms(state)
    z = ctx.code(state)
    new_x, residual = track(model, roots, transforms, state.betas, z)
    keep = residual < ctx.config.track_tolerance
    vol = model.features(z)
    logits = point_logits(model, roots, new_x, keep, state.betas, vol, shape)
    data, found = data_loss(logits, labels, model.config.invalid_logit)
    if probes is not None:
        data = data + ctx.config.weight_probe * probe_loss(model, probes, state.betas, vol)
    if ctx.core is not None and ctx.core.shape[1]:
        data = data + ctx.config.weight_core * core_loss(model, ctx.core, state.betas, vol)
    return data + ctx.regularisers(state), data, new_x, found


@dataclasses.dataclass
class RoundBest:
    """Each candidate's lowest objective of a round and a copy of its state there.

    The state is a list of (tensor, owner): a tensor of rows and the candidate (B,) index of each row, or
    None when the rows are the candidates themselves.
    """

    total: torch.Tensor  # (B,)
    tensors: list[torch.Tensor]  # copies of the state tensors

    @staticmethod
    def keep(best: RoundBest | None, total: torch.Tensor,
             state: list[tuple[torch.Tensor, torch.Tensor | None]]) -> RoundBest:
        """The best so far after seeing ``total`` (B,) at the current state."""
        with torch.no_grad():
            if best is None:
                return RoundBest(total.clone(), [t.detach().clone() for t, _ in state])
            better = total < best.total
            for kept, (now, owner) in zip(best.tensors, state):
                rows = better if owner is None else better[owner]
                kept[rows] = now.detach()[rows]
            best.total = torch.where(better, total, best.total)
            return best

    def restore(self, total: torch.Tensor, state: list[tuple[torch.Tensor, torch.Tensor | None]]) -> None:
        """Put back the kept state of the candidates whose ``total`` is worse than their best (in place)."""
        worse = total > self.total
        for kept, (now, owner) in zip(self.tensors, state):
            rows = worse if owner is None else worse[owner]
            now[rows] = kept[rows]


def drop_nonfinite_grads(params: list[torch.Tensor]) -> None:
    """Zero the non-finite entries of the parameters' gradients (in place), so one step cannot make them NaN.

    A finite loss can still have a non-finite gradient: in the fit of held-out 4321 s0006_p00 from the prior mean
    one step made every parameter of the candidate NaN, and the fit failed.
    """
    for p in params:
        if p.grad is not None:
            torch.nan_to_num_(p.grad, nan=0.0, posinf=0.0, neginf=0.0)


def run_round(ctx: Context, state: LatentState, x: torch.Tensor, labels: torch.Tensor, lr_scale: float,
              steps: int, probes: Probes | None = None) -> tuple[dict, torch.Tensor]:
    """One correspondence search and ``steps`` tracked Adam steps of every candidate.

    x: (B, N, 3) posed points; labels: (N,); probes: the round's probes or None. Returns the round's
    record and (B,) its final total losses.
    """
    c = ctx.config
    groups = [(state.eps, c.lr_latent), (state.betas, c.lr_betas), (state.pose, c.lr_pose), (state.delta, c.lr_rot),
              (state.transl, c.lr_transl)]
    if c.off_span_sd > 0:
        groups.append((state.off, c.lr_off_span))
    with torch.no_grad():
        roots = search(ctx.model, x, ctx.transforms(state), state.betas, ctx.code(state))
    shape = (x.shape[0], x.shape[1], ctx.model.init_bones.numel())
    for p, _ in groups:
        p.requires_grad_(True)
    opt = torch.optim.Adam([{"params": [p], "lr": lr * lr_scale} for p, lr in groups])
    first = None
    best: RoundBest | None = None
    for _ in range(steps):
        opt.zero_grad()
        total, data, new_x, _ = step_losses(ctx, state, roots, labels, shape, probes)
        if first is None:
            first = (total.detach().clone(), data.detach().clone())
        best = RoundBest.keep(best, total.detach(), [(p, None) for p, _ in groups] + [(roots.x, roots.subject)])
        total.sum().backward()
        drop_nonfinite_grads([p for p, _ in groups])
        opt.step()
        with torch.no_grad():
            state.betas.clamp_(ctx.betas_low, ctx.betas_high)
            bound_code(state.eps, c.max_code_sd)
        roots.x = torch.where(torch.isfinite(new_x).all(-1, keepdim=True), new_x.detach(), roots.x)
    for p, _ in groups:
        p.requires_grad_(False)
    with torch.no_grad():
        total, data, _, found = step_losses(ctx, state, roots, labels, shape, probes)
        if best is not None and bool((total > best.total).any()):  # Adam overshot: back to the best state seen
            best.restore(total, [(p, None) for p, _ in groups] + [(roots.x, roots.subject)])
            total, data, _, found = step_losses(ctx, state, roots, labels, shape, probes)
    record = {"labels": list(state.labels), "loss_start": first[0].tolist(), "loss": total.tolist(),
              "data_start": first[1].tolist(), "data": data.tolist(), "found": found.tolist()}
    return record, total


def fit_latent(modelfile, body: BodyModel, points: np.ndarray, labels: np.ndarray, betas: np.ndarray,
               rotvec: np.ndarray, transl: np.ndarray, config: LatentFitConfig = LatentFitConfig(),
               progress: Callable[[int, int, float], None] | None = None,
               space: Callable[[np.ndarray], np.ndarray] | None = None,
               betas_range: tuple[np.ndarray, np.ndarray] | None = None) -> LatentFit:
    """Fit code, betas, pose and transform to labelled points (P, 3) / labels (P,) in the normalised frame.

    betas (6,), rotvec (J, 3) with the root, transl (3,): the registration's, in the same frame.
    ``betas_range`` (low, high), each (6,): the betas stay within it (None: Anny's whole range, 0 to 1).
    ``progress(round, rounds, loss)`` after every round. ``space``: labels of posed points away from the
    scan (:class:`gdna_cli.fit.targets.SpaceLabels`) for the probe term (None, or ``config.probe_points``
    0: no probes). Runs on the model's device.
    """
    start = time.perf_counter()
    model = modelfile.model
    device = model.box_min.device
    gen = torch.Generator().manual_seed(config.seed)
    pool = torch.as_tensor(points, dtype=torch.float32, device=device)
    pool_labels = torch.as_tensor(labels, dtype=torch.float32, device=device)
    betas0 = torch.as_tensor(betas, dtype=torch.float32, device=device)[None]
    rotvec0 = torch.as_tensor(rotvec, dtype=torch.float32, device=device)[None]
    transl0 = torch.as_tensor(transl, dtype=torch.float32, device=device)[None]
    ctx = Context(model, body, tensor_prior(modelfile, device), betas0, rotvec0, config)
    if betas_range is not None:
        ctx.betas_low, ctx.betas_high = (torch.as_tensor(np.asarray(b), dtype=torch.float32, device=device)
                                         for b in betas_range)
    ctx.linearise(betas0)
    if config.weight_core > 0 and config.core_per_bone > 0:
        ctx.core = body_core(body, betas0.cpu(), config.core_per_bone, config.core_min_depth).to(device)
    pick = torch.randperm(len(pool), generator=gen)[: config.score_points].to(device)
    t0 = canonical_to_posed(body, ctx.joints(betas0), rotvec0, transl0)
    eps, names = start_candidates(modelfile, model, pool[pick][None], pool_labels[pick], t0, betas0, config)
    bound_code(eps, config.max_code_sd)
    n = len(eps)
    state = LatentState(eps=eps, off=torch.zeros(n, ctx.prior["mean"].numel(), device=device),
                        betas=betas0.expand(n, -1).clone(), pose=rotvec0.expand(n, -1, -1).clone(),
                        rot0=rotvec_to_matrix(rotvec0[:, 0]).expand(n, -1, -1).clone(),
                        delta=torch.zeros(n, 3, device=device), transl=transl0.expand(n, -1).clone(), labels=names)
    history: list[dict] = []
    lattice = probe_lattice(model, config.probe_spacing) if space is not None and config.probe_points > 0 else None
    for r in range(config.rounds):
        pick = torch.randperm(len(pool), generator=gen)[: config.points_per_round].to(device)
        x = pool[pick][None].expand(len(state.labels), -1, -1).contiguous()
        ctx.linearise(state.betas)
        probes = None if lattice is None else draw_probes(ctx, state, lattice, space, gen)
        steps = config.candidate_steps if len(state.labels) > 1 else config.steps_per_round
        record, total = run_round(ctx, state, x, pool_labels[pick], config.lr_decay ** r, steps, probes)
        if probes is not None:
            record["probes_labelled"] = probes.mask.float().mean(1).tolist()
        history.append({"round": r, **record})
        if progress is not None:
            progress(r + 1, config.rounds, float(total.min()))
        if r + 1 == config.prune_round and len(state.labels) > 1:
            state = state.select([int(torch.argmin(total))])
            total = total[int(torch.argmin(total))][None]
    best = int(torch.argmin(total))
    with torch.no_grad():
        z = ctx.code(state)[best]
        rv = state.rotvec()[best]
        dims = state.eps.shape[1]
        code_sd = float((state.eps[best] ** 2).sum() / dims) ** 0.5 if dims else 0.0
    return LatentFit(z_shape=z.cpu().numpy(), betas=state.betas[best].detach().cpu().numpy(),
                     rotvec=rv.cpu().numpy(), transl=state.transl[best].detach().cpu().numpy(),
                     loss=float(total[best]), label=state.labels[best], code_sd=code_sd, history=history,
                     seconds=time.perf_counter() - start)

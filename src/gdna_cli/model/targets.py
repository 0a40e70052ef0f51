"""Training targets derived from the body model, per training scan (no network involved).

- canonical bone transforms (rest -> canonical pose) of each scan's body;
- bone points and joint points with their weights (the reference's first-epoch auxiliaries);
- shaped and neutral canonical body vertices (the body-size warp loss);
- a volumetric skinning prior (ours): points around the canonical body with the body model's
  weights at their closest body point, or diffused into space (``PriorSampling.spread``). Loose
  clothes and hair lie off the body, where the reference's skinning field is unconstrained at
  first; the prior gives the field the body's weights there, so the first correspondences are
  meaningful.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from gdna_cli.config import PriorSampling
from gdna_cli.geometry import barycentric, inside, signed_distance, vertex_areas, vertex_normals


@dataclasses.dataclass
class BodyTargets:
    """Per scan (S scans): canonical transforms (S, J, 4, 4), bone points (S, P, 3), joint points
    (S, Q, 3) with weights (Q, J), shaped and neutral canonical body vertices (S, V, 3) / (V, 3),
    the body's weights (V, J), prior points (S, R, 3) with their weights (S, R, J), and points around
    the canonical body (S, R, 3) labelled inside/outside the naked body (S, R)."""

    canonical: torch.Tensor
    bone_points: torch.Tensor
    joint_points: torch.Tensor
    joint_weights: torch.Tensor
    body_vertices: torch.Tensor
    neutral_vertices: torch.Tensor
    body_weights: torch.Tensor
    prior_points: torch.Tensor
    prior_weights: torch.Tensor
    occupancy_points: torch.Tensor  # (S, R, 3) around the canonical body
    occupancy_labels: torch.Tensor  # (S, R) 1 inside the naked canonical body

    def to(self, device: torch.device | str) -> BodyTargets:
        return BodyTargets(**{f.name: getattr(self, f.name).to(device) for f in dataclasses.fields(self)})


def diffused_weights(vertices: np.ndarray, weights: np.ndarray, points: np.ndarray, distance: np.ndarray,
                     spread: float, spread_min: float, neighbours: int = 128) -> np.ndarray:
    """The vertex weights averaged around each point, wider the farther it lies. (N, 3) -> (N, J).

    Vertex i of the point's ``neighbours`` closest counts with exp(-(d_i^2 - d_min^2) / (2 sigma^2)),
    sigma = spread_min + spread * d, where d (N,) is the point's distance to the body and d_min its
    distance to the closest vertex: between the legs that is a blend of both. The vertices (V, 3) with
    weights (V, J) should each stand for the same area of the surface.
    """
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    k = min(neighbours, len(vertices))
    dist, idx = cKDTree(vertices).query(points, k=k)
    dist, idx = dist.reshape(len(points), k), idx.reshape(len(points), k)
    sigma = spread_min + spread * distance[:, None]
    logits = -(dist ** 2 - dist[:, :1] ** 2) / (2.0 * sigma ** 2)
    share = np.exp(logits - logits.max(1, keepdims=True))
    share /= share.sum(1, keepdims=True)
    rows = np.repeat(np.arange(len(points)), k)
    return sp.csr_matrix((share.ravel(), (rows, idx.ravel())), shape=(len(points), len(vertices))) @ weights


def prior_weights(vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, points: np.ndarray,
                  sampling: PriorSampling, rng: np.random.Generator) -> np.ndarray:
    """The prior's weights (N, J) at points (N, 3) around one canonical body (V, 3).

    Closest body point at ``spread`` 0. Otherwise, from ``spread_blend`` off the body on, the weights
    diffused over the ``spread_neighbours`` nearest of ``spread_vertices`` vertices drawn by area, and a
    linear blend of the two between ``spread_blend`` and twice that, so nothing jumps.
    """
    dist, face, closest = signed_distance(vertices, faces, points)
    tri = faces[face]
    bary = barycentric(closest, vertices[tri[:, 0]], vertices[tri[:, 1]], vertices[tri[:, 2]])
    near = (weights[tri] * bary[..., None]).sum(1)
    if sampling.spread <= 0:
        return near
    d = np.abs(dist)
    t = np.clip(d / sampling.spread_blend - 1.0, 0.0, 1.0)[:, None]
    far = np.flatnonzero(t[:, 0] > 0)
    if len(far):
        area = vertex_areas(vertices, faces)
        pick = rng.choice(len(vertices), min(sampling.spread_vertices, len(vertices)), replace=False, p=area / area.sum())
        spread = diffused_weights(vertices[pick], weights[pick], points[far], d[far], sampling.spread, sampling.spread_min,
                                  sampling.spread_neighbours)
        near[far] = (1.0 - t[far]) * near[far] + t[far] * spread
    return near


def skinning_prior(
    vertices: torch.Tensor, faces: torch.Tensor, weights: torch.Tensor, sampling: PriorSampling, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Points around each canonical body and the body's weights there.

    vertices: (S, V, 3) canonical bodies; faces: (F, 3); weights: (V, J) -> (S, R, 3), (S, R, J).
    """
    rng = np.random.default_rng([seed, 4243])
    verts = vertices.numpy().astype(np.float64)
    f, w = faces.numpy(), weights.numpy().astype(np.float64)
    pts, wts = [], []
    for s in range(len(verts)):
        normals = vertex_normals(verts[s], f)
        pick = rng.integers(0, verts.shape[1], sampling.count)
        offset = rng.uniform(-sampling.inside, sampling.outside, (sampling.count, 1))
        x = verts[s, pick] + offset * normals[pick] + rng.normal(0.0, sampling.jitter, (sampling.count, 3))
        pts.append(x)
        wts.append(prior_weights(verts[s], f, w, x, sampling, rng))
    return torch.from_numpy(np.stack(pts)).float(), torch.from_numpy(np.stack(wts)).float()


def body_occupancy_samples(
    vertices: torch.Tensor, faces: torch.Tensor, sampling: PriorSampling, seed: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Points near each canonical body surface and whether they are inside it. (S, V, 3) -> (S, R, 3), (S, R)."""
    rng = np.random.default_rng([seed, 4271])
    verts = vertices.numpy().astype(np.float64)
    f = faces.numpy()
    pts, labels = [], []
    for s in range(len(verts)):
        pick = rng.integers(0, verts.shape[1], sampling.occupancy_count)
        x = verts[s, pick] + rng.normal(0.0, sampling.occupancy_sigma, (sampling.occupancy_count, 3))
        pts.append(x)
        labels.append(inside(verts[s], f, x))
    return torch.from_numpy(np.stack(pts)).float(), torch.from_numpy(np.stack(labels)).float()


def body_targets(body, betas: torch.Tensor, per_bone: int, prior: PriorSampling | None = None, seed: int = 0) -> BodyTargets:
    """All body-derived targets for scans with these betas (S, 6)."""
    with torch.no_grad():
        rest = body.rest(betas)
        canonical = body.canonical_transforms(rest.joints)
        bone_points, _ = body.canonical_bone_samples(betas, per_bone)
        joint_points, joint_weights = body.canonical_joint_targets(betas)
        verts = body.canonical_vertices(betas)
        neutral = body.canonical_vertices(body.neutral_betas())
        prior = prior or PriorSampling(count=0, occupancy_count=0)
        if prior.count > 0:
            prior_points, prior_weights = skinning_prior(verts, body.faces, body.skinning_weights, prior, seed)
        else:
            prior_points = verts.new_zeros(len(betas), 0, 3)
            prior_weights = verts.new_zeros(len(betas), 0, body.num_bones)
        if prior.occupancy_count > 0:
            occ_points, occ_labels = body_occupancy_samples(verts, body.faces, prior, seed)
        else:
            occ_points, occ_labels = verts.new_zeros(len(betas), 0, 3), verts.new_zeros(len(betas), 0)
    return BodyTargets(canonical, bone_points, joint_points, joint_weights, verts, neutral[0], body.skinning_weights,
                       prior_points, prior_weights, occ_points, occ_labels)

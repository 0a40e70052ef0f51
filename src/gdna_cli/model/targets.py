"""Training targets derived from the body model, per training scan (no network involved).

- canonical bone transforms (rest -> canonical pose) of each scan's body;
- bone points and joint points with their weights (the reference's first-epoch auxiliaries);
- shaped and neutral canonical body vertices (the body-size warp loss);
- a volumetric skinning prior (ours): points around the canonical body with the body model's
  weights at their closest body point. Loose clothes and hair lie off the body, where the
  reference's skinning field is unconstrained at first; the prior gives the field the body's
  weights there, so the first correspondences are meaningful.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from gdna_cli.config import PriorSampling
from gdna_cli.geometry import barycentric, inside, signed_distance, vertex_normals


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


def closest_point_weights(vertices: np.ndarray, faces: np.ndarray, weights: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The body's skinning weights at the closest body point of each point. (N, 3) -> (N, J)."""
    _, face, closest = signed_distance(vertices, faces, points)
    tri = faces[face]
    bary = barycentric(closest, vertices[tri[:, 0]], vertices[tri[:, 1]], vertices[tri[:, 2]])
    return (weights[tri] * bary[..., None]).sum(1)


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
        wts.append(closest_point_weights(verts[s], f, w, x))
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

"""Canonical points labelled by the scans at their forward-skinned images (ours; config.CanonicalSampling).

The posed occupancy loss supervises canonical space only at the roots the search finds, and of a posed point's
several roots only the one that wins the max. Canonical regions that no root reaches, or that always lose, are
unconstrained, and the canonical mesh shows it: hollow skirts in thin sheets, shards between the legs. Here canonical
points are drawn around each scan's canonical body, posed forward with the learned weights (as ``gdna repose`` poses
a mesh), and labelled by the scan there:

- outside the scan: the point must be empty in canonical space, whatever the roots say;
- inside the scan: the point may be filled. Where forward skinning folds, several canonical points pose to one
  posed point, and a label inside would fill all of them (ghost limbs), so inside labels count only within
  ``inside_reach`` of the canonical body.

The scan's inside/outside at a point is a vote of its nearest cached surface points: inside when most see the point
behind their normal.

B scans in a batch, M canonical points per scan.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from gdna_cli.config import CanonicalSampling


class SurfaceVote:
    """Inside/outside of posed points by the scans' cached surface points and normals, one k-d tree per scan (lazy).

    surfaces: per training scan, a callable returning (points (P, 3), normals (P, 3)) float arrays.
    """

    def __init__(self, surfaces: list, config: CanonicalSampling):
        self.surfaces = surfaces
        self.config = config
        self._trees: dict[int, tuple] = {}

    def _tree(self, scan: int):
        if scan not in self._trees:
            from scipy.spatial import cKDTree

            points, normals = self.surfaces[scan]()
            n = self.config.surface_points
            points, normals = np.asarray(points[:n], np.float64), np.asarray(normals[:n], np.float64)
            self._trees[scan] = (cKDTree(points), points, normals)
        return self._trees[scan]

    def inside(self, scans: list[int], points: np.ndarray) -> np.ndarray:
        """points: (B, M, 3) posed, of scans ``scans`` (B,) -> (B, M) bool."""
        out = np.zeros(points.shape[:2], bool)
        k = self.config.neighbours
        for row, scan in enumerate(scans):
            tree, surface, normals = self._tree(scan)
            _, near = tree.query(points[row], k)
            near = near.reshape(len(points[row]), k)
            behind = ((points[row][:, None] - surface[near]) * normals[near]).sum(-1) < 0  # (M, k)
            out[row] = behind.mean(-1) > 0.5
        return out


def surfaces_of(dataset) -> list:
    """Per scan of a ScanDataset, a callable that reads its cached surface points and normals (memory-mapped)."""
    from gdna_cli.data.cache import npz_views

    def reader(path):
        def read():
            arrays = npz_views(path)
            return arrays["surface_points"], arrays["surface_normals"]

        return read

    return [reader(dataset.cache_paths[e.id]) for e in dataset.entries]


def canonical_samples(body_vertices: torch.Tensor, box_min: torch.Tensor, box_max: torch.Tensor,
                      config: CanonicalSampling, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Canonical points around each scan's canonical body, and each one's distance from the body vertex it came from
    (an upper bound on its distance from the body; inf for the uniform points).

    body_vertices: (B, V, 3) -> points (B, M, 3) clamped to the box, distance (B, M).
    """
    b, v, _ = body_vertices.shape
    m = config.count
    uniform = int(round(m * config.uniform_fraction))
    near = m - uniform
    pick = torch.randint(v, (b, near), generator=generator)
    offset = torch.randn((b, near, 3), generator=generator) * config.body_sigma
    seeds = torch.gather(body_vertices, 1, pick.to(body_vertices.device)[..., None].expand(-1, -1, 3))
    around = seeds + offset.to(body_vertices)
    box = torch.rand((b, uniform, 3), generator=generator).to(body_vertices) * (box_max - box_min) + box_min
    points = torch.minimum(torch.maximum(torch.cat([around, box], 1), box_min), box_max)
    distance = torch.cat([offset.norm(dim=-1).to(body_vertices), torch.full((b, uniform), torch.inf).to(body_vertices)], 1)
    return points, distance


def pullback_loss(core, index: torch.Tensor, betas: torch.Tensor, z: torch.Tensor, volume: torch.Tensor,
                  transforms: torch.Tensor, body_vertices: torch.Tensor, vote: SurfaceVote, config: CanonicalSampling,
                  generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """BCE of the canonical occupancy at labelled canonical points; and the share of them labelled inside.

    index: (B,); betas: (B, 6); z: (B, Z); volume: (B, C, D, H, W); transforms: (B, J, 4, 4) canonical -> posed;
    body_vertices: (B, V, 3) the scans' shaped canonical bodies -> (), ().
    """
    from gdna_cli.model.deformer import skin_points

    x, distance = canonical_samples(body_vertices, core.box_min, core.box_max, config, generator)
    with torch.no_grad():
        posed = skin_points(x, core.skinning_weights(x, betas, z), transforms)
    inside = torch.from_numpy(vote.inside(index.tolist(), posed.cpu().numpy())).to(x.device)
    used = ~inside | (distance <= config.inside_reach)
    logits, _ = core.occupancy_logits(x, betas, volume)
    target = inside.to(logits.dtype)
    if not used.any():  # every point inside and beyond the reach (a degenerate config): nothing to learn
        return logits.sum() * 0.0, target.new_zeros(())
    return F.binary_cross_entropy_with_logits(logits[used], target[used]), target[used].mean()

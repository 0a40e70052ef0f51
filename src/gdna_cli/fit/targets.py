"""What the fitted model's occupancy must explain: labelled points around a scan (pure numpy).

Two kinds of scan, two kinds of label (in the normalised frame: metres, Z up, facing -Y):

- **closed meshes** (every edge shared by two faces, up to ``LatentFitConfig.max_open_edges``):
  points near the surface (surface samples plus Gaussian offsets) and points in the scan's box,
  labelled inside (1) or outside (0) by generalised winding numbers, as the training caches are;
- **open meshes and point clouds**: the surface samples themselves at occupancy 0.5 (logit 0),
  free-space samples along the outward normal (outside, 0) and samples slightly inside (1). A
  sample along the normal is dropped when it lies nearer to another part of the scan than to its
  own surface point (an arm next to the torso). Normals are the faces' (meshes) or the principal
  direction of least spread of the nearest neighbours (point clouds), flipped wherever they
  oppose the normal of the nearest vertex of the registered body, so inconsistent windings and
  unoriented points get the same outward side.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from gdna_cli.geometry import face_cross_products, sample_surface, unit_rows, vertex_normals


@dataclasses.dataclass
class LabelledPoints:
    """points: (N, 3) normalised frame; labels: (N,) occupancy targets in [0, 1]; kind: "closed" or "open"."""

    points: np.ndarray
    labels: np.ndarray
    kind: str


def open_edge_fraction(faces: np.ndarray) -> float:
    """Share of a mesh's undirected edges that are not shared by exactly two faces. faces: (F, 3)."""
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return float((counts != 2).sum() / max(len(counts), 1))


def is_closed(faces: np.ndarray | None, config) -> bool:
    """Whether a scan gets winding-number labels: a mesh with at most ``config.max_open_edges`` open edges."""
    return faces is not None and open_edge_fraction(faces) <= config.max_open_edges


def closed_targets(vertices: np.ndarray, faces: np.ndarray, surface: np.ndarray, near_sigmas: tuple[float, ...],
                   box_count: int, box_padding: float, rng: np.random.Generator) -> LabelledPoints:
    """Winding-number labels at surface samples (S, 3) offset by N(0, sigma) per axis, one sigma each
    in turn, plus ``box_count`` points uniform in the samples' box grown by ``box_padding`` (m).

    vertices (V, 3), faces (F, 3): the closed scan mesh in the same frame. -> LabelledPoints (S + box_count).
    """
    from gdna_cli.geometry import winding_numbers

    sigma = np.asarray(near_sigmas, np.float64)[np.arange(len(surface)) % len(near_sigmas)]
    near = surface + rng.standard_normal(surface.shape) * sigma[:, None]
    lo, hi = surface.min(0) - box_padding, surface.max(0) + box_padding
    box = rng.uniform(lo, hi, (box_count, 3))
    pts = np.concatenate([near, box])
    labels = (winding_numbers(vertices, faces, pts) > 0.5).astype(np.float32)
    return LabelledPoints(pts, labels, "closed")


def point_cloud_normals(points: np.ndarray, neighbours: int) -> np.ndarray:
    """Unoriented unit normals (N, 3) of points (N, 3): the direction of least spread of each point's neighbours."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(points).query(points, k=min(neighbours, len(points)), workers=1)
    nb = points[idx] - points[idx].mean(1, keepdims=True)  # (N, k, 3)
    _, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    return vecs[:, :, 0]


def orient_outward(points: np.ndarray, normals: np.ndarray, body_vertices: np.ndarray, body_normals: np.ndarray
                   ) -> np.ndarray:
    """Normals (N, 3) at points (N, 3) flipped where they oppose the outward normal (Vb, 3) of the nearest
    body vertex (Vb, 3): clothes and skin face the way the body under them does."""
    from scipy.spatial import cKDTree

    _, nearest = cKDTree(body_vertices).query(points, workers=1)
    return np.where(((normals * body_normals[nearest]).sum(1) < 0)[:, None], -normals, normals)


def open_targets(surface: np.ndarray, normals: np.ndarray, outside_offsets: tuple[float, ...], inside_offset: float,
                 rng: np.random.Generator) -> LabelledPoints:
    """Surface samples (S, 3) at 0.5, samples along their outward unit normals (S, 3) at 0 (each of
    ``outside_offsets`` (m) in turn, scaled by a uniform factor in [0.5, 1]) and at 1 (``inside_offset``
    inside), less those nearer another part of the scan than their own sample. -> LabelledPoints."""
    from scipy.spatial import cKDTree

    n = len(surface)
    out_d = np.asarray(outside_offsets, np.float64)[np.arange(n) % len(outside_offsets)] * rng.uniform(0.5, 1.0, n)
    outside = surface + normals * out_d[:, None]
    inside = surface - normals * inside_offset
    tree = cKDTree(surface)
    keep_out = tree.query(outside, workers=1)[0] >= 0.5 * out_d
    keep_in = tree.query(inside, workers=1)[0] >= 0.5 * inside_offset
    pts = np.concatenate([surface, outside[keep_out], inside[keep_in]])
    labels = np.concatenate([np.full(n, 0.5), np.zeros(int(keep_out.sum())), np.ones(int(keep_in.sum()))])
    return LabelledPoints(pts, labels.astype(np.float32), "open")


def scan_targets(vertices: np.ndarray, faces: np.ndarray | None, body_vertices: np.ndarray, body_faces: np.ndarray,
                 config, rng: np.random.Generator) -> tuple[LabelledPoints, np.ndarray]:
    """The labelled points of a scan (normalised frame) and its surface samples (S, 3) used for them.

    vertices (V, 3), faces (F, 3) or None (a point cloud); body_vertices (Vb, 3), body_faces: the
    registered body in the same frame; config: a :class:`gdna_cli.fit.latent.LatentFitConfig`.
    """
    if faces is not None:
        surface, face, _ = sample_surface(vertices, faces, config.surface_samples, rng)
        if is_closed(faces, config):
            return (closed_targets(vertices, faces, surface, config.near_sigmas, config.box_samples,
                                   config.box_padding, rng), surface)
        normals = unit_rows(face_cross_products(vertices, faces)[face])
    else:
        pick = rng.choice(len(vertices), min(config.surface_samples, len(vertices)), replace=False)
        surface = vertices[pick]
        normals = point_cloud_normals(vertices, config.normal_neighbours)[pick]
    normals = orient_outward(surface, normals, body_vertices, vertex_normals(body_vertices, body_faces))
    return open_targets(surface, normals, config.outside_offsets, config.inside_offset, rng), surface


class SpaceLabels:
    """Inside/outside labels anywhere away from a scan's surface: what a probe of the model's own shape is
    compared with (:mod:`gdna_cli.fit.latent`, the probe term).

    A point within ``free_distance`` (m) of a surface sample gets no label (NaN: the near-surface
    labels cover it). Farther away, closed scans label by the scan's winding number (1 inside, 0
    outside); open scans and point clouds only label outside (0), where the point is also outside the
    registered body; elsewhere no label. Winding numbers come from a lattice of ``spacing`` (m) over
    the box, trilinear between nodes.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray | None, closed: bool, surface: np.ndarray,
                 body_vertices: np.ndarray, body_faces: np.ndarray, free_distance: float, spacing: float,
                 padding: float):
        from scipy.spatial import cKDTree

        from gdna_cli.geometry import winding_numbers

        self.closed = closed
        self.free_distance = free_distance
        self.tree = cKDTree(surface)
        self.lo = np.minimum(surface.min(0), body_vertices.min(0)) - padding
        hi = np.maximum(surface.max(0), body_vertices.max(0)) + padding
        self.spacing = spacing
        n = np.maximum(np.ceil((hi - self.lo) / spacing).astype(int) + 1, 2)
        axes = [self.lo[i] + spacing * np.arange(n[i]) for i in range(3)]
        nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        mesh_v, mesh_f = (vertices, faces) if closed else (body_vertices, body_faces)
        self.grid = np.clip(winding_numbers(mesh_v, mesh_f, nodes), 0.0, 1.0).reshape(tuple(n))

    def winding(self, points: np.ndarray) -> np.ndarray:
        """(P,) trilinear winding numbers at points (P, 3); 0 outside the lattice."""
        from scipy.ndimage import map_coordinates

        return map_coordinates(self.grid, ((points - self.lo) / self.spacing).T, order=1, mode="constant", cval=0.0)

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """(P,) labels in {0, 1} or NaN (no label) at points (P, 3)."""
        far = self.tree.query(points, workers=1)[0] > self.free_distance
        inside = self.winding(points) > 0.5
        if self.closed:
            return np.where(far, inside.astype(np.float64), np.nan)
        return np.where(far & ~inside, 0.0, np.nan)

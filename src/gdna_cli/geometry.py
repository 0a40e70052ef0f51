"""Mesh geometry helpers: face cross products, vertex areas and normals, area-uniform surface samples, barycentric
coordinates, inside/outside by generalised winding numbers (libigl), and the top-k skinning weights."""

from __future__ import annotations

import numpy as np

# A point is inside where the winding number exceeds one half: robust to holes and to
# several overlapping components (Jacobson et al. 2013).
INSIDE_WINDING = 0.5
# Vectors shorter than this have no direction: their unit vector is zero.
NORMAL_EPS = 1e-12
# Angle-weighted normals follow trimesh (Trimesh.vertex_normals, Thuerrner & Wuethrich 1998) to the
# bit: its zero-length threshold for face normals and edges (trimesh.util.TOL_ZERO) and the
# corner angle below which a triangle counts as degenerate and gets no weight (trimesh tol.merge).
ANGLE_NORMAL_EPS = np.finfo(np.float64).resolution * 100
DEGENERATE_ANGLE = 1e-8


def winding_numbers(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding numbers of points w.r.t. a triangle mesh (fast hierarchical approximation).

    vertices: (V, 3); faces: (F, 3); points: (N, 3) -> (N,) float64, about 1 inside, 0 outside.
    """
    import igl

    v = np.ascontiguousarray(vertices, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    p = np.ascontiguousarray(points, dtype=np.float64)
    return np.asarray(igl.fast_winding_number(v, f, p))


def inside(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) bool: which points lie inside the mesh (winding number > 1/2)."""
    return winding_numbers(vertices, faces, points) > INSIDE_WINDING


def signed_distance(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Signed distance to a watertight mesh (negative inside), with the closest points.

    Returns distance (N,), closest face index (N,), closest point (N, 3).
    """
    import igl

    s, i, c = igl.signed_distance(
        np.ascontiguousarray(points, dtype=np.float64),
        np.ascontiguousarray(vertices, dtype=np.float64),
        np.ascontiguousarray(faces, dtype=np.int64),
        sign_type=igl.SIGNED_DISTANCE_TYPE_PSEUDONORMAL,
    )[:3]
    return np.asarray(s), np.asarray(i, np.int64), np.asarray(c)


def barycentric(points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (N, 3) of points (N, 3) in triangles with corners a, b, c (N, 3), clamped to the triangle."""
    v0, v1, v2 = b - a, c - a, points - a
    d00 = (v0 * v0).sum(1)
    d01 = (v0 * v1).sum(1)
    d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1)
    d21 = (v2 * v1).sum(1)
    denom = d00 * d11 - d01 * d01
    denom = np.where(np.abs(denom) < 1e-20, 1e-20, denom)
    v = (d11 * d20 - d01 * d21) / denom
    w = (d00 * d21 - d01 * d20) / denom
    bary = np.clip(np.stack([1.0 - v - w, v, w], 1), 0.0, 1.0)
    return bary / bary.sum(1, keepdims=True)


def check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) float64 vertices and (F, 3) int64 faces of a valid, finite, non-empty mesh; ValueError otherwise."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise ValueError(f"vertices must have shape (V, 3) with V > 0, got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise ValueError(f"faces must have shape (F, 3) with F > 0, got {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be integer indices, got dtype {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError("faces index outside the vertex array")
    if not np.all(np.isfinite(v)):
        raise ValueError("vertices contain non-finite values")
    return v, f.astype(np.int64)


def unit_rows(vectors: np.ndarray) -> np.ndarray:
    """Unit vectors along rows of ``vectors`` (N,3); zero rows stay zero."""
    length = np.linalg.norm(vectors, axis=1, keepdims=True)
    return np.where(length > NORMAL_EPS, vectors / np.maximum(length, NORMAL_EPS), 0.0)


def face_cross_products(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3): cross product of each face's edges (counter-clockwise: outward); its norm is twice the face area."""
    tri = vertices[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V,): a third of the area of the faces around each vertex."""
    area = 0.5 * np.linalg.norm(face_cross_products(vertices, faces), axis=1)
    out = np.zeros(len(vertices))
    np.add.at(out, faces.ravel(), np.repeat(area / 3.0, 3))
    return out


def vertex_normals(
    vertices: np.ndarray, faces: np.ndarray, *, face_cross: np.ndarray | None = None, weighting: str = "area"
) -> np.ndarray:
    """Smooth per-vertex normals from the face normals around each vertex.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) vertex indices, counter-clockwise seen from outside.
        face_cross: (F, 3) precomputed :func:`face_cross_products` of these faces (area weighting only).
        weighting: "area": face normals weighted by face area; "angle": unit face normals weighted
            by the corner angle at the vertex, as ``trimesh.Trimesh.vertex_normals``.

    Returns:
        (V, 3) float64 unit normals (zero for vertices in no valid face).
    """
    v, f = check_mesh(vertices, faces)
    if weighting == "angle":
        return _angle_weighted_normals(v, f)
    if weighting != "area":
        raise ValueError(f"weighting must be 'area' or 'angle', got {weighting!r}")
    face_n = face_cross_products(v, f) if face_cross is None else face_cross  # |n| = 2 * area
    return unit_rows(_scatter_to_vertices(f, np.repeat(face_n, 3, axis=0), len(v)))


def _scatter_to_vertices(faces: np.ndarray, corner_values: np.ndarray, num_vertices: int) -> np.ndarray:
    """(V, 3) sums of per-corner vectors (3F, 3), ordered as ``faces.reshape(-1)``, at their vertices."""
    idx = faces.reshape(-1)
    return np.stack(
        [np.bincount(idx, weights=corner_values[:, k], minlength=num_vertices) for k in range(3)], axis=1
    )


def _row_dots(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) dot products of rows, summed as trimesh.util.diagonal_dot sums them."""
    return np.dot(a * b, [1.0] * a.shape[1])


def _unitize(vectors: np.ndarray, eps: float) -> tuple[np.ndarray, np.ndarray]:
    """trimesh.util.unitize: rows (N, 3) scaled by 1/length where length > eps (others by their
    length, as trimesh does), and the (N,) mask of those rows."""
    norm = np.sqrt(_row_dots(vectors, vectors))
    valid = norm > eps
    norm[valid] **= -1
    return vectors * norm.reshape((-1, 1)), valid


def _angle_weighted_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Corner-angle-weighted unit face normals summed at vertices, computed as trimesh computes them."""
    tri = v[f]
    edges = tri[:, 1:] - tri[:, :2]  # (b - a, c - b): trimesh's face cross product
    face_n, has_normal = _unitize(np.cross(edges[:, 0], edges[:, 1]), ANGLE_NORMAL_EPS)
    face_n[~has_normal] = 0.0
    ab = _unitize(tri[:, 1] - tri[:, 0], ANGLE_NORMAL_EPS)[0]
    ac = _unitize(tri[:, 2] - tri[:, 0], ANGLE_NORMAL_EPS)[0]
    bc = _unitize(tri[:, 2] - tri[:, 1], ANGLE_NORMAL_EPS)[0]
    angles = np.zeros((len(f), 3))
    angles[:, 0] = np.arccos(np.clip(_row_dots(ab, ac), -1, 1))
    angles[:, 1] = np.arccos(np.clip(_row_dots(-ab, bc), -1, 1))
    angles[:, 2] = np.pi - angles[:, 0] - angles[:, 1]
    angles[(angles < DEGENERATE_ANGLE).any(axis=1), :] = 0.0
    ok = _row_dots(face_n, face_n) > 0.5  # faces without a unit normal give no weight
    f, face_n, angles = f[ok], face_n[ok], angles[ok]
    if not angles.all():  # thin faces: equal weights at vertices that would otherwise get none
        weight = np.bincount(f.ravel(), weights=angles.ravel(), minlength=len(v))
        angles = np.where(weight[f] > 0.0, angles, 1.0)
    summed = _scatter_to_vertices(f, angles.reshape(-1, 1) * np.repeat(face_n, 3, axis=0), len(v))
    return _unitize(summed, ANGLE_NORMAL_EPS)[0]


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator, *,
    face_cross: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Area-uniform random points on a triangle mesh (independent of vertex density).

    vertices: (V, 3); faces: (F, 3); face_cross: optional precomputed :func:`face_cross_products`.
    Returns points (N, 3) float64, the face of each point (N,) and its barycentric coordinates
    (N, 3). Draws 3 * count uniform numbers from rng. ValueError for a mesh without area.
    """
    cross = face_cross_products(vertices, faces) if face_cross is None else face_cross
    cdf = np.cumsum(np.linalg.norm(cross, axis=1))
    if not cdf[-1] > 0:
        raise ValueError("the mesh has zero surface area")
    face = np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right")
    face = np.minimum(face, len(faces) - 1)
    # Uniform on a triangle: (1 - sqrt(r1), sqrt(r1)(1 - r2), sqrt(r1) r2) (Osada et al. 2002).
    r1, r2 = rng.random((2, count))
    s = np.sqrt(r1)
    bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    points = np.einsum("nk,nkd->nd", bary, vertices[faces[face]])
    return points, face, bary


def top_k_weights(weights: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k largest skinning weights per vertex, renormalised to sum to 1.

    weights: (V, J) -> bone indices (V, k) int64 (descending weight; equal weights by bone
    index) and their weights (V, k) float64.
    """
    idx = np.argsort(-weights, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(weights, idx, axis=1).astype(np.float64)
    return idx, w / w.sum(1, keepdims=True)

"""Mesh geometry helpers: vertex normals, barycentric coordinates, inside/outside by generalised winding numbers (libigl)."""

from __future__ import annotations

import numpy as np

# A point is inside where the winding number exceeds one half: robust to holes and to
# several overlapping components (Jacobson et al. 2013).
INSIDE_WINDING = 0.5
# Vectors shorter than this have no direction: their unit vector is zero.
NORMAL_EPS = 1e-12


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


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Smooth per-vertex normals, area-weighted from face normals.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) vertex indices, counter-clockwise seen from outside.

    Returns:
        (V, 3) float64 unit normals (zero for vertices in no valid face).
    """
    v, f = check_mesh(vertices, faces)
    tri = v[f]  # (F, 3, 3)
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # |n| = 2 * area
    idx = f.reshape(-1)  # each face's normal goes to its three corners
    w = np.repeat(face_n, 3, axis=0)  # (3F, 3)
    acc = np.stack(
        [np.bincount(idx, weights=w[:, k], minlength=len(v)) for k in range(3)], axis=1
    )
    return unit_rows(acc)

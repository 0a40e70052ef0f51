"""Mesh geometry helpers: inside/outside tests by generalised winding numbers (libigl)."""

from __future__ import annotations

import numpy as np

# A point is inside where the winding number exceeds one half: robust to holes and to
# several overlapping components (Jacobson et al. 2013).
INSIDE_WINDING = 0.5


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

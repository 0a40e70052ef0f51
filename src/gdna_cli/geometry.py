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

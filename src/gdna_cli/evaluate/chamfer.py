"""Mesh metrics: exact point-to-triangle Chamfer distance."""

from __future__ import annotations

import numpy as np


def point_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact distance from each point to the nearest triangle (libigl AABB). points: (N, 3) -> (N,)."""
    import igl

    sq, _, _ = igl.point_mesh_squared_distance(
        np.ascontiguousarray(points, np.float64), np.ascontiguousarray(vertices, np.float64),
        np.ascontiguousarray(faces, np.int64))
    return np.sqrt(np.asarray(sq))


def chamfer_distances(v1: np.ndarray, f1: np.ndarray, v2: np.ndarray, f2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances of mesh 1's vertices to mesh 2's triangles (V1,) and of mesh 2's vertices to mesh 1's (V2,)."""
    return point_to_mesh(v1, v2, f2), point_to_mesh(v2, v1, f1)


def chamfer(v1: np.ndarray, f1: np.ndarray, v2: np.ndarray, f2: np.ndarray) -> float:
    """Symmetric point-to-triangle Chamfer distance (metres): the mean of both directions' mean vertex distances."""
    a, b = chamfer_distances(v1, f1, v2, f2)
    return 0.5 * (float(a.mean()) + float(b.mean()))

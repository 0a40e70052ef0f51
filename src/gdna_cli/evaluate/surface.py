"""How well one surface explains another: one-way distances, normal consistency and F-score (pure numpy).

Both surfaces are compared through area-uniform samples: a mesh's vertices would weight its
dense parts (hands, faces) more than its flat ones. The reference is a scan: a mesh (faces) or
a point cloud (faces None, unoriented normals), so the consistency of normals uses |cos|.
"""

from __future__ import annotations

import dataclasses

import numpy as np

# The F-score threshold of the issue (Tatarchenko et al. 2019: precision and recall at a distance).
FSCORE_THRESHOLD_M = 0.01


@dataclasses.dataclass
class SurfaceSamples:
    """points (N, 3) and unit normals (N, 3) (unoriented for point clouds)."""

    points: np.ndarray
    normals: np.ndarray


def mesh_samples(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator) -> SurfaceSamples:
    """Area-uniform samples of a mesh (V, 3) / (F, 3) with their faces' unit normals."""
    from gdna_cli.geometry import face_cross_products, sample_surface, unit_rows

    pts, face, _ = sample_surface(vertices, faces, count, rng)
    return SurfaceSamples(pts, unit_rows(face_cross_products(vertices, faces)[face]))


def nearest_on_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance (N,) from each point (N, 3) to a mesh and the unit normal (N, 3) of the nearest face (libigl AABB)."""
    import igl

    from gdna_cli.geometry import face_cross_products, unit_rows

    sq, face, _ = igl.point_mesh_squared_distance(
        np.ascontiguousarray(points, np.float64), np.ascontiguousarray(vertices, np.float64),
        np.ascontiguousarray(faces, np.int64))
    normals = unit_rows(face_cross_products(np.asarray(vertices, np.float64), np.asarray(faces))[np.asarray(face)])
    return np.sqrt(np.maximum(np.asarray(sq), 0.0)), normals


def nearest_in_cloud(points: np.ndarray, cloud: SurfaceSamples) -> tuple[np.ndarray, np.ndarray]:
    """Distance (N,) to the nearest cloud point and that point's normal (N, 3)."""
    from scipy.spatial import cKDTree

    dist, idx = cKDTree(cloud.points).query(points, workers=1)
    return dist, cloud.normals[idx]


def compare_surfaces(scan: SurfaceSamples, scan_mesh: tuple[np.ndarray, np.ndarray] | None, fit_v: np.ndarray,
                     fit_f: np.ndarray, count: int, rng: np.random.Generator, metres_per_unit: float = 1.0,
                     threshold_m: float = FSCORE_THRESHOLD_M) -> dict:
    """Metrics of a fitted mesh (V, 3) / (F, 3) against a scan, all in the same frame (metres).

    scan: samples of the scan (its inliers); scan_mesh: (vertices, faces) of the scan, or None for a
    point cloud (distances to the fit's samples then go to the nearest scan sample); count: samples
    of the fit. Distances are also given in the scan's units (``metres_per_unit``).
    Returns {"scan_to_fit_mean_m", "fit_to_scan_mean_m", their medians and 90th percentiles, the same
    means in scan units, "chamfer_m" (mean of both), "normal_consistency" (mean |cos| both ways),
    "precision", "recall", "fscore" (at ``threshold_m``), "fscore_threshold_m"}.
    """
    fit = mesh_samples(fit_v, fit_f, count, rng)
    s2f, n_fit_at_scan = nearest_on_mesh(scan.points, fit_v, fit_f)
    if scan_mesh is not None:
        f2s, n_scan_at_fit = nearest_on_mesh(fit.points, *scan_mesh)
    else:
        f2s, n_scan_at_fit = nearest_in_cloud(fit.points, scan)
    nc = 0.5 * (np.abs((scan.normals * n_fit_at_scan).sum(1)).mean() + np.abs((fit.normals * n_scan_at_fit).sum(1)).mean())
    precision = float((f2s < threshold_m).mean())
    recall = float((s2f < threshold_m).mean())
    fscore = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    out = {}
    for name, d in (("scan_to_fit", s2f), ("fit_to_scan", f2s)):
        out[f"{name}_mean_m"] = float(d.mean())
        out[f"{name}_median_m"] = float(np.median(d))
        out[f"{name}_p90_m"] = float(np.quantile(d, 0.9))
        out[f"{name}_mean_units"] = float(d.mean() / metres_per_unit)
    out["chamfer_m"] = 0.5 * (out["scan_to_fit_mean_m"] + out["fit_to_scan_mean_m"])
    out["normal_consistency"] = float(nc)
    out.update(precision=precision, recall=recall, fscore=float(fscore), fscore_threshold_m=threshold_m)
    return {k: round(v, 6) if isinstance(v, float) else v for k, v in out.items()}

"""Multiresolution isosurface extraction (MISE, Mescheder et al. 2019), vectorised.

Evaluate a field on a coarse grid, subdivide only the cells that may hold the surface, repeat,
then run marching cubes on the finest grid, where every value that was not evaluated is
interpolated from the coarser levels (there the sign is constant by construction).

A cell is subdivided when its corners straddle the level, or, for distance-like fields
(``distance_band`` set), when any corner lies within ``distance_band`` cell diagonals of the
level. Every point of a cell is within half a diagonal of a corner, so for a field with
Lipschitz constant L, ``distance_band = L / 2`` finds every crossing, including parts thinner
than the grid spacing that fall between samples.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

# The 8 corners of a unit cell and the 27 points of its 2x2x2 subdivision, in index units.
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.int64)
# The 12 edges of a cell as pairs of indices into _CORNERS (corners differing in one coordinate).
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if (_CORNERS[a] != _CORNERS[b]).sum() == 1], dtype=np.int64)
_SUBPOINTS = np.array([[i, j, k] for i in (0, 1, 2) for j in (0, 1, 2) for k in (0, 1, 2)], dtype=np.int64)


@dataclasses.dataclass
class IsosurfaceStats:
    queries: int  # field evaluations made
    dense_queries: int  # evaluations a dense grid of the same resolution would need
    shape: tuple[int, int, int]  # finest grid points per axis


def extract_isosurface(
    field: Callable[[np.ndarray], np.ndarray],
    bounds_min: np.ndarray,
    bounds_max: np.ndarray,
    *,
    base_spacing: float,
    steps: int,
    level: float = 0.0,
    distance_band: float | None = None,
    band_levels: int | None = None,
    lipschitz_band: float | None = None,
    batch_size: int = 262144,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, IsosurfaceStats]:
    """Extract the level set {field > level is inside} of a field over a box.

    field: points (N, 3) float64 -> values (N,) (larger inside); bounds: (3,) box corners;
    base_spacing: the coarse grid step; steps: subdivisions (final step = base / 2^steps).
    band_levels: apply the distance band only when splitting the first ``band_levels`` levels (None:
    every level). Once cells are finer than half the thinnest part, sign changes find every crossing.
    lipschitz_band: also split a cell when a corner lies within ``lipschitz_band`` x L h of the level,
    L the cell's own Lipschitz estimate (its largest |value difference| along an edge over the edge's
    length h): every point of the cell is within sqrt(3)/2 h of a corner, so sqrt(3)/2 finds every
    crossing of a field no steeper inside the cell than along its edges (on every level: the logits of an
    occupancy net are steep, and cloth thinner than the last cells is missed by sign changes alone).
    Returns vertices (V, 3), faces (F, 3) oriented outward, the finest value grid, and stats.
    """
    bounds_min = np.asarray(bounds_min, np.float64)
    extent = np.asarray(bounds_max, np.float64) - bounds_min
    base_cells = np.maximum(np.ceil(extent / base_spacing).astype(np.int64), 1)
    fine_step = base_spacing / 2**steps
    counter = [0]

    def evaluate(idx: np.ndarray, step: float) -> np.ndarray:
        pts = bounds_min + idx * step
        out = np.empty(len(pts), np.float32)
        for s in range(0, len(pts), batch_size):
            out[s : s + batch_size] = field(pts[s : s + batch_size])
        counter[0] += len(pts)
        return out

    # Level 0: the whole coarse grid.
    shape = tuple(int(n) + 1 for n in base_cells)
    grid_idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    values = evaluate(grid_idx, base_spacing).reshape(shape)
    known = np.ones(shape, bool)
    active = np.stack(np.meshgrid(*[np.arange(n - 1) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    step = base_spacing
    for lvl in range(steps):
        corner_vals = values[tuple((active[:, None, :] + _CORNERS[None]).transpose(2, 0, 1))]  # (M, 8)
        inside = corner_vals > level
        split = inside.any(1) != inside.all(1)
        if distance_band is not None and (band_levels is None or lvl < band_levels):
            split |= (np.abs(corner_vals - level) < distance_band * step * np.sqrt(3.0)).any(1)
        if lipschitz_band is not None:
            edge_diff = np.abs(corner_vals[:, _EDGES[:, 0]] - corner_vals[:, _EDGES[:, 1]]).max(1)  # L h
            split |= np.abs(corner_vals - level).min(1) < lipschitz_band * edge_diff
        active = active[split]
        # Upsample to the next level; evaluated values overwrite the interpolation below.
        values = _upsample(values)
        known = _upsample_known(known)
        step /= 2.0
        if len(active) == 0:
            continue
        pts = (2 * active[:, None, :] + _SUBPOINTS[None]).reshape(-1, 3)
        wanted = np.zeros(values.size, bool)
        wanted[np.ravel_multi_index(tuple(pts.T), values.shape)] = True
        flat = np.flatnonzero(wanted & ~known.reshape(-1))
        idx = np.stack(np.unravel_index(flat, values.shape), -1)
        values.reshape(-1)[flat] = evaluate(idx, step)
        known.reshape(-1)[flat] = True
        active = (2 * active[:, None, :] + _CORNERS[None]).reshape(-1, 3)

    origin = _surface_crop(values, active, level)
    if origin is None:  # no cell can hold the surface
        verts, faces = np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    else:
        start, stop = origin
        inner = bool((start > 0).all() and (stop < np.array(values.shape)).all())  # its border is all outside
        verts, faces = _marching_cubes(values[tuple(slice(a, b) for a, b in zip(start, stop))], level, pad=not inner)
        verts = verts + start
    verts = bounds_min + verts * fine_step
    dense = int(np.prod([n * 2**steps + 1 for n in base_cells]))
    return verts, faces, values, IsosurfaceStats(counter[0], dense, values.shape)


def _surface_crop(values: np.ndarray, cells: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The index box (start, stop) of the finest cells that may hold the surface, one point wider on every side.

    Only those cells can change sign, so marching cubes on the box gives the same triangles as on
    the whole grid, provided the box's inner faces are all outside; otherwise the whole grid.
    cells: (M, 3) lower-corner indices of the finest active cells. None when there are none.
    """
    if len(cells) == 0:
        return None
    shape = np.array(values.shape)
    start = np.maximum(cells.min(0) - 1, 0)
    stop = np.minimum(cells.max(0) + 3, shape)
    for axis in range(3):
        for end, at_border in ((start[axis], start[axis] == 0), (stop[axis] - 1, stop[axis] == shape[axis])):
            face = np.take(values, end, axis=axis)
            if not at_border and (face > level).any():
                return np.zeros(3, np.int64), shape
    return start, stop


def _upsample(values: np.ndarray) -> np.ndarray:
    """(n0, n1, n2) -> (2 n0 - 1, 2 n1 - 1, 2 n2 - 1), trilinear, exact at the old points."""
    t = torch.from_numpy(values)[None, None]
    size = [2 * n - 1 for n in values.shape]
    return F.interpolate(t, size=size, mode="trilinear", align_corners=True)[0, 0].numpy()


def _upsample_known(known: np.ndarray) -> np.ndarray:
    out = np.zeros([2 * n - 1 for n in known.shape], bool)
    out[::2, ::2, ::2] = known
    return out


def _marching_cubes(values: np.ndarray, level: float, pad: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """pad: close surfaces that touch the array's border (not needed when every border value is outside)."""
    from skimage import measure

    if not (values.min() < level < values.max()):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    if pad:  # pad with "outside" so surfaces touching the box are closed
        values = np.pad(values, 1, mode="constant", constant_values=min(float(values.min()), level - 1.0))
    verts, faces, _, _ = measure.marching_cubes(values, level)
    # scikit-image winds faces for values decreasing inward; ours increase inward, so flip.
    return verts - float(pad), np.ascontiguousarray(faces[:, ::-1]).astype(np.int64)


def largest_component(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep the connected component with the most faces; vertices re-indexed. (V, 3), (F, 3)."""
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    if len(faces) == 0:
        return vertices, faces
    n = len(vertices)
    rows = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    cols = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    adj = sp.coo_matrix((np.ones(len(rows), np.int8), (rows, cols)), shape=(n, n))
    _, labels = connected_components(adj, directed=False)
    face_label = labels[faces[:, 0]]
    best = np.bincount(face_label).argmax()
    keep_faces = faces[face_label == best]
    used = np.unique(keep_faces)
    remap = np.full(n, -1, np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[keep_faces]

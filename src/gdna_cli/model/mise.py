"""Multiresolution isosurface extraction (MISE, Mescheder et al. 2019), vectorised.

Evaluate a field on a coarse grid, subdivide only the cells that may hold the surface, repeat,
then run marching cubes on the finest grid, where every value that was not evaluated is
interpolated from the coarser levels (there the sign is constant by construction).

A cell is subdivided when its corners straddle the level, or, for distance-like fields
(``distance_band`` set), when any corner lies within ``distance_band`` cell diagonals of the
level. Every point of a cell is within half a diagonal of a corner, so for a field with
Lipschitz constant L, ``distance_band = L / 2`` finds every crossing, including parts thinner
than the grid spacing that fall between samples.

Ours (``track=True``, issue 21): two changes that bring the queries near what marching cubes needs
(the corners of the cells the surface crosses) while keeping the dense grid's mesh:

- *children by prediction*: a split cell evaluates only the corners of those of its 8 children whose
  corner values, trilinearly predicted from the coarser grid (exact where known), straddle the level;
  a cell split by a band alone (no sign change at its corners: a part thinner than the cell) still
  evaluates all of them;
- *surface tracking*: after every level, a child cell whose face shows a sign change between its
  (exact) corners hands the surface on to the neighbour across that face, which is then evaluated too,
  until no surface leaves the evaluated cells. A surface that a prediction missed, or that bulges into
  a cell whose corners all agree, is so followed cell by cell as long as it is connected to one that
  was found. Marching cubes then runs on the evaluated finest cells only (the others hold interpolated
  values, and no surface connected to a found one). A level whose cells show no sign change at all is
  split whole (down to 32 cells along the longest side), so a coarse start finer than the thinnest
  body part is not needed.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

# The 8 corners of a unit cell and the 27 points of its 2x2x2 subdivision, in index units.
_CORNERS = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], dtype=np.int64)
# The 12 edges of a cell as pairs of indices into _CORNERS (corners differing in one coordinate).
_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if (_CORNERS[a] != _CORNERS[b]).sum() == 1], dtype=np.int64)
_SUBPOINTS = np.array([[i, j, k] for i in (0, 1, 2) for j in (0, 1, 2) for k in (0, 1, 2)], dtype=np.int64)
# Indices into _CORNERS of the 4 corners of a cell's low (0) and high (1) face along each axis.
_FACE_CORNERS = [[np.flatnonzero(_CORNERS[:, axis] == side) for side in (0, 1)] for axis in range(3)]
# Trilinear weights of a cell's 8 corners at its 27 sub-points (27, 8), and the sub-point index of every
# corner of every child cell (8 children, 8 corners) into those 27.
_TRILINEAR = np.prod(np.where(_CORNERS[None] == 1, _SUBPOINTS[:, None] / 2, 1 - _SUBPOINTS[:, None] / 2), axis=2)
_CHILD_CORNERS = np.array([[int(np.dot(c + k, (9, 3, 1))) for k in _CORNERS] for c in _CORNERS], dtype=np.int64)
# With tracking, a level whose cells show no sign change is split whole while it has fewer cells than this
# along its longest side: down to the reference's 32^3 start, so a field without a surface costs what it did.
_WHOLE_SPLIT_CELLS = 32
# Deduplicating N points of a grid of S: a mask over the grid when N x this > S, else a sort.
_MASK_DEDUP_RATIO = 16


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
    track: bool = False,
    batch_size: int = 262144,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, IsosurfaceStats]:
    """Extract the level set {field > level is inside} of a field over a box.

    field: points (N, 3) float64 -> values (N,) (larger inside); bounds: (3,) box corners;
    base_spacing: the coarse grid step; steps: subdivisions (final step = base / 2^steps).
    band_levels: apply the bands only when splitting the first ``band_levels`` levels (None: every
    level). Once cells are finer than half the thinnest part, sign changes find every crossing.
    lipschitz_band: also split a cell when a corner lies within ``lipschitz_band`` x L h of the level,
    L the cell's own Lipschitz estimate (its largest |value difference| along an edge over the edge's
    length h): every point of the cell is within sqrt(3)/2 h of a corner, so sqrt(3)/2 finds every
    crossing of a field no steeper inside the cell than along its edges (on every level: the logits of an
    occupancy net are steep, and cloth thinner than the last cells is missed by sign changes alone).
    track: children by prediction and surface tracking (module docstring); off: every split cell
    evaluates its 27 sub-points (the reference's MISE).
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

    if track:
        values, known, cells = _tracked_levels(evaluate, base_cells, steps, fine_step, level, distance_band, band_levels,
                                               lipschitz_band)
        verts, faces = _mesh_cells(values, known, cells, level)
        verts = bounds_min + verts * fine_step
        return verts, faces, values, IsosurfaceStats(counter[0], int(values.size), values.shape)

    # Level 0: the whole coarse grid.
    shape = tuple(int(n) + 1 for n in base_cells)
    grid_idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    values = evaluate(grid_idx, base_spacing).reshape(shape)
    known = np.ones(shape, bool)
    active = np.stack(np.meshgrid(*[np.arange(n - 1) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    step = base_spacing
    for lvl in range(steps):
        corner_vals = values[tuple((active[:, None, :] + _CORNERS[None]).transpose(2, 0, 1))]  # (M, 8)
        split, _ = _split(corner_vals, level, lvl, step, distance_band, band_levels, lipschitz_band)
        active = active[split]
        # Upsample to the next level; evaluated values overwrite the interpolation below.
        values = _upsample(values)
        known = _upsample_known(known)
        step /= 2.0
        if len(active) == 0:
            continue
        pts = (2 * active[:, None, :] + _SUBPOINTS[None]).reshape(-1, 3)
        _evaluate_missing(values, known, pts, functools.partial(evaluate, step=step))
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


def _split(corner_vals: np.ndarray, level: float, lvl: int, step: float, distance_band: float | None,
           band_levels: int | None, lipschitz_band: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Which cells to split: corner_vals (M, 8) exact corner values of cells of edge ``step`` on level ``lvl``.

    Returns split (M,) and sign (M,): the corners straddle the level (the others split by a band alone).
    """
    inside = corner_vals > level
    sign = inside.any(1) != inside.all(1)
    split = sign.copy()
    if distance_band is not None and (band_levels is None or lvl < band_levels):
        split |= (np.abs(corner_vals - level) < distance_band * step * np.sqrt(3.0)).any(1)
    if lipschitz_band is not None and (band_levels is None or lvl < band_levels):
        edge_diff = np.abs(corner_vals[:, _EDGES[:, 0]] - corner_vals[:, _EDGES[:, 1]]).max(1)  # L h
        split |= np.abs(corner_vals - level).min(1) < lipschitz_band * edge_diff
    return split, sign


def _unique_flat(pts: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """Sorted unique flat indices of grid points pts (N, 3) in a grid of ``shape``."""
    flat = np.ravel_multi_index(tuple(pts.T), shape)
    size = int(np.prod(shape))
    if len(flat) * _MASK_DEDUP_RATIO > size:  # many points: a mask over the grid is faster than sorting
        wanted = np.zeros(size, bool)
        wanted[flat] = True
        return np.flatnonzero(wanted)
    return np.unique(flat)


def _evaluate_missing(values: np.ndarray, known: np.ndarray, pts: np.ndarray, evaluate) -> None:
    """Evaluate the grid points pts (N, 3) (repeats allowed) not yet known, in place. evaluate(idx (K, 3)) -> (K,)."""
    if len(pts) == 0:
        return
    pts = pts[~known[tuple(pts.T)]]
    if len(pts) == 0:
        return
    flat = _unique_flat(pts, values.shape)
    values.reshape(-1)[flat] = evaluate(np.stack(np.unravel_index(flat, values.shape), -1))
    known.reshape(-1)[flat] = True


def _c_strides(shape: tuple[int, ...]) -> np.ndarray:
    """Flat-index strides (3,) of a C-ordered 3D grid: point (i, j, k) is at i s0 + j s1 + k."""
    return np.array([shape[1] * shape[2], shape[2], 1], np.int64)


class _FlatGrid:
    """The finest grid addressed by flat indices (C order): a point (i, j, k) is i s0 + j s1 + k. Cells are named by
    their lower corner. One index per point keeps the tracking's lookups single takes from 1-D arrays."""

    def __init__(self, shape: tuple[int, ...]):
        self.shape = shape
        self.strides = _c_strides(shape)
        self.size = int(np.prod(shape))
        self.values = np.full(self.size, np.nan, np.float32)
        self.known = np.zeros(self.size, bool)
        self._owner = np.empty(self.size, np.int32)  # scratch of :meth:`unique`; only entries written are read

    def offsets(self, idx: np.ndarray) -> np.ndarray:
        """Flat offsets of index offsets idx (..., 3)."""
        return idx @ self.strides

    def coords(self, flat: np.ndarray) -> np.ndarray:
        """(N,) flat -> (N, 3) indices."""
        return np.stack(np.unravel_index(flat, self.shape), -1)

    def unique(self, flat: np.ndarray) -> np.ndarray:
        """Sorted unique values of flat indices (N,): each index's last writer in the scratch names it once."""
        order = np.arange(len(flat), dtype=np.int32)
        self._owner[flat] = order
        first = flat[self._owner[flat] == order]
        first.sort()
        return first

    def evaluate_missing(self, flat: np.ndarray, evaluate) -> None:
        """Evaluate the points flat (N,) (repeats allowed) not yet known, in place. evaluate(idx (K, 3)) -> (K,)."""
        flat = flat[~self.known[flat]]
        if len(flat) == 0:
            return
        flat = self.unique(flat)
        self.values[flat] = evaluate(self.coords(flat))
        self.known[flat] = True

    def axis_coord(self, flat: np.ndarray, axis: int) -> np.ndarray:
        return (flat // self.strides[axis]) % self.shape[axis]


def _tracked_levels(evaluate, base_cells: np.ndarray, steps: int, fine_step: float, level: float,
                    distance_band: float | None, band_levels: int | None, lipschitz_band: float | None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """MISE with children by prediction and surface tracking (module docstring), on one finest grid.

    evaluate(idx (K, 3) finest-grid indices, step) -> values (K,). Every level addresses the finest grid
    with its stride (2^(steps - lvl) points per cell edge). Returns the finest values (NaN where not
    evaluated), the known mask and the (K, 3) evaluated finest cells (lower corners; every corner known).
    """
    stride = 2**steps
    grid = _FlatGrid(tuple(int(n) * stride + 1 for n in base_cells))
    fine = functools.partial(evaluate, step=fine_step)
    coarse = np.stack(np.meshgrid(*[np.arange(n + 1) for n in base_cells], indexing="ij"), -1).reshape(-1, 3) * stride
    grid.evaluate_missing(grid.offsets(coarse), fine)
    cells = grid.offsets(np.stack(np.meshgrid(*[np.arange(n) for n in base_cells], indexing="ij"), -1).reshape(-1, 3)
                         * stride)
    for lvl in range(steps):
        corner_vals = grid.values[cells[:, None] + grid.offsets(_CORNERS * stride)]  # (M, 8), all known
        split, sign = _split(corner_vals, level, lvl, stride * fine_step, distance_band, band_levels, lipschitz_band)
        if not sign.any() and int(base_cells.max()) * 2**lvl < _WHOLE_SPLIT_CELLS:
            split = np.ones(len(cells), bool)  # nothing to follow yet: a coarse start that missed the surface
        parents, corner_vals, band_only = cells[split], corner_vals[split], ~sign[split]
        half = stride // 2
        # The 27 sub-points' values: exact where known, else the parent's trilinear interpolation.
        sub = parents[:, None] + grid.offsets(_SUBPOINTS * half)
        predicted = np.where(grid.known[sub], grid.values[sub], corner_vals @ _TRILINEAR.T)
        child_in = predicted[:, _CHILD_CORNERS] > level  # (M, 8 children, 8 corners)
        keep = (child_in.any(2) != child_in.all(2)) | band_only[:, None]
        corners = grid.offsets(_CORNERS * half)
        frontier = (parents[:, None] + corners)[keep]
        done = np.zeros(grid.size, bool)  # this level's cells, by lower corner
        reached = []
        while len(frontier):
            done[frontier] = True
            reached.append(frontier)
            grid.evaluate_missing((frontier[:, None] + corners).reshape(-1), fine)
            frontier = _surface_neighbours(grid, frontier, done, half, level)
        cells = np.concatenate(reached) if reached else np.zeros(0, np.int64)
        stride = half
    return grid.values.reshape(grid.shape), grid.known.reshape(grid.shape), grid.coords(cells)


def _surface_neighbours(grid: _FlatGrid, cells: np.ndarray, done: np.ndarray, size: int, level: float) -> np.ndarray:
    """The face neighbours of cells (K,) (flat lower corners, edge ``size``, every corner known) that are not ``done``
    (by lower corner) and share a face whose corners straddle the level. -> (L,) sorted unique."""
    inside = grid.values[cells[:, None] + grid.offsets(_CORNERS * size)] > level  # (K, 8)
    mixed = inside.any(1) != inside.all(1)  # only a cell the surface crosses has such a face
    cells, inside = cells[mixed], inside[mixed]
    found = []
    for axis in range(3):
        coord = grid.axis_coord(cells, axis)
        last = grid.shape[axis] - 1 - size  # the lower corner of the last cell along the axis
        for direction, face_corners in ((1, _FACE_CORNERS[axis][1]), (-1, _FACE_CORNERS[axis][0])):
            face = inside[:, face_corners]
            crossed = (face.any(1) != face.all(1)) & (coord + direction * size >= 0) & (coord + direction * size <= last)
            nb = cells[crossed] + direction * size * grid.strides[axis]
            found.append(nb[~done[nb]])
    found = np.concatenate(found)
    return grid.unique(found) if len(found) else found


def _mesh_cells(values: np.ndarray, known: np.ndarray, cells: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes on the given finest cells (K, 3) only (their corners known), cropped to them."""
    if len(cells) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    shape = np.array(values.shape)
    start, stop = cells.min(0), cells.max(0) + 2  # points
    crop = tuple(slice(a, b) for a, b in zip(start, stop))
    mask = np.zeros(stop - start - 1, bool)
    mask[tuple((cells - start).T)] = True
    part = np.where(known[crop], values[crop], np.float32(level - 1.0))  # unknown points: never a meshed cell's corner
    border = bool((start == 0).any() or (stop == shape).any())  # a surface there is closed by padding, as dense
    verts, faces = _marching_cubes(part, level, pad=border, cells=mask, known=known[crop])
    return verts + start, faces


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


def _marching_cubes(values: np.ndarray, level: float, pad: bool = True, cells: np.ndarray | None = None,
                    known: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """pad: close surfaces that touch the array's border (not needed when every border value is outside).

    cells: (n0 - 1, n1 - 1, n2 - 1) bool, the cells to mesh (None: all); with pad, the cells of the padding
    shell whose corners inside the array are all ``known`` are meshed too (they close a surface at the border).
    """
    from skimage import measure

    if not (values.min() < level < values.max()):
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    if pad:  # pad with "outside" so surfaces touching the box are closed
        values = np.pad(values, 1, mode="constant", constant_values=min(float(values.min()), level - 1.0))
        if cells is not None:
            corners_known = np.pad(known, 1, constant_values=True)
            shell = np.ones(np.array(values.shape) - 1, bool)
            shell[1:-1, 1:-1, 1:-1] = False
            for c in _CORNERS:
                shell &= corners_known[c[0]:c[0] + shell.shape[0], c[1]:c[1] + shell.shape[1], c[2]:c[2] + shell.shape[2]]
            shell[1:-1, 1:-1, 1:-1] = cells
            cells = shell
    mask = None
    if cells is not None:  # scikit-image meshes the cell with lower corner c where mask[c + 1] (tests/test_mise.py)
        mask = np.zeros(values.shape, bool)
        mask[1:, 1:, 1:] = cells
        if not mask.any():
            return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    verts, faces, _, _ = measure.marching_cubes(values, level, mask=mask)
    # scikit-image winds faces for values decreasing inward; ours increase inward, so flip.
    return verts - float(pad), np.ascontiguousarray(faces[:, ::-1]).astype(np.int64)


# Index coordinates within this of an integer count as on the grid line (vertices come back through world units).
_ON_GRID_TOL = 1e-6


def grid_normals(values: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Outward unit normals at surface points from the grid's own values: -grad / |grad| by differences.

    values: (n0, n1, n2) a field on the grid, larger inside, NaN where not evaluated (the finest grid of
    :func:`extract_isosurface`); points: (V, 3) in index coordinates, each on a grid edge (marching cubes
    vertices) -> (V, 3) float32, a zero row where the differences are not available.

    A vertex on the edge from grid point a to b (at fraction t) takes the central differences at a and
    b (one-sided where a neighbour was not evaluated), blended by t (Lorensen and Cline's gradient
    normals). Taking the secant v(b) - v(a) along the edge's own axis instead showed terraces, one per
    grid layer, in renders of the default model's samples; the blend of central differences does not.
    The grid points read are the corners of the cells around the edge (which the surface crosses, so
    tracked MISE evaluates them) and, along the edge's axis, one beyond a and b (one-sided where not).
    """
    points = np.asarray(points, np.float64)
    if len(points) == 0:
        return np.zeros((0, 3), np.float32)
    shape = np.array(values.shape)
    nearest = np.rint(points)
    off = np.abs(points - nearest)
    on_grid = off < _ON_GRID_TOL
    base = np.where(on_grid, nearest, np.floor(points)).astype(np.int64)
    axis = np.where(on_grid.all(1), 0, np.argmax(np.where(on_grid, -1.0, off), axis=1))
    rows = np.arange(len(points))
    t = np.where(on_grid.all(1), 0.0, points[rows, axis] - base[rows, axis])
    base = np.clip(base, 0, shape - 1)
    tip = base.copy()
    tip[rows, axis] = np.minimum(base[rows, axis] + 1, shape[axis] - 1)
    at_base = _point_gradient(values, base)
    blended = (1.0 - t)[:, None] * at_base + t[:, None] * _point_gradient(values, tip)
    grad = np.where(t[:, None] > 0, blended, at_base)  # a vertex on a grid point: no weight (nor NaN) from the tip
    length = np.linalg.norm(grad, axis=1, keepdims=True)
    good = np.isfinite(length[:, 0]) & (length[:, 0] > 0)
    out = np.zeros((len(points), 3), np.float32)
    out[good] = -grad[good] / length[good]
    return out


def _point_gradient(values: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Differences of the grid values at grid points idx (V, 3) along each axis -> (V, 3), in value units per cell:
    central where both neighbours are known, one-sided where one is, NaN where neither."""
    shape = np.array(values.shape)
    flat_values = values.reshape(-1)
    strides = _c_strides(values.shape)
    flat = idx @ strides
    centre = flat_values[flat].astype(np.float64)
    out = np.full((len(idx), 3), np.nan)
    for axis in range(3):
        hi = np.where(idx[:, axis] < shape[axis] - 1, flat_values[np.minimum(flat + strides[axis], flat_values.size - 1)],
                      np.nan).astype(np.float64)
        lo = np.where(idx[:, axis] > 0, flat_values[np.maximum(flat - strides[axis], 0)], np.nan).astype(np.float64)
        has_hi, has_lo = np.isfinite(hi), np.isfinite(lo)
        out[:, axis] = np.where(has_hi & has_lo, 0.5 * (hi - lo), np.where(has_hi, hi - centre, centre - lo))
    return out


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
    used = np.flatnonzero(np.bincount(keep_faces.reshape(-1), minlength=n))  # sorted, as np.unique
    remap = np.full(n, -1, np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[keep_faces]

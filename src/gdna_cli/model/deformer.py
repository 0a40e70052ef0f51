"""Forward skinning and its inversion: posed points -> canonical correspondences.

Pure functions over tensors, no I/O (SNARF, Chen et al. 2021; Fast-SNARF, Chen et al. 2023):
- the forward map d(x) = sum_i w_i(x) B_i x of canonical points, with skinning weights w from a
  field (MLP) or from a voxel grid of it;
- roots of d(x) = x' by batched Broyden iterations from the rigid inverses of a few bones,
  vectorised over subjects, points and candidates;
- gradients through the roots by implicit differentiation:
  x* = x*.detach() - J^-1 (d(x*) - d(x*).detach()), J = dd/dx at the root;
- posed normals n' = (sum_i w_i R_i)^-T n.

Shapes: B subjects, N points, K candidates per point, J bones, G = D*H*W grid voxels.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F

from gdna_cli.model.grids import grid_points, sample_rows

# A skinning field: canonical points (M, 3) and the subject of each row (M,) -> weights (M, J).
WeightsFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
# Blended transforms at canonical points: (M, 3), subject (M,) -> (M, 3, 4).
BlendedFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclasses.dataclass(frozen=True)
class BroydenConfig:
    """Root finding settings. Defaults: Fast-SNARF (10 iterations, 1e-4, diverge 0.5); SNARF uses 50, 1e-5, 1."""

    max_iter: int = 10
    tol: float = 1e-4  # converged when |d(x) - x'| < tol (m in normalised units of the caller)
    diverge: float = 0.5  # dropped when |d(x) - x'| stays above this
    # A denominator below this in the Broyden update skips the update (a degenerate step).
    eps: float = 1e-9
    # Ours (issue 21): rows per independent Broyden run on the CPU, the runs spread over Python threads
    # (gdna_cli.threads), so that a chunk's working set stays in the caches instead of streaming (9, M) tensors
    # through memory at every elementwise step; rows are independent, so the roots are bitwise the same. The
    # 100k-point x 9-bone grid search of benchmarks/deformer.py (900k rows, 2 threads) took a median 2.67 s
    # in chunks of 65536 against 3.56 s as one run (5 runs each, interleaved; the refinement on the MLP, 144k
    # rows, was alike: 1.69 and 1.68 s); the whole benchmark, best of 3, 4.45 s against 5.23 s before
    # (docs/speed.md; this machine's timings vary by up to 2x). Accelerators run all rows at once.
    chunk: int = 65536


# --------------------------------------------------------------------------------------
# Linear blend skinning pieces
# --------------------------------------------------------------------------------------


def blend_transforms(weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Per-point blended transforms. weights: (B, M, J); transforms: (B, J, 4, 4) -> (B, M, 3, 4)."""
    return torch.einsum("bmj,bjrc->bmrc", weights, transforms[:, :, :3, :])


def matvec(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """m: (..., 3, 3); v: (..., 3) -> (..., 3). A batched matmul: 3x faster on the CPU than a broadcast product and sum."""
    return (m @ v[..., None])[..., 0]


def inverse3x3(m: torch.Tensor) -> torch.Tensor:
    """m: (..., 3, 3) -> (..., 3, 3) inverses by the adjugate over the determinant, on
    contiguous component rows: ~1.6x faster than torch.linalg.inv for many small matrices on
    the CPU. A singular matrix gives inf/nan rather than an error (its Broyden row then stops)."""
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m.reshape(-1, 9).T.contiguous()
    cof = torch.stack([m11 * m22 - m12 * m21, m02 * m21 - m01 * m22, m01 * m12 - m02 * m11,
                       m12 * m20 - m10 * m22, m00 * m22 - m02 * m20, m02 * m10 - m00 * m12,
                       m10 * m21 - m11 * m20, m01 * m20 - m00 * m21, m00 * m11 - m01 * m10])
    det = m00 * cof[0] + m01 * cof[3] + m02 * cof[6]
    return (cof / det).T.reshape(m.shape)


def apply_affine(blended: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """blended: (..., 3, 4); x: (..., 3) -> (..., 3)."""
    return matvec(blended[..., :3], x) + blended[..., 3]


def skin_points(x: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """d(x): x (B, M, 3), weights (B, M, J), transforms (B, J, 4, 4) -> (B, M, 3)."""
    return apply_affine(blend_transforms(weights, transforms), x)


def skin_normals(normals: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
    """Posed normals n' = (sum_i w_i R_i)^-T n, unit length. normals: (B, M, 3) -> (B, M, 3).

    As in SNARF and gDNA, the variation of the weights is ignored: exact where the weights are
    locally constant (see :func:`normals_from_jacobian` for the exact version).
    """
    rot = blend_transforms(weights, transforms)[..., :3]
    n = torch.linalg.solve(rot.transpose(-1, -2), normals[..., None])[..., 0]
    return F.normalize(n, dim=-1)


# --------------------------------------------------------------------------------------
# Voxelised skinning (Fast-SNARF)
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class SkinningGrid:
    """Blended transforms on a voxel grid over a box, evaluated once per subject and step.

    rows: (B * D * H * W, 12) the 3x4 blended transform per voxel, and weight_rows: (B * D * H * W, J) the skinning
    weights, both in :func:`~gdna_cli.model.grids.voxel_rows` order (subject, z, y, x): one gather for all subjects'
    points, and no (B, C, D, H, W) copies of either to make and transpose back every training step (about 45 ms of
    a 1.1 s cpu-small step by torch.profiler, 2026-12-18); shape: (D, H, W); box_min, box_max: (3,) the grid's
    extent (x along W, y along H, z along D). ``blended`` and ``weights`` are their (B, C, D, H, W) views.
    """

    rows: torch.Tensor
    weight_rows: torch.Tensor
    shape: tuple[int, int, int]
    box_min: torch.Tensor
    box_max: torch.Tensor

    @property
    def subjects(self) -> int:
        return len(self.rows) // math.prod(self.shape)

    @property
    def blended(self) -> torch.Tensor:
        """(B, 12, D, H, W), a view of ``rows``."""
        return self._volume(self.rows)

    @property
    def weights(self) -> torch.Tensor:
        """(B, J, D, H, W), a view of ``weight_rows``."""
        return self._volume(self.weight_rows)

    def _volume(self, rows: torch.Tensor) -> torch.Tensor:
        return rows.view(self.subjects, *self.shape, rows.shape[-1]).permute(0, 4, 1, 2, 3)


def per_subject(subject: torch.Tensor):
    """Yield (subject index, row indices) for rows grouped by subject. subject: (M,) long."""
    for s in torch.unique(subject).tolist():
        yield s, (subject == s).nonzero(as_tuple=True)[0]


def blend_rows(weights: torch.Tensor, transforms: torch.Tensor, subject: torch.Tensor) -> torch.Tensor:
    """Blended transforms per row. weights: (M, J); transforms: (B, J, 4, 4); subject: (M,) -> (M, 3, 4)."""
    flat = transforms[:, :, :3, :].reshape(transforms.shape[0], transforms.shape[1], 12)
    if len(flat) == 1:  # one subject: no grouping (torch.unique and an index_put cost 3 % of a refinement)
        return (weights @ flat[0]).view(-1, 3, 4)
    out = weights.new_empty(len(weights), 3, 4)
    for s, rows in per_subject(subject):
        out[rows] = (weights[rows] @ flat[s]).reshape(-1, 3, 4)
    return out


def grid_blended_fn(grid: SkinningGrid) -> BlendedFn:
    """Blended transforms looked up in the voxel grid (Fast-SNARF)."""

    single = grid.subjects == 1

    def fn(x: torch.Tensor, subject: torch.Tensor) -> torch.Tensor:
        rows = sample_rows(grid.rows, grid.shape, x, None if single else subject, grid.box_min, grid.box_max)
        # as a view of a (12, M) tensor: Broyden reads the components as contiguous rows (0.48 s for the benchmark's
        # search against 0.54 s on the (M, 12) rows, and 0.64 s with grid_sample's 3D lookup)
        return rows.T.contiguous().T.view(-1, 3, 4)

    return fn


def field_blended_fn(weights_fn: WeightsFn, transforms: torch.Tensor) -> BlendedFn:
    """Blended transforms from the skinning field itself at every call (the SNARF-style search)."""

    def fn(x: torch.Tensor, subject: torch.Tensor) -> torch.Tensor:
        return blend_rows(chunked_rows(weights_fn, x, subject), transforms, subject)

    return fn


# Rows per skinning-field call when filling a grid or polishing: the activations of a 64-wide MLP
# then stay in the CPU's caches (measured: 2.3x faster than one call over 8 subjects' grids).
FIELD_CHUNK = 32768


def chunked_rows(fn: WeightsFn, x: torch.Tensor, subject: torch.Tensor, chunk: int = FIELD_CHUNK) -> torch.Tensor:
    """fn(x, subject) evaluated ``chunk`` rows at a time. x: (M, 3); subject: (M,) -> (M, ...)."""
    if len(x) <= chunk:
        return fn(x, subject)
    return torch.cat([fn(x[i : i + chunk], subject[i : i + chunk]) for i in range(0, len(x), chunk)])


# Rows per skinning-field call when a grid is filled over Python threads (:func:`threaded_rows`).
THREADED_FIELD_CHUNK = 16384


def threaded_rows(fn: WeightsFn, x: torch.Tensor, subject: torch.Tensor, chunk: int = THREADED_FIELD_CHUNK) -> torch.Tensor:
    """:func:`chunked_rows` with the chunks spread over Python threads on one intra-op thread each (on the CPU): no
    OpenMP barrier after each of the field's many elementwise operators. 8 cpu-small grids (221k rows): 296 -> 274 ms
    on the 2-core Zen 3 guest (medians of 7, 2026-12-18). The chunks do not depend on the thread count, and every
    row's result equals chunked_rows' (checked: equal to the bit there)."""
    from gdna_cli.threads import run_chunks, worker_count

    if x.device.type != "cpu" or len(x) <= chunk:
        return chunked_rows(fn, x, subject)
    parts: list[torch.Tensor | None] = [None] * -(-len(x) // chunk)

    def part(start: int, stop: int) -> None:
        parts[start // chunk] = fn(x[start:stop], subject[start:stop])

    run_chunks(part, len(x), chunk, worker_count())
    return torch.cat(parts)


@dataclasses.dataclass
class GridBand:
    """The voxels of a batch's skinning grids at which the field is evaluated: rows (K,) into the (B G) voxels, and
    for every voxel the evaluated one it takes its weights from, source (B G,) as positions in ``rows``."""

    rows: torch.Tensor
    source: torch.Tensor


def voxel_band(grid: np.ndarray, vertices: np.ndarray, band: float) -> tuple[np.ndarray, np.ndarray]:
    """The voxels within ``band`` of a body (at least the nearest one), and each voxel's nearest of them.

    grid: (G, 3) voxel centres; vertices: (V, 3) the subject's canonical body -> rows (K,), source (G,)."""
    from scipy.spatial import cKDTree

    distance = cKDTree(vertices).query(grid)[0]
    rows = np.flatnonzero(distance < band)
    if len(rows) == 0:
        rows = np.array([int(distance.argmin())])
    return rows, rows[cKDTree(grid[rows]).query(grid)[1]]


def stack_bands(bands: list[tuple[np.ndarray, np.ndarray]], voxels: int, device: torch.device) -> GridBand:
    """One GridBand for a batch from its subjects' :func:`voxel_band` (each over ``voxels`` voxels)."""
    rows = np.concatenate([r + i * voxels for i, (r, _) in enumerate(bands)])
    source = np.searchsorted(rows, np.concatenate([s + i * voxels for i, (_, s) in enumerate(bands)]))  # rows: sorted
    return GridBand(torch.from_numpy(rows).to(device), torch.from_numpy(source).to(device))


def build_skinning_grid(
    weights_fn: WeightsFn, transforms: torch.Tensor, box_min: torch.Tensor, box_max: torch.Tensor, shape: tuple[int, int, int],
    band: GridBand | None = None,
) -> SkinningGrid:
    """Evaluate the skinning field on a grid once per subject and precompute blended transforms.

    transforms: (B, J, 4, 4); box: (3,) corners; shape: (D, H, W) voxels along z, y, x. band: evaluate the
    field only at band.rows, every other voxel taking its source voxel's weights (None: at every voxel).
    """
    if min(shape) < 2:
        raise ValueError(f"a skinning grid needs at least 2 voxels per side, got {tuple(shape)}")
    b = transforms.shape[0]
    pts = grid_points(box_min, box_max, shape)  # (G, 3)
    g = len(pts)
    if band is None:
        subject = torch.arange(b, device=pts.device).repeat_interleave(g)
        w = threaded_rows(weights_fn, pts.repeat(b, 1), subject)  # (B*G, J)
    else:
        w = threaded_rows(weights_fn, pts[band.rows % g], band.rows // g)[band.source]
    # each subject's voxels are one block of rows: one batched product (13.8 -> 3.3 ms for 8 cpu-small grids
    # against blend_rows' grouping by subject)
    flat = transforms[:, :, :3, :].reshape(b, transforms.shape[1], 12)
    blended = torch.bmm(w.view(b, g, -1), flat).view(b * g, 12)
    return SkinningGrid(blended, w, tuple(shape), box_min, box_max)


# --------------------------------------------------------------------------------------
# Root finding
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class Roots:
    """Canonical correspondences of posed points.

    x: (B, N, K, 3) roots per candidate; valid: (B, N, K) converged; jac_inv: (B, N, K, 3, 3)
    the inverse Jacobian of d at the roots (Broyden's final estimate); iterations: int.
    """

    x: torch.Tensor
    valid: torch.Tensor
    jac_inv: torch.Tensor
    iterations: int


def rigid_inits(x_posed: torch.Tensor, transforms: torch.Tensor, bones: torch.Tensor) -> torch.Tensor:
    """Initial guesses: each posed point mapped back by the rigid inverse of each candidate bone.

    x_posed: (B, N, 3); transforms: (B, J, 4, 4); bones: (K,) -> (B, N, K, 3).
    """
    inv = torch.linalg.inv(transforms[:, bones])  # (B, K, 4, 4)
    # one (N, 3) @ (3, 3K) product per subject (a broadcast batched matmul copied its operands: 37 ms for 100k x 9)
    rot = inv[:, :, :3, :3].permute(0, 3, 1, 2).reshape(len(inv), 3, -1)  # (B, 3, K*3): [b, j, k*3 + i] = R_k[i, j]
    return (x_posed @ rot).view(*x_posed.shape[:2], -1, 3) + inv[:, None, :, :3, 3]


def search_roots(
    x_posed: torch.Tensor,
    transforms: torch.Tensor,
    init_bones: torch.Tensor,
    blended_fn: BlendedFn,
    config: BroydenConfig,
) -> Roots:
    """Canonical roots of d(x) = x' from rigid inits, without gradients.

    x_posed: (B, N, 3); transforms: (B, J, 4, 4); init_bones: (K,);
    blended_fn(x (M, 3), subject (M,) long) -> (M, 3, 4) blended transforms at x (the grid
    lookup for Fast-SNARF, or the skinning MLP for the SNARF-style search).
    """
    b, n, _ = x_posed.shape
    k = init_bones.numel()
    with torch.no_grad():
        x0 = rigid_inits(x_posed, transforms, init_bones).reshape(-1, 3)  # (B*N*K, 3)
        target = x_posed[:, :, None, :].expand(b, n, k, 3).reshape(-1, 3)
        subject = torch.arange(b, device=x_posed.device).repeat_interleave(n * k)
        # Start from the inverse of the blended rotation at the init (jac_inv0 None: the exact Jacobian when
        # the weights are locally constant).
        x, conv, jac_inv, iters = broyden_rows(x0, None, target, subject, blended_fn, config)
    return Roots(x.reshape(b, n, k, 3), conv.reshape(b, n, k), jac_inv.reshape(b, n, k, 3, 3), iters)


def broyden_rows(
    x0: torch.Tensor,
    jac_inv0: torch.Tensor | None,
    target: torch.Tensor,
    subject: torch.Tensor,
    blended_fn: BlendedFn,
    config: BroydenConfig,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """:func:`broyden` on chunks of at most ``config.chunk`` rows, each run on its own, the chunks spread over Python
    threads on the CPU (one run elsewhere). Rows do not interact, so the results are :func:`broyden`'s on all rows
    at once, for any chunk size and thread count. Shapes as :func:`broyden`; iterations: the most any chunk ran."""
    from gdna_cli.threads import paired_chunk, run_chunks, worker_count

    m = len(x0)
    if x0.device.type != "cpu" or m <= config.chunk:
        return broyden(x0, jac_inv0, target, subject, blended_fn, config)
    # an even number of equal runs of at most config.chunk rows: 144k rows as 4 runs of 36k on 2 threads, not
    # 65536 + 65536 + 13079 (one thread idle for a third of the time)
    chunk = paired_chunk(m, config.chunk, config.chunk // 2)
    x, jac_inv = torch.empty_like(x0), x0.new_empty(m, 3, 3)
    conv = torch.empty(m, dtype=torch.bool, device=x0.device)
    iterations = []

    def part(s: int, e: int) -> None:
        j0 = None if jac_inv0 is None else jac_inv0[s:e]
        xs, cs, js, it = broyden(x0[s:e], j0, target[s:e], subject[s:e], blended_fn, config)
        x[s:e], conv[s:e], jac_inv[s:e] = xs, cs, js
        iterations.append(it)

    run_chunks(part, m, chunk, worker_count())
    return x, conv, jac_inv, max(iterations)


def broyden(
    x0: torch.Tensor,
    jac_inv0: torch.Tensor | None,
    target: torch.Tensor,
    subject: torch.Tensor,
    blended_fn: BlendedFn,
    config: BroydenConfig,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Batched Broyden ("good" update) for d(x) - x' = 0, one 3D system per row.

    x0: (M, 3) starts; jac_inv0: (M, 3, 3), or None for the inverse of the blended rotation at x0;
    target: (M, 3) posed points; subject: (M,) the subject of each row; blended_fn(x, subject) ->
    (M, 3, 4). Returns roots (M, 3), converged (M,), the final inverse Jacobians (M, 3, 3) and the
    iterations run. Each iteration evaluates only the rows still running, so converged and
    diverged rows cost nothing more.

    The rows' vectors and matrices are held by component, (3, M) and (9, M): the 3x3 products
    are then a few elementwise passes over contiguous rows instead of millions of tiny matrix
    products (measured: the search ~1.6x faster on the CPU, see benchmarks/deformer.py).
    """
    blended0 = blended_fn(x0, subject)
    jac_inv0 = inverse3x3(blended0[..., :3]) if jac_inv0 is None else jac_inv0
    x = x0.T.contiguous()  # (3, M)
    jac_inv = jac_inv0.reshape(-1, 9).T.contiguous()  # (9, M), row-major components
    target = target.T.contiguous()
    g = _residual(blended0, x, target)
    norm = _column_norm(g)

    def running(nrm: torch.Tensor) -> torch.Tensor:  # NaN and inf fail both comparisons
        return (nrm >= config.tol) & (nrm <= config.diverge)

    # The working set holds only the rows still running; finished rows are written back once.
    idx = running(norm).nonzero(as_tuple=True)[0]
    xa, ja, ga, ta = (t.index_select(1, idx) for t in (x, jac_inv, g, target))
    sa = subject.index_select(0, idx)
    iters = 0
    for step in range(1, config.max_iter + 1):
        if idx.numel() == 0:
            break
        iters = step
        dx = -_matvec(ja, ga)
        xn = xa + dx
        gn = _residual(blended_fn(xn.T, sa), xn, ta)
        j_dg = _matvec(ja, gn - ga)
        denom = (dx * j_dg).sum(0)
        ok = denom.abs() > config.eps
        u = torch.where(ok, (dx - j_dg) / torch.where(ok, denom, torch.ones_like(denom)), torch.zeros_like(dx))
        dx_j = (ja.view(3, 3, -1) * dx[:, None]).sum(0)  # dx^T J^-1: (3, M)
        ja = ja + (u[:, None] * dx_j[None]).reshape(9, -1)  # J^-1 + u (dx^T J^-1)
        nrm = _column_norm(gn)
        go = running(nrm)
        if not bool(go.all()):  # (index_select is ~3x faster than boolean-mask indexing here)
            done, keep = (~go).nonzero(as_tuple=True)[0], go.nonzero(as_tuple=True)[0]
            rows = idx.index_select(0, done)
            x.index_copy_(1, rows, xn.index_select(1, done))
            jac_inv.index_copy_(1, rows, ja.index_select(1, done))
            norm.index_copy_(0, rows, nrm.index_select(0, done))
            idx, sa = idx.index_select(0, keep), sa.index_select(0, keep)
            xn, ja, gn, ta = (t.index_select(1, keep) for t in (xn, ja, gn, ta))
        xa, ga = xn, gn
    if idx.numel():  # rows still running after max_iter
        x.index_copy_(1, idx, xa)
        jac_inv.index_copy_(1, idx, ja)
        norm.index_copy_(0, idx, _column_norm(ga))
    return x.T.contiguous(), norm < config.tol, jac_inv.T.reshape(-1, 3, 3).contiguous(), iters


def _matvec(m: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Per-row 3x3 products by component. m: (9, M) row-major; v: (3, M) -> (3, M)."""
    return (m.view(3, 3, -1) * v[None]).sum(1)


def _column_norm(v: torch.Tensor) -> torch.Tensor:
    """Euclidean length of each column. v: (3, M) -> (M,). Two fused multiply-adds and a square root: on the CPU,
    ``v.norm(dim=0)`` reduces across rows on a slow path (measured: 6.9 ms against 0.08 ms for M = 65536)."""
    return (v[0] * v[0]).addcmul_(v[1], v[1]).addcmul_(v[2], v[2]).sqrt_()


def _residual(blended: torch.Tensor, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """d(x) - x' by component. blended: (M, 3, 4) (a view of a (12, M) tensor costs no copy); x, target: (3, M) -> (3, M)."""
    a = blended.permute(1, 2, 0)  # (3, 4, M)
    return (a[:, :3] * x[None]).sum(1) + a[:, 3] - target


def refine_roots(roots: Roots, x_posed: torch.Tensor, weights_fn: WeightsFn, transforms: torch.Tensor,
                 config: BroydenConfig, duplicate_tol: float | None = None) -> Roots:
    """Broyden continued on the skinning field itself from the converged roots of a grid search.

    The grid's roots are a few mm off the field's where the weights change faster than a voxel;
    from there, with Broyden's final J^-1 as the start, a few field iterations converge, and only
    the rows still above ``config.tol`` are evaluated again. A root is valid when it converged on
    the field. With ``duplicate_tol``, a root that repeats an earlier candidate's (within the
    tolerance) is not refined again but takes that candidate's result. x_posed: (B, N, 3);
    returns new Roots.
    """
    b, n, k, _ = roots.x.shape
    rep = None if duplicate_tol is None else root_representatives(roots.x, roots.valid, duplicate_tol)
    refine = roots.valid if rep is None else roots.valid & is_representative(rep)
    rows = refine.reshape(-1).nonzero(as_tuple=True)[0]
    subject = torch.arange(b, device=x_posed.device).repeat_interleave(n * k)[rows]
    target = x_posed[:, :, None, :].expand(b, n, k, 3).reshape(-1, 3)[rows]
    x, converged, jac_inv, iters = broyden_rows(roots.x.reshape(-1, 3)[rows], roots.jac_inv.reshape(-1, 3, 3)[rows],
                                                target, subject, field_blended_fn(weights_fn, transforms), config)
    out_x, out_j = roots.x.reshape(-1, 3).clone(), roots.jac_inv.reshape(-1, 9).clone()
    valid = torch.zeros(b * n * k, dtype=torch.bool, device=x.device)
    out_x[rows], out_j[rows], valid[rows] = x, jac_inv.reshape(-1, 9), converged
    if rep is not None:  # valid repeats take their representative's result (rows only: 0.04 s of 0.6 s for 900k)
        repeats = (roots.valid & ~refine).reshape(-1).nonzero(as_tuple=True)[0]
        source = repeats - repeats % k + rep.reshape(-1)[repeats]
        out_x[repeats], out_j[repeats], valid[repeats] = out_x[source], out_j[source], valid[source]
    return Roots(out_x.reshape(b, n, k, 3), valid.reshape(b, n, k), out_j.reshape(b, n, k, 3, 3), iters)


def root_representatives(x: torch.Tensor, valid: torch.Tensor, tol: float) -> torch.Tensor:
    """For each candidate, the first valid candidate of the same point whose root lies within ``tol`` (itself if none).

    x: (B, N, K, 3); valid: (B, N, K) -> (B, N, K) long candidate indices.
    """
    b, n, k, _ = x.shape
    xc = x.permute(2, 3, 0, 1).contiguous()  # (K, 3, B, N): each candidate's components as contiguous rows
    first = []
    for j in range(k):  # the K (K - 1) / 2 pairs by component rows: 3x faster than cdist's (B, N, K, K) here
        rep = torch.full((b, n), j, dtype=torch.long, device=x.device)
        for i in range(j - 1, -1, -1):  # the earliest close valid candidate wins
            d = xc[j] - xc[i]
            close = (d[0] * d[0]).addcmul_(d[1], d[1]).addcmul_(d[2], d[2]) < tol * tol
            rep = torch.where(close & valid[..., i], i, rep)
        first.append(rep)
    return torch.where(valid, torch.stack(first, -1), torch.arange(k, device=x.device))


def is_representative(rep: torch.Tensor) -> torch.Tensor:
    """rep: (B, N, K) from :func:`root_representatives` -> (B, N, K): the candidate is its own representative."""
    return rep == torch.arange(rep.shape[-1], device=rep.device)


def unique_roots(x: torch.Tensor, valid: torch.Tensor, tol: float) -> torch.Tensor:
    """Drop candidates whose root repeats an earlier valid candidate of the same point.

    Several init bones often converge to the same root; the max over candidates is unchanged
    when each distinct root is evaluated once. x: (B, N, K, 3); valid: (B, N, K) -> (B, N, K).
    """
    return valid & is_representative(root_representatives(x, valid, tol))


def implicit_correction(
    x: torch.Tensor, jac_inv: torch.Tensor | None, subject: torch.Tensor, weights_fn: WeightsFn, transforms: torch.Tensor
) -> torch.Tensor:
    """Roots that carry gradients to the skinning field and the transforms (implicit differentiation).

    x* = x*.detach() - J^-1 (d(x*) - d(x*).detach()), so dx*/dtheta = -J^-1 dd/dtheta.
    x: (M, 3) roots; subject: (M,); jac_inv: (M, 3, 3) Broyden's final estimate (Fast-SNARF;
    free, a few percent off) or None for the inverse of the exact autograd Jacobian (SNARF;
    three more backward passes). A root whose exact Jacobian is singular carries no gradient
    (its correction is zero) instead of stopping the step. Returns (M, 3).
    """
    x = x.detach()
    if jac_inv is None:
        inverse, info = torch.linalg.inv_ex(jacobian(weights_fn, transforms, x, subject))
        jac_inv = torch.where((info == 0)[:, None, None], inverse, torch.zeros_like(inverse))
    d = apply_affine(blend_rows(weights_fn(x, subject), transforms, subject), x)  # differentiable
    return x - (jac_inv.detach() @ (d - d.detach())[..., None])[..., 0]


def attach_gradients(
    roots: Roots, weights_fn: WeightsFn, transforms: torch.Tensor, exact_jacobian: bool = False
) -> torch.Tensor:
    """:func:`implicit_correction` for every candidate of a :class:`Roots`. Returns (B, N, K, 3)."""
    b, n, k, _ = roots.x.shape
    subject = torch.arange(b, device=roots.x.device).repeat_interleave(n * k)
    jac_inv = None if exact_jacobian else roots.jac_inv.reshape(-1, 3, 3)
    return implicit_correction(roots.x.reshape(-1, 3), jac_inv, subject, weights_fn, transforms).reshape(b, n, k, 3)


def normals_from_jacobian(normals: torch.Tensor, jac: torch.Tensor) -> torch.Tensor:
    """Exact posed normals J^-T n (unit), including the weights' variation. (M, 3), (M, 3, 3) -> (M, 3)."""
    return F.normalize(torch.linalg.solve(jac.transpose(-1, -2), normals[..., None])[..., 0], dim=-1)


def jacobian(weights_fn: WeightsFn, transforms: torch.Tensor, x: torch.Tensor, subject: torch.Tensor) -> torch.Tensor:
    """The exact Jacobian dd/dx (M, 3, 3) at canonical points x (M, 3), by autograd."""
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        d = apply_affine(blend_rows(weights_fn(x, subject), transforms, subject), x)
        rows = [torch.autograd.grad(d[:, i].sum(), x, retain_graph=i < 2)[0] for i in range(3)]
    return torch.stack(rows, dim=-2)

"""Generation metrics on sets of shapes given as point sets: spread, MMD-CD, COV-CD and 1-NNA-CD.

Definitions (issue 17; MMD, COV and 1-NNA as in PointFlow, Yang et al. 2019, with the per-shape
bounding-box normalisation of its later use, e.g. LION):

- **normalisation** (:func:`normalize_bbox`): each shape is translated so that its bounding-box
  centre is the origin and scaled by the half of its longest box side, into [-1, 1]^3 (aspect
  kept).
- **Chamfer distance** (:func:`chamfer`): CD(X, Y) = mean_x min_y |x - y|^2 + mean_y min_x |x - y|^2,
  squared nearest distances averaged over each set's points and summed over both directions.
- **spread** (:func:`spread`): the mean of CD over all unordered pairs of a set's shapes, x 1e3
  (4096 points per mesh in ``gdna eval generation``). Higher: more varied.
- With a sample set S (n shapes) against a reference set R (m shapes; 2048 points each):
  - **MMD-CD** (:func:`mmd_cov`): mean over r in R of min over s in S of CD(r, s). Lower: every
    reference shape has a close sample (fidelity).
  - **COV-CD**: the fraction of R that is the nearest reference of at least one sample. Higher: the
    samples cover the references (no mode collapse); 100 % when every reference is some sample's
    nearest.
  - **1-NNA-CD** (:func:`one_nna`): the leave-one-out accuracy of the 1-nearest-neighbour classifier
    that tells S from R over S + R. 50 % is ideal (the sets are indistinguishable); 100 %: the
    sets are apart; below 50 %: samples sit on top of references (memorisation; 0 % for copies).

Point sets are (B, N, 3) tensors or arrays (every shape with the same N); distances are computed in
float32 with matrix products, in chunks of shape pairs.
"""

from __future__ import annotations

import numpy as np
import torch

SPREAD_POINTS = 4096  # points per mesh for spread (issue 17)
METRIC_POINTS = 2048  # points per mesh for MMD, COV, 1-NNA (PointFlow)
SPREAD_SCALE = 1e3  # spread and MMD are reported x 1e3
# Distance-matrix entries per chunk of shape pairs (128 MB of float32).
CHUNK_ENTRIES = 1 << 25


def _as_tensor(points) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(points) if not isinstance(points, torch.Tensor) else points)
    return t.to(torch.float32)


def normalize_bbox(points):
    """Each shape into [-1, 1]^3 by its own bounding box: (p - centre) / (longest side / 2).

    points: (..., N, 3) array or tensor -> the same type and shape (float32 for tensors, float64 for arrays).
    A shape with a zero-size box is only centred.
    """
    is_np = not isinstance(points, torch.Tensor)
    p = torch.as_tensor(np.asarray(points, np.float64)) if is_np else points.float()
    lo, hi = p.amin(-2, keepdim=True), p.amax(-2, keepdim=True)
    centre = (lo + hi) / 2
    half = ((hi - lo).amax(-1, keepdim=True) / 2)
    out = (p - centre) / torch.where(half > 0, half, torch.ones_like(half))
    return out.numpy() if is_np else out


def _sq_dists(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances (P, N, M) between batches of point sets a (P, N, 3), b (P, M, 3)."""
    aa = (a * a).sum(-1, keepdim=True)  # (P, N, 1)
    bb = (b * b).sum(-1)[:, None, :]  # (P, 1, M)
    return torch.baddbmm(aa + bb, a, b.transpose(1, 2), alpha=-2.0).clamp_min_(0.0)


def _chamfer_pairs(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """CD of paired point sets: a (P, N, 3), b (P, M, 3) -> (P,)."""
    d = _sq_dists(a, b)
    return d.amin(2).mean(1) + d.amin(1).mean(1)


def chamfer(x, y) -> float:
    """CD(X, Y) of two point sets: x (N, 3), y (M, 3) -> float (squared units)."""
    return float(_chamfer_pairs(_as_tensor(x)[None], _as_tensor(y)[None])[0])


def pairwise_chamfer(a, b=None, chunk_entries: int = CHUNK_ENTRIES) -> torch.Tensor:
    """CD between every shape of a (n, N, 3) and every shape of b (m, M, 3) -> (n, m) float32.

    Without b: the symmetric (n, n) matrix of a against itself (each unordered pair computed once,
    zero diagonal).
    """
    a = _as_tensor(a)
    sym = b is None
    b = a if sym else _as_tensor(b)
    n, m = len(a), len(b)
    out = torch.zeros(n, m)
    if sym:
        ii, jj = torch.triu_indices(n, n, offset=1)
    else:
        ii, jj = torch.meshgrid(torch.arange(n), torch.arange(m), indexing="ij")
        ii, jj = ii.reshape(-1), jj.reshape(-1)
    per_pair = a.shape[1] * b.shape[1]
    step = max(1, chunk_entries // max(per_pair, 1))
    with torch.inference_mode():
        for s in range(0, len(ii), step):
            i, j = ii[s:s + step], jj[s:s + step]
            out[i, j] = _chamfer_pairs(a[i], b[j])
    if sym:
        out = out + out.T
    return out


def spread(point_sets, scale: float = SPREAD_SCALE) -> float:
    """Mean CD over all unordered pairs of shapes, x scale. point_sets: (n >= 2, N, 3), already normalised."""
    n = len(point_sets)
    if n < 2:
        raise ValueError("spread needs at least two shapes")
    d = pairwise_chamfer(point_sets)
    return float(d.sum() / (n * (n - 1))) * scale


def mmd_cov(d_sr: torch.Tensor) -> tuple[float, float]:
    """(MMD, COV) from the CD matrix d_sr (n samples, m references).

    MMD = mean_r min_s d[s, r] (squared units, not scaled); COV = |{argmin_r d[s, r] : s}| / m, in [0, 1].
    """
    d = torch.as_tensor(d_sr)
    mmd = float(d.amin(0).mean())
    cov = len(torch.unique(d.argmin(1))) / d.shape[1]
    return mmd, cov


def one_nna(d_ss: torch.Tensor, d_sr: torch.Tensor, d_rr: torch.Tensor) -> float:
    """1-NNA accuracy in [0, 1] over S + R from the CD matrices d_ss (n, n), d_sr (n, m), d_rr (m, m).

    Each shape is given the set of its nearest other shape (itself excluded); ties go to the first
    in the order S then R. Returns the fraction of shapes whose nearest other is from their own set.
    """
    d_ss, d_sr, d_rr = (torch.as_tensor(x, dtype=torch.float64) for x in (d_ss, d_sr, d_rr))
    n, m = d_sr.shape
    full = torch.cat([torch.cat([d_ss, d_sr], 1), torch.cat([d_sr.T, d_rr], 1)], 0)
    full.fill_diagonal_(float("inf"))
    label = torch.cat([torch.zeros(n, dtype=torch.bool), torch.ones(m, dtype=torch.bool)])
    nearest = full.argmin(1)
    return float((label[nearest] == label).double().mean())


def generation_metrics(samples, references, *, d_rr: torch.Tensor | None = None) -> dict:
    """MMD-CD (x 1e3), COV-CD (%) and 1-NNA-CD (%) of samples (n, N, 3) against references (m, N, 3).

    Both already normalised (:func:`normalize_bbox`); d_rr: the references' own CD matrix when known.
    """
    d_sr = pairwise_chamfer(samples, references)
    d_ss = pairwise_chamfer(samples)
    d_rr = pairwise_chamfer(references) if d_rr is None else d_rr
    mmd, cov = mmd_cov(d_sr)
    return {"mmd_cd_x1e3": mmd * SPREAD_SCALE, "cov_cd_percent": 100.0 * cov,
            "one_nna_cd_percent": 100.0 * one_nna(d_ss, d_sr, d_rr)}


def sample_surface_points(vertices: np.ndarray, faces: np.ndarray, count: int, rng: np.random.Generator) -> np.ndarray:
    """Area-uniform random points on a triangle mesh. vertices: (V, 3); faces: (F, 3) -> (count, 3) float64."""
    v = np.asarray(vertices, np.float64)
    tri = v[np.asarray(faces, np.int64)]  # (F, 3, 3)
    area = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    cdf = np.cumsum(area)
    face = np.minimum(np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right"), len(tri) - 1)
    r1, r2 = rng.random((2, count))
    s = np.sqrt(r1)
    bary = np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)
    return np.einsum("nk,nkd->nd", bary, tri[face])


def mesh_point_set(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int | list[int] = 0) -> np.ndarray:
    """``count`` surface points of a mesh, normalised into [-1, 1]^3 by their bounding box -> (count, 3) float32."""
    pts = sample_surface_points(vertices, faces, count, np.random.default_rng(seed))
    return normalize_bbox(pts).astype(np.float32)

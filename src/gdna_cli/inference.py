"""Sampling avatars from a model file: latent and body-shape draws, MISE meshing of the canonical
occupancy, skinning weights and normals at the vertices, the avatar file.

Every sample k of a run draws from its own random stream, seeded by (seed, k), so a sample does
not depend on how many others are drawn or on which shard draws it (``--shard i/n``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable
from pathlib import Path
from typing import Literal, get_args

import numpy as np
import torch

from gdna_cli import __version__
from gdna_cli.errors import GdnaError
from gdna_cli.fileio import file_sha256
from gdna_cli.formats.avatar import Avatar, make_avatar
from gdna_cli.model.mise import IsosurfaceStats, extract_isosurface, largest_component

# The sources of the coarse vertex normals (InferenceConfig.normals, gdna sample --normals).
NormalSource = Literal["grid", "field"]
NORMAL_SOURCES = get_args(NormalSource)


@dataclasses.dataclass(frozen=True)
class InferenceConfig:
    """How a canonical mesh is extracted and queried."""

    resolution: int = 256  # finest cells along the canonical box's longest side (the issue: 256^3)
    # MISE starts from base_resolution^3 cells (the reference: 32). Ours: 8, since surface tracking (below) follows
    # the surface from wherever it is found; on the default model v4 at 257^3, 8 needs 69x to 97x fewer queries than
    # dense against 62x to 88x from 16 (benchmarks/mise.py, issue 21), with the dense mesh either way.
    base_resolution: int = 8
    level: float = 0.0  # occupancy logit of the surface: probability 0.5 (reference)
    # Ours (issue 21): MISE evaluates only the children its coarser values predict to hold the surface, and follows
    # the surface across every cell face whose corners straddle the level (gdna_cli.model.mise, track=True). The
    # largest component then is the dense grid's, cell for cell: every cell it crosses is reached from any one.
    track: bool = True
    # Ours: MISE also refines a cell while a corner's |logit| is below logit_band x the cell diagonal (in m),
    # on every level but the last. 0: off (tracking needs no band for the largest component).
    logit_band: float = 0.0
    # Ours: also refine a cell while a corner's |logit| is below lipschitz_band x its largest edge difference,
    # on every level (the cell's own Lipschitz bound; sqrt(3)/2 is exact for it). Without tracking, 0.87 was needed
    # for thin cloth (the fixed band of 20 left 95.7 mm max vertex distance to dense on the default model); with
    # tracking it only seeds parts not connected to the rest, which keep_largest drops: 0 (off).
    lipschitz_band: float = 0.0
    # Points per network call, and the unit of the work split over threads (gdna_cli.threads.run_chunks): on the
    # 2-core CPU one thread ran the default model's occupancy at 19 us a point in chunks of 4096 to 8192, 20 at 2048
    # and 16384, 21.5 at 32768 (issue 21).
    chunk: int = 4096
    # Calls of fewer than twice this many points run as one chunk; above, the chunks come in pairs of equal size
    # (threads.paired_chunk): `gdna sample`'s 40 to 60 MISE calls per avatar then keep both cores busy.
    smallest_chunk: int = 512
    bf16: bool = False  # bf16 autocast for occupancy queries (CPU or CUDA); normals and weights stay float32
    # Where the vertex normals come from (ours, issue 21). "grid": differences of MISE's own finest values
    # (gdna_cli.model.mise.grid_normals; no network query). "field": the occupancy network's gradient by autograd
    # at every vertex, a forward and a backward pass each: 1.82 of 5.66 s per avatar of the default model v4 at
    # 256^3 on the 2-core CPU (benchmarks/sample.py, docs/speed.md). Either way, a vertex whose normal is missing
    # or points into the mesh takes the mesh's. A model with a detail network always takes "field" under its
    # detail normals (the coarse normals it was trained on).
    normals: NormalSource = "grid"
    keep_largest: bool = True  # keep the largest connected component (the issue)
    # Ours: MISE's grid reaches at least this far (m) above the model's box, in whole base cells (the box's grid points
    # stay where they were). The box's top is 1.15 m above the rest root, and the heads of tall people reach past it:
    # 10 % of the default model's training people by up to 4.3 cm, and 4 of its first 32 samples (seed 0) and 4 of the
    # 20 fits of held-out 4321 came out with a flat cut across the head (sample 31 at the eyes; its head reaches
    # 14 cm above the box when the grid goes on).
    top_padding: float = 0.25
    # A sampled body shape is clipped into [0, 1] (Anny's phenotype range).
    betas_range: tuple[float, float] = (0.0, 1.0)


def native_bf16(device: torch.device, cpuinfo: Path = Path("/proc/cpuinfo")) -> bool:
    """Whether bf16 autocast is fast on this device: a CUDA GPU with bf16, or a CPU with AMX-BF16 or AVX512-BF16."""
    if device.type == "cuda":
        return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    try:
        flags = cpuinfo.read_text()
    except OSError:  # not Linux: stay with float32
        return False
    return "amx_bf16" in flags or "avx512_bf16" in flags


def mise_steps(config: InferenceConfig) -> int:
    """Subdivision steps from the base to the final resolution; one-line GdnaError unless a power-of-two multiple."""
    ratio = config.resolution / config.base_resolution
    steps = round(math.log2(ratio)) if ratio >= 1 else -1
    if steps < 0 or config.base_resolution * 2**steps != config.resolution:
        raise GdnaError(f"--resolution {config.resolution}: must be {config.base_resolution} times a power of two "
                        f"({', '.join(str(config.base_resolution * 2**k) for k in range(5))})")
    return steps


def model_id(path: Path) -> str:
    """'<file name> sha256:<first 16 hex digits>' of a model file: which model made an avatar."""
    return f"{Path(path).name} sha256:{file_sha256(path)[:16]}"


# --------------------------------------------------------------------------------------
# Random draws
# --------------------------------------------------------------------------------------


def sample_rng(seed: int, index: int) -> np.random.Generator:
    """The random stream of sample ``index`` of a run with ``seed``: its z_shape and body shape (and, for a model
    without a detail network, the z_detail it records, drawn between the two)."""
    return np.random.default_rng([int(seed), int(index)])


# The third seed word of the detail codes' stream (sample_rng's is absent).
DETAIL_STREAM = 1


def detail_rng(seed: int, index: int) -> np.random.Generator:
    """The random stream of sample ``index``'s z_detail when the model has a detail network: apart from the shape's,
    so that the shape draws take the same numbers with and without detail (stage one leaves z_detail at zero, so its
    prior has no directions and its draw takes none: a stage-one model and the same model with a detail network
    sample the same geometry for every seed), and so that shape and detail can be paired freely (--same-shape)."""
    return np.random.default_rng([int(seed), int(index), DETAIL_STREAM])


def _truncated_normal(rng: np.random.Generator, size: int, truncation: float | None) -> np.ndarray:
    """(size,) standard normal draws; with a truncation, components beyond |eps| > truncation are redrawn."""
    eps = rng.standard_normal(size)
    if truncation is not None:
        bad = np.abs(eps) > truncation
        while bad.any():
            eps[bad] = rng.standard_normal(int(bad.sum()))
            bad = np.abs(eps) > truncation
    return eps


def check_truncation(truncation: float | None, label: str = "--truncation") -> None:
    """A truncation bound must be a positive finite number (or None: no bound); one-line GdnaError otherwise."""
    if truncation is not None and not 0 < truncation < math.inf:
        raise GdnaError(f"{label} {truncation:g}: must be a positive number (a bound on |eps| of the latent draw)")


def draw_latent(prior: dict, rng: np.random.Generator, truncation: float | None) -> np.ndarray:
    """A code from a latent prior, eps standard normal, optionally truncated to |eps| <= truncation (resampled).

    prior: the per-dimension Gaussian {mean (Z,), std (Z,)}: z = mean + std * eps, eps (Z,); or the PCA
    Gaussian of :mod:`gdna_cli.model.prior` {mean (Z,), basis (K, Z), scale (K,)}: z = mean + (scale * eps) @ basis,
    eps (K,), so T keeps its meaning (T standard deviations along each principal direction); or its code mixture
    (the same with "whitened" and "bandwidth"): eps replaced by :func:`_code_mixture_coordinates`. -> (Z,) float32.
    """
    mean = np.asarray(prior["mean"], np.float64)
    if "basis" in prior:
        basis = np.asarray(prior["basis"], np.float64).reshape(-1, mean.shape[0])
        scale = np.asarray(prior["scale"], np.float64)
        if "whitened" in prior:
            u = _code_mixture_coordinates(prior, rng, truncation)
        else:
            u = _truncated_normal(rng, len(scale), truncation)
        return (mean + (scale * u) @ basis).astype(np.float32)
    std = np.asarray(prior["std"], np.float64)
    return (mean + std * _truncated_normal(rng, mean.shape[0], truncation)).astype(np.float32)


def _truncated_normal_between(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Standard normal draws, each truncated to its [lo, hi] (K,), by the inverse CDF (exact, no rejection loop).

    Intervals on the positive side are drawn mirrored, where the CDF keeps its precision."""
    from scipy.special import ndtr, ndtri

    flip = lo > 0
    lo_, hi_ = np.where(flip, -hi, lo), np.where(flip, -lo, hi)
    p_lo, p_hi = ndtr(lo_), ndtr(hi_)
    draw = np.clip(ndtri(p_lo + (p_hi - p_lo) * rng.random(lo.shape[0])), lo_, hi_)
    return np.where(flip, -draw, draw)


def _code_mixture_coordinates(prior: dict, rng: np.random.Generator, truncation: float | None) -> np.ndarray:
    """Whitened coordinates u (K,) of a draw from :func:`gdna_cli.model.prior.code_mixture`'s mixture: u = a w_j +
    h eps; with a truncation T, eps is drawn so that |u_k| <= T. K = 0 (identical codes, stage one's z_detail): no
    coordinates, and no numbers taken from rng."""
    whitened = np.asarray(prior["whitened"], np.float64)
    if whitened.shape[1] == 0:
        return np.zeros(0)
    h = float(prior["bandwidth"])
    centre = (1.0 - h * h) ** 0.5 * whitened[rng.integers(whitened.shape[0])]
    if truncation is None:
        return centre + h * rng.standard_normal(centre.shape[0])
    return centre + h * _truncated_normal_between(rng, (-truncation - centre) / h, (truncation - centre) / h)


def draw_betas(train_betas: np.ndarray, rng: np.random.Generator, config: InferenceConfig) -> np.ndarray:
    """A body shape from a Gaussian fitted to the training betas (full covariance), clipped into range.

    train_betas: (S, 6) -> (6,) float32. One training subject gives its betas.
    """
    b = np.asarray(train_betas, np.float64)
    mean = b.mean(0)
    cov = np.cov(b, rowvar=False) if len(b) > 1 else np.zeros((b.shape[1],) * 2)
    draw = rng.multivariate_normal(mean, cov, method="eigh")
    return np.clip(draw, *config.betas_range).astype(np.float32)


# --------------------------------------------------------------------------------------
# Canonical fields as chunked functions
# --------------------------------------------------------------------------------------


def _autocast(device: torch.device, enabled: bool):
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


def _run_query_chunks(part: Callable[[int, int], None], total: int, config: InferenceConfig, device: torch.device) -> None:
    """part(start, stop) over chunks of at most config.chunk points, paired for two threads (threads.paired_chunk)."""
    from gdna_cli.threads import paired_chunk, run_chunks

    run_chunks(part, total, paired_chunk(total, config.chunk, config.smallest_chunk), _query_workers(device))


def _query_workers(device: torch.device) -> int:
    """Python threads for chunked queries: torch's thread count on the CPU (gdna_cli.threads), one elsewhere."""
    from gdna_cli.threads import worker_count

    return worker_count() if device.type == "cpu" else 1


def occupancy_field(model, betas: torch.Tensor, volume: torch.Tensor,
                    config: InferenceConfig) -> Callable[[np.ndarray], np.ndarray]:
    """The canonical occupancy logit as a numpy field for MISE. betas: (1, 6); volume: (1, C, D, H, W).

    Returns fn(points (N, 3) float64) -> logits (N,) float32. Chunks of at most config.chunk points (paired:
    threads.paired_chunk) run on :func:`gdna_cli.threads.run_chunks`' threads: the logits do not depend on the
    thread count.
    """

    device = betas.device

    def field(points: np.ndarray) -> np.ndarray:
        out = np.empty(len(points), np.float32)

        def part(s: int, e: int) -> None:
            with torch.inference_mode(), _autocast(device, config.bf16):
                x = torch.as_tensor(points[s:e], dtype=torch.float32, device=device)[None]
                logit, _ = model.occupancy_logits(x, betas, volume)
                out[s:e] = logit[0].float().cpu().numpy()

        _run_query_chunks(part, len(points), config, device)
        return out

    return field


def occupancy_normals(model, x: np.ndarray, betas: torch.Tensor, volume: torch.Tensor, config: InferenceConfig) -> np.ndarray:
    """Outward unit normals from the occupancy gradient: n = -grad(logit) / |grad(logit)|. x: (V, 3) -> (V, 3).

    Points where the gradient vanishes get a zero row (the caller falls back to mesh normals).
    """

    out = np.zeros((len(x), 3), np.float32)

    def part(s: int, e: int) -> None:
        pts = torch.as_tensor(x[s:e], dtype=torch.float32, device=betas.device)[None].requires_grad_(True)
        with torch.enable_grad():
            logit, _ = model.occupancy_logits(pts, betas, volume)
            (grad,) = torch.autograd.grad(logit.sum(), pts)
        g = -grad[0]
        norm = g.norm(dim=-1, keepdim=True)
        out[s:e] = torch.where(norm > 0, g / norm.clamp_min(1e-30), torch.zeros_like(g)).cpu().numpy()

    _run_query_chunks(part, len(x), config, betas.device)
    return out


def detail_normals(normal_net, model, x: np.ndarray, coarse: np.ndarray, betas: torch.Tensor, volume: torch.Tensor,
                   z_detail: np.ndarray, config: InferenceConfig) -> np.ndarray:
    """The detail network's canonical unit normals at canonical points: its inputs are the size-neutral point and
    the occupancy network's feature there (as in training, gdna_cli.train.detail), z_detail and the coarse normal.

    x, coarse: (V, 3); betas: (1, 6); volume: (1, C, D, H, W); z_detail: (Z,) -> (V, 3) float32. Rows the network
    leaves non-finite or of zero length keep the coarse normal.
    """

    out = np.empty((len(x), 3), np.float32)
    code = torch.as_tensor(np.asarray(z_detail, np.float32), device=betas.device)

    def part(s: int, e: int) -> None:
        with torch.inference_mode():
            pts = torch.as_tensor(x[s:e], dtype=torch.float32, device=betas.device)[None]
            query = model.canonical_query(pts, betas, volume)
            base = torch.as_tensor(coarse[s:e], dtype=torch.float32, device=betas.device)
            n = normal_net(query.neutral[0].float(), query.features[0].float(), code.expand(e - s, -1), base)
            out[s:e] = n.float().cpu().numpy()

    _run_query_chunks(part, len(x), config, betas.device)
    bad = ~np.isfinite(out).all(1)
    out[bad] = 0
    bad |= ~_is_unit(out)
    out[bad] = coarse[bad]
    return out


def vertex_skinning_weights(model, x: np.ndarray, betas: torch.Tensor, z_shape: torch.Tensor,
                            config: InferenceConfig) -> np.ndarray:
    """Skinning weights at canonical points. x: (V, 3); betas: (1, 6); z_shape: (1, Z) -> (V, J) float32 rows summing to 1."""

    w = np.empty((len(x), model.skinning.mlp.out.out_features), np.float64)

    def part(s: int, e: int) -> None:
        with torch.inference_mode():
            pts = torch.as_tensor(x[s:e], dtype=torch.float32, device=betas.device)[None]
            w[s:e] = model.skinning_weights(pts, betas, z_shape)[0].float().cpu().numpy()

    _run_query_chunks(part, len(x), config, betas.device)
    return (w / w.sum(1, keepdims=True)).astype(np.float32)


# --------------------------------------------------------------------------------------
# One canonical mesh, one avatar
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class CanonicalMesh:
    """vertices: (V, 3), faces: (F, 3), normals: (V, 3), weights: (V, J); the MISE query counts."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    weights: np.ndarray
    stats: IsosurfaceStats


# Posed points per deformer call of :func:`posed_surface` (each call builds the subject's skinning grid once).
POSED_CHUNK = 16384


def posed_surface(model, betas: torch.Tensor, z_shape: torch.Tensor, transforms: torch.Tensor, lo: np.ndarray,
                  hi: np.ndarray, config: InferenceConfig) -> tuple[np.ndarray, np.ndarray, IsosurfaceStats]:
    """MISE of the posed occupancy through the deformer (the max over the canonical roots) over the posed box lo..hi
    (3,), ``config.resolution`` cells along its longest side (:func:`isosurface_spanning_root`; the largest component
    when configured). betas: (1, 6); z_shape: (1, Z); transforms: (1, J, 4, 4) canonical -> posed.

    Unlike a canonical mesh reposed by its vertex weights, it has no long faces where neighbouring vertices' weights
    differ (a sheet spanned between an arm and the hip). Returns vertices (V, 3) float64, faces (F, 3), stats.
    """
    volume = feature_volume(model, z_shape)

    def field(points: np.ndarray) -> np.ndarray:
        out = np.empty(len(points), np.float32)
        with torch.no_grad():
            for s in range(0, len(points), POSED_CHUNK):
                x = torch.as_tensor(points[s:s + POSED_CHUNK], dtype=torch.float32, device=betas.device)[None]
                out[s:s + POSED_CHUNK] = model.posed_occupancy(x, transforms, betas, z_shape, volume,
                                                               with_gradients=False).logits[0].float().cpu().numpy()
        return out

    # about the posed rest root (the root bone's image of the canonical origin), so that a coarse start which meets
    # only a stray part is retried from finer bases as a canonical one is (isosurface_spanning_root)
    root = transforms[0, 0, :3, 3].detach().cpu().numpy().astype(np.float64)
    verts, faces, _, stats, _ = isosurface_spanning_root(lambda p: field(p + root), np.asarray(lo, np.float64) - root,
                                                         np.asarray(hi, np.float64) - root, config)
    return verts + root, faces, stats


def feature_volume(model, z_shape: torch.Tensor) -> torch.Tensor:
    """z_shape: (1, Z) -> the generator's feature volume (1, C, D, H, W), without gradients."""
    with torch.no_grad():
        return model.features(z_shape)


def extract_canonical_mesh(model, betas: torch.Tensor, z_shape: torch.Tensor, config: InferenceConfig,
                           bounds: tuple[np.ndarray, np.ndarray] | None = None, volume: torch.Tensor | None = None
                           ) -> tuple[np.ndarray, np.ndarray, IsosurfaceStats]:
    """MISE over the canonical box (or ``bounds``) at ``config.resolution``. betas: (1, 6); z_shape: (1, Z).

    Returns vertices (V, 3) float64, faces (F, 3) (largest component when configured), stats.
    """
    surface = _canonical_isosurface(model, betas, z_shape, config, bounds, volume)
    return surface.vertices, surface.faces, surface.stats


@dataclasses.dataclass
class _Isosurface:
    """MISE's mesh with the finest value grid it was cut from: grid point (i, j, k) at origin + (i, j, k) * spacing."""

    vertices: np.ndarray
    faces: np.ndarray
    stats: IsosurfaceStats
    values: np.ndarray
    origin: np.ndarray
    spacing: float

    def grid_normals(self) -> np.ndarray:
        """(V, 3) outward unit normals from the grid's differences (:func:`gdna_cli.model.mise.grid_normals`)."""
        from gdna_cli.model.mise import grid_normals

        return grid_normals(self.values, (self.vertices - self.origin) / self.spacing)


def _canonical_isosurface(model, betas: torch.Tensor, z_shape: torch.Tensor, config: InferenceConfig,
                          bounds: tuple[np.ndarray, np.ndarray] | None = None,
                          volume: torch.Tensor | None = None) -> _Isosurface:
    volume = feature_volume(model, z_shape) if volume is None else volume
    lo, hi = bounds if bounds is not None else (model.box_min.cpu().numpy(), model.box_max.cpu().numpy())
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    verts, faces, values, stats, spacing = isosurface_spanning_root(occupancy_field(model, betas, volume, config),
                                                                    lo, hi, config,
                                                                    config.top_padding if bounds is None else 0.0)
    return _Isosurface(verts, faces, stats, values, lo, spacing)


def isosurface_spanning_root(field, lo: np.ndarray, hi: np.ndarray, config: InferenceConfig, top_padding: float = 0.0):
    """MISE of ``field`` (points (N, 3) -> logits (N,)) over the box lo..hi (3,) at ``config.resolution``, from
    ``config.base_resolution``, again from bases twice as fine while the surface misses the rest root
    (:func:`misses_root`, up to MAX_RETRY_BASE). The cells are the box's (its longest side over the base
    resolution); ``top_padding`` (m) adds whole base cells above its top (z), at least that far. Returns vertices
    (V, 3), faces (F, 3), the finest value grid, stats (the queries of every attempt) and the finest grid's spacing."""
    base_resolution, queries = config.base_resolution, 0
    while True:
        base = float((hi - lo).max()) / base_resolution
        steps = mise_steps(dataclasses.replace(config, base_resolution=base_resolution))
        top = hi + np.array([0.0, 0.0, np.ceil(top_padding / base - 1e-9) * base])
        verts, faces, values, stats = extract_isosurface(field, lo, top, base_spacing=base, steps=steps,
                                                         level=config.level, distance_band=config.logit_band or None,
                                                         band_levels=steps - 1,
                                                         lipschitz_band=config.lipschitz_band or None,
                                                         track=config.track)
        if config.keep_largest:
            verts, faces = largest_component(verts, faces)
        queries += stats.queries
        if not misses_root(verts, lo, hi) or 2 * base_resolution > min(config.resolution, MAX_RETRY_BASE):
            break
        base_resolution *= 2
    return verts, faces, values, dataclasses.replace(stats, queries=queries), base / 2**steps


# MISE follows the surface from the cells its coarse grid finds. A coarse grid that meets only a stray part (a blob
# off the body) and none of the body finds a blob (sample 25 of the default model's seed 0 at --resolution 128: 572
# vertices outside the box's body region, the body found from a base of 16). Such a surface is extracted again from
# a base twice as fine, up to this one (the reference's MISE starts from 32).
MAX_RETRY_BASE = 32


def misses_root(vertices: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """True when a canonical surface (V, 3) leaves out the rest root, the canonical frame's origin, which every
    person encloses (ModelConfig.box_min/max are body-centred at it): its bounds do not span the origin, or it is
    empty. Bounds (lo, hi) that do not hold the origin themselves are never said to miss it."""
    if not ((lo < 0).all() and (hi > 0).all()):
        return False
    if len(vertices) == 0:
        return True
    return bool(((vertices.min(0) > 0) | (vertices.max(0) < 0)).any())


# How the coarse normals' gradient was taken, for the avatar's provenance.
_GRADIENT_SOURCE = {"grid": "differences of the MISE grid", "field": "autograd of the occupancy network"}


def _is_unit(normals: np.ndarray) -> np.ndarray:
    """(V,) bool: rows of unit length, within the avatar file's tolerance."""
    from gdna_cli.formats.avatar import NORMAL_NORM_TOL

    return np.abs(np.linalg.norm(normals, axis=1) - 1) <= NORMAL_NORM_TOL


def _any_face_normal(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32: the unit normal of each vertex's largest adjacent face (+Z where every face is degenerate)."""
    cross = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    area = np.linalg.norm(cross, axis=1)
    best = np.full(len(verts), -1.0)
    out = np.tile(np.array([0.0, 0.0, 1.0]), (len(verts), 1))
    order = np.argsort(area)  # larger faces written last win
    for corner in range(3):
        idx = faces[order, corner]
        better = area[order] > best[idx]
        out[idx[better]] = cross[order][better] / np.maximum(area[order][better, None], 1e-30)
        best[idx[better]] = area[order][better]
    out[best <= 0] = (0.0, 0.0, 1.0)
    return out.astype(np.float32)


def mesh_normals(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3) float32 unit vertex normals of a mesh: area-weighted, and at a pinched vertex whose face normals cancel
    its largest face's."""
    from gdna_cli.geometry import vertex_normals

    normals = vertex_normals(verts, faces).astype(np.float32)
    bad = ~_is_unit(normals)
    if bad.any():
        normals[bad] = _any_face_normal(verts, faces)[bad]
    return normals


def canonical_mesh(model, betas: torch.Tensor, z_shape: torch.Tensor, config: InferenceConfig,
                   detail: tuple[torch.nn.Module, np.ndarray] | None = None) -> CanonicalMesh:
    """The canonical mesh of one subject with its vertex normals and skinning weights. betas: (1, 6); z_shape: (1, Z).

    detail: (normal network, z_detail (Z,)): the vertex normals are the detail network's (:func:`detail_normals`)
    on the coarse ones; None: the coarse normals (the occupancy gradient).
    """
    from gdna_cli.geometry import vertex_normals

    volume = feature_volume(model, z_shape)
    surface = _canonical_isosurface(model, betas, z_shape, config, volume=volume)
    verts, faces, stats = surface.vertices, surface.faces, surface.stats
    if len(faces) == 0:
        raise GdnaError("the model's canonical occupancy has no surface for this sample (an untrained model?)")
    # The detail network was trained on the autograd normals (gdna_cli.train.detail): it gets them here too.
    if config.normals == "field" or detail is not None:
        field_n = occupancy_normals(model, verts, betas, volume, config)
    else:
        field_n = surface.grid_normals()
    mesh_n = vertex_normals(verts, faces).astype(np.float32)
    # Where the field's gradient vanishes or points inward (a ReLU net's flat or folded spots), use the mesh's.
    normals = field_n.copy()
    bad = ~_is_unit(normals) | ((normals * mesh_n).sum(1) <= 0)
    normals[bad] = mesh_n[bad]
    # A pinched vertex whose face normals cancel has no mesh normal either: the field's, else any face's.
    still = ~_is_unit(normals)
    if still.any():
        normals[still] = np.where(_is_unit(field_n[still])[:, None], field_n[still], _any_face_normal(verts, faces)[still])
    if detail is not None:
        normals = detail_normals(detail[0], model, verts, normals, betas, volume, detail[1], config)
    weights = vertex_skinning_weights(model, verts, betas, z_shape, config)
    return CanonicalMesh(verts.astype(np.float32), faces, normals, weights, stats)


@dataclasses.dataclass(frozen=True)
class Latents:
    """The draws of one sample: z_shape (Z,), z_detail (Z,) (empty: coarse normals only) and betas (6,)."""

    z_shape: np.ndarray
    z_detail: np.ndarray
    betas: np.ndarray


def draw_latents(modelfile, seed: int, shape_index: int, detail_index: int, *, truncation: float | None = None,
                 prior: str = "pca", config: InferenceConfig = InferenceConfig(), detail: bool = True) -> Latents:
    """The codes and body shape of a sample: the shape of sample ``shape_index`` of the run with ``seed`` and, when the
    model has a detail network and ``detail``, the detail code of sample ``detail_index`` (:func:`detail_rng`).

    Without a detail network the z_detail drawn between z_shape and the betas (stage one's code, which no network
    reads) is recorded, as before version 3 model files; with one, that draw is left out and z_detail comes from
    :func:`detail_rng` (empty with ``detail`` False: the coarse normals).
    """
    latents = modelfile.prior(prior)
    rng = sample_rng(seed, shape_index)
    z_shape = draw_latent(latents["z_shape"], rng, truncation)
    has_detail = modelfile.detail is not None
    z_detail = draw_latent(latents["z_detail"], rng, truncation) if not has_detail else np.zeros(0, np.float32)
    betas = draw_betas(modelfile.train_betas.numpy(), rng, config)
    if has_detail and detail:
        z_detail = draw_latent(latents["z_detail"], detail_rng(seed, detail_index), truncation)
    return Latents(z_shape, z_detail, betas)


def sample_avatar(modelfile, body, index: int, seed: int, *, truncation: float | None = None,
                  betas: np.ndarray | None = None, config: InferenceConfig = InferenceConfig(),
                  model_identity: str = "", prior: str = "pca", shape_index: int | None = None,
                  detail_index: int | None = None, detail: bool = True) -> Avatar:
    """Sample ``index`` of a run: draw latents (and betas unless given (6,)), mesh, query, build the avatar.

    prior: "pca" (the Gaussian in the span of the training codes, the default), "mixture" (Gaussian kernels around
    the training codes in that span) or "diagonal" (the per-dimension Gaussian sampling used before model file
    version 2); see ``ModelFile.prior``.
    shape_index, detail_index: take the shape (z_shape, betas) or the detail code of another sample of the run
    (None: ``index``'s); ``gdna sample --same-shape`` passes shape_index 0. detail: False samples a model with a
    detail network with its coarse normals (the same geometry).
    """
    from gdna_cli.formats.avatar import NORMALS_COARSE, NORMALS_DETAIL

    shape_index = index if shape_index is None else shape_index
    detail_index = index if detail_index is None else detail_index
    draws = draw_latents(modelfile, seed, shape_index, detail_index, truncation=truncation, prior=prior, config=config,
                         detail=detail)
    b = draws.betas if betas is None else np.asarray(betas, np.float32).reshape(-1)
    device = modelfile.model.box_min.device
    bt = torch.from_numpy(b)[None].to(device)
    detailed = modelfile.detail is not None and detail
    mesh = canonical_mesh(modelfile.model, bt, torch.from_numpy(draws.z_shape)[None].to(device), config,
                          detail=(modelfile.detail.normal_net, draws.z_detail) if detailed else None)
    with torch.no_grad():
        rest = body.rest(torch.from_numpy(b)[None])
        a_c = body.canonical_transforms(rest.joints)
    provenance = {"gdna_cli": __version__, "seed": int(seed), "index": int(index), "truncation": truncation,
                  "latent_prior": prior, "resolution": config.resolution, "bf16": config.bf16,
                  "mise_queries": int(mesh.stats.queries),
                  "normals": "detail network" if detailed else f"occupancy gradient ({_GRADIENT_SOURCE[config.normals]})",
                  "body_model": modelfile.body_model}
    if shape_index != index or detail_index != index:
        provenance.update(shape_index=int(shape_index), detail_index=int(detail_index))
    return make_avatar(
        mesh.vertices, mesh.faces, mesh.normals, mesh.weights, bone_names=body.bone_names, parents=body.parents,
        rest_joints=rest.joints[0].cpu().numpy(), canonical_transforms=a_c[0].cpu().numpy(), betas=b,
        z_shape=draws.z_shape, z_detail=draws.z_detail, model_id=model_identity or str(modelfile.path), rig=modelfile.rig,
        provenance=provenance, name=f"sample {index}", normals_source=NORMALS_DETAIL if detailed else NORMALS_COARSE,
    )


# What ``gdna sample --same-shape`` / ``--same-detail`` keep from sample 0 of the run.
SAME_CHOICES = ("shape", "detail")


def pair_indices(index: int, same: str | None) -> tuple[int, int]:
    """(shape index, detail index) of sample ``index``: with ``same`` "shape" every sample has sample 0's shape
    (z_shape and betas) and its own detail code; with "detail" sample 0's detail code and its own shape."""
    if same not in (None, *SAME_CHOICES):
        raise GdnaError(f"same {same!r}: choose {' or '.join(SAME_CHOICES)}")
    return (0 if same == "shape" else index), (0 if same == "detail" else index)


def check_detail_options(modelfile, same: str | None, detail: bool) -> None:
    """--same-shape, --same-detail and --no-detail need a model with a detail network; one-line GdnaError otherwise."""
    if same is not None and not detail:
        raise GdnaError(f"--same-{same} varies or keeps the detail code: it cannot go with --no-detail")
    if modelfile.detail is None and (same is not None or not detail):
        option = f"--same-{same}" if same is not None else "--no-detail"
        raise GdnaError(f"{option}: {modelfile.path} has no detail network (a stage-one model; train the detail stage: "
                        f"gdna train --stage detail)")


def check_model_rig(modelfile, body) -> None:
    """The model must be for the body model's rig and bones."""
    from gdna_cli.body import RIG

    if modelfile.rig != RIG or tuple(modelfile.bone_names) != tuple(body.bone_names):
        raise GdnaError(f"{modelfile.path}: made for rig {modelfile.rig!r} with other bones than this body model's")


def parse_shard(text: str | None) -> tuple[int, int]:
    """'i/n' -> (i, n) with 0 <= i < n; None -> (0, 1)."""
    if text is None:
        return 0, 1
    try:
        i, n = (int(v) for v in text.split("/"))
    except ValueError:
        raise GdnaError(f"--shard {text!r}: expected i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise GdnaError(f"--shard {text!r}: need 0 <= i < n")
    return i, n


def shard_indices(count: int, shard: tuple[int, int]) -> list[int]:
    """The sample indices a shard writes: k with k mod n == i."""
    i, n = shard
    return [k for k in range(count) if k % n == i]

"""The detail stage's per-scan caches: canonical correspondences of pixels and surface points, and the real maps.

The coarse networks are frozen in the detail stage, so where the posed coarse surface lies and which
canonical point each of its pixels comes from is fixed per scan and view (the reference caches them too).
For every scan, once:

- every view of the scan's cached normal maps (same yaw and framing, at ``detail.resolution``) is raycast
  through the frozen posed occupancy (:func:`gdna_cli.model.raycast.march` over the deformer), only near the
  scan and its posed body (:class:`gdna_cli.model.raycast.ProximityGrid`); with ``detail.shared_mask`` only
  the pixels of the real silhouette (grown by one pixel) are cast, as no other pixel is ever compared;
- each hit's canonical root is the candidate of largest occupancy (as the posed occupancy itself takes),
  refined by Broyden on the skinning field itself from the grid's root
  (:func:`gdna_cli.model.deformer.refine_roots`: the grid's roots are a few mm off where the weights change
  within a voxel; on the deformer benchmark the winning roots are within 1 mm of the SNARF-style search's
  for 92.0 % of the points from the grid, 99.56 % refined); a root the refinement loses keeps the grid's;
  with it are cached the inverse-transpose of the blended bone rotation there (canonical -> posed normals)
  and the coarse canonical normal (the occupancy gradient);
- the same for ``detail.surface_points`` of the scan's cached surface points (the cosine loss).

File (``RUN/correspondences/<id>.npz``, written atomically, float32 unless noted)::

    format_version () int64, key () str
    view_counts (V,) int64                       hits per view; the pixel rows are in view order
    pixel_index (P,) int64                       row * R + col of each hit within its view
    pixel_canonical (P, 3), pixel_matrix (P, 3, 3), pixel_coarse (P, 3)
    surface_rows (Q,) int64                      rows of the scan cache's surface_points
    surface_canonical (Q, 3), surface_matrix (Q, 3, 3), surface_coarse (Q, 3), surface_valid (Q,) bool

The key is the SHA-256 of this format's version, the coarse model file's SHA-256, the scan cache's key and
the detail fields that shape the entry; a stale or foreign file is recomputed.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F

from gdna_cli.config import DetailConfig
from gdna_cli.model import deformer
from gdna_cli.model.raycast import OrthoCamera, ProximityGrid, march, orthographic_rays

# 2: a hit without a valid root at the secant estimate takes the bracket's inside end; 3: the chosen root refined on
# the skinning field (deformer.refine_roots)
CORRESPONDENCE_VERSION = 3
CORRESPONDENCE_DIRNAME = "correspondences"
# Ours, coverage "length" (the real maps of the runs before 2026-12-25): a pixel of a cached (multisampled) real map
# is fully covered when its decoded normal has unit length within this tolerance, as edge pixels blend toward the
# black background and come out shorter. The cache's interpolated normals are not re-normalised either, so 2 % of
# the interior pixels fail it too (creases and folds: on 4 held-out scans of seed 4321), which drops the roughest
# patches from the real maps. Coverage "interior": foreground pixels with no background pixel among their 8 neighbours.
FULL_COVERAGE_TOL = 0.1
# Points per correspondence call (root search + occupancy).
POINT_CHUNK = 32768


@dataclasses.dataclass
class ScanCorrespondences:
    """One scan's cache as tensors (see the module docstring for the fields)."""

    view_counts: torch.Tensor
    pixel_index: torch.Tensor
    pixel_canonical: torch.Tensor
    pixel_matrix: torch.Tensor
    pixel_coarse: torch.Tensor
    surface_rows: torch.Tensor
    surface_canonical: torch.Tensor
    surface_matrix: torch.Tensor
    surface_coarse: torch.Tensor
    surface_valid: torch.Tensor

    @property
    def view_offsets(self) -> torch.Tensor:
        """(V + 1,) start of each view's rows."""
        return torch.cat([self.view_counts.new_zeros(1), self.view_counts.cumsum(0)])

    def to_arrays(self, key: str) -> dict[str, np.ndarray]:
        out = {f.name: getattr(self, f.name).cpu().numpy() for f in dataclasses.fields(self)}
        return {"format_version": np.int64(CORRESPONDENCE_VERSION), "key": np.str_(key), **out}

    @staticmethod
    def from_arrays(arrays) -> ScanCorrespondences:
        return ScanCorrespondences(**{f.name: torch.from_numpy(np.array(arrays[f.name]))
                                      for f in dataclasses.fields(ScanCorrespondences)})


def correspondence_key(model_sha256: str, scan_key: str, detail: DetailConfig, seed: int) -> str:
    doc = dict(version=CORRESPONDENCE_VERSION, model=model_sha256, scan=scan_key, seed=int(seed),
               fields={k: getattr(detail, k) for k in ("resolution", "march_steps", "secant_steps", "near_margin",
                                                       "near_cell", "surface_points", "shared_mask")})
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def read_correspondences(path: Path, key: str) -> ScanCorrespondences | None:
    """The cached entry when it is current; None when missing, stale or unreadable."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if int(data["format_version"]) != CORRESPONDENCE_VERSION or str(data["key"]) != key:
                return None
            return ScanCorrespondences.from_arrays(data)
    except Exception:  # missing, truncated, foreign: recompute
        return None


# --------------------------------------------------------------------------------------
# Computing one scan's entry
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class PosedSubject:
    """What the frozen coarse model needs to query one scan's posed space: transforms (1, J, 4, 4) canonical ->
    posed, betas (1, 6), z_shape (1, Z), the feature volume (1, C, D, H, W)."""

    transforms: torch.Tensor
    betas: torch.Tensor
    z_shape: torch.Tensor
    volume: torch.Tensor


def skinning_grid(model, subject: PosedSubject) -> deformer.SkinningGrid:
    """The subject's voxelised skinning (Fast-SNARF), built once for all its queries."""
    with torch.no_grad():
        return deformer.build_skinning_grid(model.weights_fn(subject.betas, subject.z_shape), subject.transforms,
                                            model.box_min, model.box_max, model.config.skinning_grid)


def posed_query(model, subject: PosedSubject, grid: deformer.SkinningGrid,
                x: torch.Tensor) -> tuple[torch.Tensor, deformer.Roots, torch.Tensor]:
    """``model.posed_occupancy`` without gradients, on a prebuilt skinning grid (that call rebuilds it every time).

    x: (M, 3) posed -> logits (M,) (the max over candidates), the roots (1, M, K, ...) and the candidate logits (M, K)
    (``invalid_logit`` where a candidate has no valid root or repeats another).
    """
    with torch.no_grad():
        roots = deformer.search_roots(x[None], subject.transforms, model.init_bones, deformer.grid_blended_fn(grid),
                                      model.broyden)
        valid = deformer.unique_roots(roots.x, roots.valid, model.config.duplicate_root_tol)[0]  # (M, K)
        logits = torch.full(valid.shape, model.config.invalid_logit, device=x.device, dtype=x.dtype)
        if bool(valid.any()):
            logits[valid] = model.occupancy_logits(roots.x[0][valid][None], subject.betas, subject.volume)[0][0].to(x.dtype)
    return logits.max(-1).values, roots, logits


def posed_logits(model, subject: PosedSubject, grid: deformer.SkinningGrid | None = None):
    """The posed occupancy of a subject as a function points (M, 3) -> logits (M,), without gradients."""
    grid = skinning_grid(model, subject) if grid is None else grid
    return lambda x: posed_query(model, subject, grid, x)[0]


def correspond(model, subject: PosedSubject, x: torch.Tensor,
               grid: deformer.SkinningGrid | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Canonical correspondences of posed points and what maps normals there.

    x: (M, 3) posed -> canonical (M, 3) (the candidate root of largest occupancy), valid (M,) bool, the
    inverse-transpose of the blended rotation at the root (M, 3, 3) and the coarse canonical normal (M, 3).
    """
    grid = skinning_grid(model, subject) if grid is None else grid
    outs = [_correspond_chunk(model, subject, grid, x[s:s + POINT_CHUNK]) for s in range(0, len(x), POINT_CHUNK)]
    if not outs:
        z = x.new_zeros(0, 3)
        return z, torch.zeros(0, dtype=torch.bool, device=x.device), x.new_zeros(0, 3, 3), z
    return tuple(torch.cat(parts) for parts in zip(*outs))


def _correspond_chunk(model, subject: PosedSubject, grid: deformer.SkinningGrid, x: torch.Tensor):
    m = len(x)
    with torch.no_grad():
        _, roots, logits = posed_query(model, subject, grid, x)
        best = logits.argmax(-1)
        rows = torch.arange(m, device=x.device)
        valid = roots.valid[0, rows, best] & (logits[rows, best] > model.config.invalid_logit)
        chosen = deformer.Roots(roots.x[:, rows, best, None], valid[None, :, None], roots.jac_inv[:, rows, best, None],
                                roots.iterations)
        refined = deformer.refine_roots(chosen, x[None], model.weights_fn(subject.betas, subject.z_shape),
                                        subject.transforms, model.broyden)
        canonical = torch.where(refined.valid[0], refined.x[0, :, 0], chosen.x[0, :, 0])
        weights = model.skinning_weights(canonical[None], subject.betas, subject.z_shape)
        rot = deformer.blend_transforms(weights, subject.transforms)[0, :, :, :3]
        inverse, info = torch.linalg.inv_ex(rot)
        matrix = inverse.transpose(-1, -2)
        valid = valid & (info == 0)
    coarse = coarse_normals(model, canonical, subject)
    valid = valid & (coarse.norm(dim=-1) > 0)
    canonical = torch.where(valid[:, None], canonical, torch.zeros_like(canonical))
    matrix = torch.where(valid[:, None, None], matrix, torch.eye(3, device=x.device, dtype=x.dtype).expand_as(matrix))
    return canonical, valid, matrix, coarse


def coarse_normals(model, canonical: torch.Tensor, subject: PosedSubject) -> torch.Tensor:
    """Outward unit normals of the canonical occupancy, -grad(logit) / |grad|; zero where it vanishes. (M, 3) -> (M, 3)."""
    x = canonical.detach().clone().requires_grad_(True)
    with torch.enable_grad():
        logits, _ = model.occupancy_logits(x[None], subject.betas, subject.volume)
        (grad,) = torch.autograd.grad(logits.sum(), x)
    g = -grad
    norm = g.norm(dim=-1, keepdim=True)
    return torch.where(norm > 0, g / norm.clamp_min(1e-30), torch.zeros_like(g)).detach()


def view_camera(yaw_deg: float, center: np.ndarray, half_extent: float, size: int, device, dtype=torch.float32) -> OrthoCamera:
    """The camera of one cached view (gdna_cli.render's conventions) at another image size."""
    from gdna_cli.render import camera_rotation

    return OrthoCamera(torch.tensor(camera_rotation(float(yaw_deg)), device=device, dtype=dtype),
                       torch.tensor(np.asarray(center, np.float64), device=device, dtype=dtype), float(half_extent), int(size))


def ray_range(camera: OrthoCamera, points: torch.Tensor, margin: float) -> tuple[torch.Tensor, float, float, float]:
    """Where the rays must look for a surface near ``points`` (M, 3): the camera distance and the near and far ray
    parameters covering the points' depth along the view, grown by ``margin``."""
    toward = camera.rotation[:, 2]
    depth = (points - camera.center) @ toward  # toward the viewer
    distance = float(depth.max()) + 2 * margin
    return toward, distance, distance - float(depth.max()) - margin, distance - float(depth.min()) + margin


def compute_correspondences(model, subject: PosedSubject, near_points: torch.Tensor, arrays: dict, detail: DetailConfig,
                            seed: int, ray_masks: torch.Tensor | None = None, progress=None,
                            resolution: int | None = None) -> ScanCorrespondences:
    """One scan's entry. near_points: (M, 3) posed points the surface lies near (the scan's and the posed body's
    vertices); arrays: the scan cache (view_yaws_deg, view_center, view_half_extent, surface_points);
    ray_masks: (V, R, R) bool, the pixels to raycast (None: all); resolution: R (default: detail.resolution)."""
    size = detail.resolution if resolution is None else int(resolution)
    device = near_points.device
    grid = ProximityGrid.around(near_points, detail.near_margin, detail.near_cell)
    skinning = skinning_grid(model, subject)
    fn = posed_logits(model, subject, skinning)
    counts, index, canonical, matrix, coarse = [], [], [], [], []
    for v, yaw in enumerate(np.asarray(arrays["view_yaws_deg"], np.float64)):
        camera = view_camera(yaw, arrays["view_center"], float(arrays["view_half_extent"]), size, device)
        _, distance, near, far = ray_range(camera, near_points, detail.near_margin)
        origins, dirs = orthographic_rays(camera, distance)
        pixels = (torch.arange(len(origins), device=device) if ray_masks is None
                  else ray_masks[v].reshape(-1).to(device).nonzero(as_tuple=True)[0])
        hits = march(fn, origins[pixels], dirs[pixels], near, far, detail.march_steps, detail.secant_steps,
                     may_query=grid, with_normals=False)
        found = hits.hit.nonzero(as_tuple=True)[0]
        rows = pixels[found]
        c, ok, m, n = correspond(model, subject, hits.points[found], skinning)
        retry = (~ok).nonzero(as_tuple=True)[0]
        if len(retry):  # no valid root at the secant's estimate: the bracket's inside end has one
            k = found[retry]
            inside = origins[pixels[k]] + hits.inside[k, None] * dirs[pixels[k]]
            c2, ok2, m2, n2 = correspond(model, subject, inside, skinning)
            c[retry], ok[retry], m[retry], n[retry] = c2, ok2, m2, n2
        rows = rows[ok]
        counts.append(len(rows))
        index.append(rows)
        canonical.append(c[ok])
        matrix.append(m[ok])
        coarse.append(n[ok])
        if progress is not None:
            progress()
    surface = torch.from_numpy(np.array(arrays["surface_points"], np.float32)).to(device)
    rng = np.random.default_rng([int(seed), len(surface)])
    count = min(detail.surface_points, len(surface))
    surface_rows = torch.from_numpy(np.sort(rng.choice(len(surface), size=count, replace=False))).to(device)
    sc, sv, sm, sn = correspond(model, subject, surface[surface_rows], skinning)
    return ScanCorrespondences(
        view_counts=torch.tensor(counts, dtype=torch.int64), pixel_index=torch.cat(index).long().cpu(),
        pixel_canonical=torch.cat(canonical).float().cpu(), pixel_matrix=torch.cat(matrix).float().cpu(),
        pixel_coarse=torch.cat(coarse).float().cpu(), surface_rows=surface_rows.long().cpu(),
        surface_canonical=sc.float().cpu(), surface_matrix=sm.float().cpu(), surface_coarse=sn.float().cpu(),
        surface_valid=sv.cpu(),
    )


# --------------------------------------------------------------------------------------
# The real maps
# --------------------------------------------------------------------------------------


def ray_masks(real_masks: torch.Tensor, shared_mask: bool) -> torch.Tensor | None:
    """The pixels worth raycasting: with a shared mask only the real silhouette grown by a pixel; else all (None).
    real_masks: (V, R, R) bool -> (V, R, R) bool or None."""
    if not shared_mask:
        return None
    return F.max_pool2d(real_masks.float()[:, None], 3, stride=1, padding=1)[:, 0] > 0


def real_normal_maps(maps: np.ndarray, resolution: int, samples_per_side: int | None = None,
                     coverage: Literal["interior", "length"] = "interior") -> tuple[torch.Tensor, torch.Tensor]:
    """Cached normal maps (V, S, S, 3) uint8 -> camera-space unit normals (V, R, R, 3) and masks (V, R, R) at R = resolution.

    Only fully covered cached pixels count (``coverage``, see FULL_COVERAGE_TOL), so that real maps have hard
    silhouettes as the raycast ones do; S must be a multiple of R. samples_per_side m: each map pixel takes m x m
    evenly spaced cached pixels, averaged by :func:`block_average`, as a raycast map of m x m rays per pixel is
    (None: all (S/R)^2 of its block; 1: the cached pixel under the ray through its centre, as one ray per pixel).
    """
    from gdna_cli.render import decode_normals

    s = maps.shape[1]
    if s % resolution:
        raise ValueError(f"cached normal maps of {s} px do not divide into {resolution} px")
    m = s // resolution if samples_per_side is None else int(samples_per_side)
    if m < 1 or (s // resolution) % m:
        raise ValueError(f"{m} samples per pixel side do not divide the {s // resolution} cached pixels per map pixel")
    maps = np.asarray(maps)
    n = torch.from_numpy(decode_normals(maps))  # (V, S, S, 3)
    if coverage == "length":
        full = (n.norm(dim=-1) - 1).abs() <= FULL_COVERAGE_TOL
    else:
        background = torch.from_numpy(~maps.any(-1)).float()[:, None]  # (V, 1, S, S)
        full = F.max_pool2d(background, 3, stride=1, padding=1)[:, 0] == 0
    stride = s // (resolution * m)
    pick = slice(stride // 2, None, stride)
    return block_average(n[:, pick, pick], full[:, pick, pick], m)


# DetailConfig.real_maps -> real_normal_maps' (samples_per_side, coverage): "point", the cached pixel under each ray;
# "box", the block means of the runs before 2026-12-25 (and the silhouette the correspondence cache's rays come from).
REAL_MAP_SAMPLING = {"point": (1, "interior"), "box": (None, "length")}


def block_average(normals: torch.Tensor, masks: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Normal maps (V, S, S, 3) with masks (V, S, S) -> (V, S/k, S/k, 3) and (V, S/k, S/k): a block of k^2 pixels
    is foreground when at least half of it is, with the normalised mean of its foreground normals (background 0).
    :func:`real_normal_maps` makes the real maps so; ``gdna eval detail --supersample`` the predicted ones."""
    v, s = normals.shape[0], normals.shape[1]
    r = s // k
    n = torch.where(masks[..., None], normals, torch.zeros_like(normals))
    blocks = n.reshape(v, r, k, r, k, 3).sum((2, 4))
    mask = masks.reshape(v, r, k, r, k).float().mean((2, 4)) >= 0.5
    out = F.normalize(blocks, dim=-1)
    return torch.where(mask[..., None], out, torch.zeros_like(out)), mask

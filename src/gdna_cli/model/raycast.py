"""An implicit surface renderer: orthographic rays marched through a posed occupancy, secant-refined at the level set.

Pure torch, no I/O (gDNA's fine stage renders its predicted normal maps this way):

- :func:`orthographic_rays` builds one ray per pixel of an orthographic camera with the conventions of
  :mod:`gdna_cli.render` (``gdna render`` and the cached normal maps): the camera's rotation has the
  image-right, image-up and toward-viewer axes as columns, the image shows the square of half side
  ``half_extent`` around ``center``, row 0 is the top of the image and pixel centres sit at
  ``(2 j + 1) / S - 1`` (x) and ``1 - (2 i + 1) / S`` (y) times ``half_extent``;
- :func:`march` steps every ray front to back through ``posed_occupancy(points (M, 3)) -> logits (M,)``
  (inside where the logit exceeds ``level``), finds the first outside-to-inside crossing, and refines it
  with secant steps on the logit that keep the crossing bracketed (regula falsi, Illinois variant: robust
  where an endpoint sits at a huge invalid logit). Points a ``may_query`` test rejects (far from the body)
  are not queried. A ray stops at its first inside sample; it hits only when the sample before it was
  queried and outside (a ray already inside at its first sample, or entering the queried region inside
  the shape, has no hit);
- :class:`ProximityGrid` is such a test: cells within a margin of a set of points (the posed body's
  vertices), on a voxel grid.

Rays: R; points per call: M.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import torch
import torch.nn.functional as F

PosedOccupancy = Callable[[torch.Tensor], torch.Tensor]  # points (M, 3) -> logits (M,)
PointTest = Callable[[torch.Tensor], torch.Tensor]  # points (M, 3) -> bool (M,)
NormalsFn = Callable[[torch.Tensor], torch.Tensor]  # hit points (M, 3) -> unit normals (M, 3)

# Points per posed-occupancy call (bounds the memory of a call through the deformer).
DEFAULT_MAX_POINTS = 65536
# Depth samples marched per round (rays that hit stop after their round).
DEFAULT_CHUNK_STEPS = 4


@dataclasses.dataclass(frozen=True)
class OrthoCamera:
    """An orthographic camera: rotation (3, 3) camera-to-world with columns image right, image up, toward the
    viewer (:func:`gdna_cli.render.camera_rotation`); center (3,) the frame centre; half_extent (m) the half
    side of the square the image shows; size the image side in pixels."""

    rotation: torch.Tensor
    center: torch.Tensor
    half_extent: float
    size: int


def pixel_coordinates(size: int, device=None, dtype=torch.float32) -> tuple[torch.Tensor, torch.Tensor]:
    """Image-plane coordinates of the pixel centres in units of half_extent: x (S, S) rightward, y (S, S) upward,
    row-major with row 0 at the top (OpenGL's, as pyrender renders)."""
    c = (2.0 * torch.arange(size, device=device, dtype=dtype) + 1.0) / size - 1.0  # (S,) left to right
    y, x = torch.meshgrid(-c, c, indexing="ij")
    return x, y


def orthographic_rays(camera: OrthoCamera, distance: float) -> tuple[torch.Tensor, torch.Tensor]:
    """One ray per pixel, starting ``distance`` toward the viewer from the frame centre's plane.

    Returns origins (S*S, 3) and unit directions (S*S, 3) (the view direction, -toward), row-major pixels.
    A point at ray parameter t is origin + t * direction; t = distance lies in the plane through the centre.
    """
    rot = camera.rotation
    x, y = pixel_coordinates(camera.size, rot.device, rot.dtype)
    plane = camera.center + camera.half_extent * (x.reshape(-1, 1) * rot[:, 0] + y.reshape(-1, 1) * rot[:, 1])
    origins = plane + distance * rot[:, 2]
    return origins, (-rot[:, 2]).expand_as(origins).contiguous()


@dataclasses.dataclass
class RayHits:
    """hit (R,) bool; depth (R,) ray parameter t of the hit (the far end where none); points (R, 3) posed
    hit points (zero where none); normals (R, 3) unit normals at the hits (zero where none); inside (R,) the
    ray parameter of the refined bracket's inside end (a sample known to be inside, just past the hit)."""

    hit: torch.Tensor
    depth: torch.Tensor
    points: torch.Tensor
    normals: torch.Tensor
    inside: torch.Tensor | None = None


def _query(fn: PosedOccupancy, points: torch.Tensor, may_query: PointTest | None, max_points: int) -> torch.Tensor:
    """Logits (M,) of points (M, 3) in chunks; -inf where ``may_query`` rejects the point."""
    out = torch.full((len(points),), -math.inf, device=points.device, dtype=points.dtype)
    rows = may_query(points).nonzero(as_tuple=True)[0] if may_query is not None else None
    todo = points if rows is None else points[rows]
    parts = [fn(todo[s:s + max_points]).to(points.dtype) for s in range(0, len(todo), max_points)]
    if parts:
        values = torch.cat(parts)
        if rows is None:
            out = values
        else:
            out[rows] = values
    return out


def march(
    posed_occupancy: PosedOccupancy,
    origins: torch.Tensor,
    directions: torch.Tensor,
    near: float | torch.Tensor,
    far: float | torch.Tensor,
    steps: int,
    secant_steps: int,
    *,
    level: float = 0.0,
    may_query: PointTest | None = None,
    normals_fn: NormalsFn | None = None,
    with_normals: bool = True,
    max_points: int = DEFAULT_MAX_POINTS,
    chunk_steps: int = DEFAULT_CHUNK_STEPS,
) -> RayHits:
    """March rays through a posed occupancy and refine the first outside-to-inside crossing of ``level``.

    origins, directions: (R, 3) (unit directions); near, far: floats or (R,) ray parameters of the first and
    last of ``steps`` uniform samples; ``secant_steps`` bracketed secant steps refine a crossing.
    posed_occupancy is called without gradients. Normals: ``normals_fn(points)`` when given, else the
    normalised negative gradient of the logit (autograd through ``posed_occupancy``); none (zeros) without
    ``with_normals``.
    """
    r = len(origins)
    device, dtype = origins.device, origins.dtype
    near_t = torch.as_tensor(near, device=device, dtype=dtype).expand(r)
    far_t = torch.as_tensor(far, device=device, dtype=dtype).expand(r)
    frac = torch.linspace(0.0, 1.0, steps, device=device, dtype=dtype) if steps > 1 else torch.zeros(1, device=device,
                                                                                                      dtype=dtype)
    hit = torch.zeros(r, dtype=torch.bool, device=device)
    lo_t = torch.zeros(r, device=device, dtype=dtype)  # bracket: outside end
    hi_t = torch.zeros(r, device=device, dtype=dtype)  # inside end
    lo_f = torch.zeros(r, device=device, dtype=dtype)
    hi_f = torch.zeros(r, device=device, dtype=dtype)
    with torch.no_grad():
        active = torch.arange(r, device=device)
        prev_t = prev_f = None  # the last sample of the previous round, per active ray
        for start in range(0, steps, chunk_steps):
            if active.numel() == 0:
                break
            fr = frac[start:start + chunk_steps]  # (C,)
            t = near_t[active, None] + (far_t - near_t)[active, None] * fr  # (A, C)
            pts = origins[active, None] + t[..., None] * directions[active, None]
            f = (_query(posed_occupancy, pts.reshape(-1, 3), may_query, max_points).reshape(t.shape) - level)
            if prev_t is not None:
                t, f = torch.cat([prev_t[:, None], t], 1), torch.cat([prev_f[:, None], f], 1)
            else:  # the first sample of a ray has no predecessor: an inside start is no crossing
                t, f = torch.cat([t[:, :1], t], 1), torch.cat([torch.full_like(f[:, :1], math.inf), f], 1)
            inside = f[:, 1:] > 0
            done = inside.any(1)  # a ray stops at its first inside sample, crossing or not
            k = inside.int().argmax(1)  # that sample's index (valid where done)
            before = f.gather(1, k[:, None])[:, 0]  # the sample before it
            # a crossing needs a queried outside sample before it (not a rejected or an inside start)
            found = done & torch.isfinite(before) & (before <= 0)
            if found.any():
                rows = found.nonzero(as_tuple=True)[0]
                kk = k[rows]
                ids = active[rows]
                hit[ids] = True
                lo_t[ids], lo_f[ids] = t[rows, kk], f[rows, kk]
                hi_t[ids], hi_f[ids] = t[rows, kk + 1], f[rows, kk + 1]
            keep = ~done
            active = active[keep]
            prev_t, prev_f = t[keep, -1], f[keep, -1]
        ids = hit.nonzero(as_tuple=True)[0]
        depth = far_t.clone()
        inside_t = far_t.clone()
        depth[ids], inside_t[ids] = _secant(posed_occupancy, origins[ids], directions[ids], lo_t[ids], lo_f[ids], hi_t[ids],
                                            hi_f[ids], secant_steps, level, may_query, max_points)
    points = torch.zeros_like(origins)
    points[ids] = origins[ids] + depth[ids, None] * directions[ids]
    normals = torch.zeros_like(origins)
    if ids.numel() and with_normals:
        normals[ids] = (normals_fn or _gradient_normals(posed_occupancy, max_points))(points[ids]).to(dtype)
    return RayHits(hit, depth, points, normals, inside_t)


def _secant(fn: PosedOccupancy, origins: torch.Tensor, directions: torch.Tensor, a: torch.Tensor, fa: torch.Tensor,
            b: torch.Tensor, fb: torch.Tensor, steps: int, level: float, may_query: PointTest | None,
            max_points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Bracketed secant steps (Illinois regula falsi) on f(t) = logit - level with f(a) <= 0 < f(b).

    (M,) -> the last estimate t (M,) and the bracket's final inside end b (M,).
    """
    if steps == 0 or len(a) == 0:
        return b, b
    fa = fa.clone()
    fb = fb.clone()
    fa = torch.where(torch.isfinite(fa), fa, torch.full_like(fa, -1.0) * fb.abs().clamp_min(1.0))
    side = torch.zeros_like(a)  # +1: b moved last, -1: a moved last (Illinois halves the stale end)
    t = b
    for _ in range(steps):
        denom = fb - fa
        t = torch.where(denom > 0, a - fa * (b - a) / torch.where(denom > 0, denom, torch.ones_like(denom)), (a + b) / 2)
        t = torch.minimum(torch.maximum(t, torch.minimum(a, b)), torch.maximum(a, b))
        ft = _query(fn, origins + t[:, None] * directions, may_query, max_points) - level
        ft = torch.where(torch.isfinite(ft), ft, torch.full_like(ft, -1.0) * fb.abs().clamp_min(1.0))
        inside = ft > 0
        # Illinois: when the same end is kept twice, halve its value so the estimate leaves it.
        fa = torch.where(inside & (side > 0), fa / 2, fa)
        fb = torch.where(~inside & (side < 0), fb / 2, fb)
        b, fb = torch.where(inside, t, b), torch.where(inside, ft, fb)
        a, fa = torch.where(inside, a, t), torch.where(inside, fa, ft)
        side = torch.where(inside, torch.ones_like(side), -torch.ones_like(side))
    return t, b


def _gradient_normals(fn: PosedOccupancy, max_points: int) -> NormalsFn:
    """Outward unit normals -grad(logit) / |grad(logit)| by autograd through ``fn``."""

    def normals(points: torch.Tensor) -> torch.Tensor:
        parts = []
        for s in range(0, len(points), max_points):
            x = points[s:s + max_points].detach().requires_grad_(True)
            with torch.enable_grad():
                (grad,) = torch.autograd.grad(fn(x).sum(), x)
            parts.append(F.normalize(-grad, dim=-1))
        return torch.cat(parts)

    return normals


# --------------------------------------------------------------------------------------
# Which points to query: near a point set
# --------------------------------------------------------------------------------------


@dataclasses.dataclass
class ProximityGrid:
    """Voxels (D, H, W) bool over a box from ``lo`` (z, y, x order) marking every cell that may hold a point within
    ``margin`` of a point set: the cells whose centres lie within margin + sqrt(3) x cell of a point's cell centre
    (conservative: each point is within sqrt(3)/2 cell of its cell's centre)."""

    occupied: torch.Tensor
    lo: torch.Tensor
    cell: float

    @staticmethod
    def around(points: torch.Tensor, margin: float, cell: float) -> ProximityGrid:
        """points: (V, 3) -> the grid over their box grown by the margin and two cells."""
        reach = margin + math.sqrt(3.0) * cell
        radius = math.ceil(reach / cell)
        lo = points.min(0).values - (radius + 1) * cell
        hi = points.max(0).values + (radius + 1) * cell
        dims = (torch.ceil((hi - lo) / cell).long() + 1).tolist()  # (x, y, z) cells
        cells = torch.unique(torch.floor((points - lo) / cell).long(), dim=0)  # (U, 3) x, y, z
        r = torch.arange(-radius, radius + 1, device=points.device)
        offsets = torch.stack(torch.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)
        offsets = offsets[offsets.float().norm(dim=-1) * cell <= reach]  # a ball of cells
        grid = torch.zeros(dims[2] * dims[1] * dims[0], dtype=torch.bool, device=points.device)
        for part in cells.split(max(1, (1 << 22) // len(offsets))):
            c = (part[:, None] + offsets).reshape(-1, 3)
            grid[(c[:, 2] * dims[1] + c[:, 1]) * dims[0] + c[:, 0]] = True
        return ProximityGrid(grid.reshape(dims[2], dims[1], dims[0]), lo, float(cell))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """x: (M, 3) -> (M,) bool: within the margin (by the grid)."""
        idx = torch.floor((x - self.lo) / self.cell).long()
        d, h, w = self.occupied.shape
        ok = (idx[:, 0] >= 0) & (idx[:, 0] < w) & (idx[:, 1] >= 0) & (idx[:, 1] < h) & (idx[:, 2] >= 0) & (idx[:, 2] < d)
        out = torch.zeros(len(x), dtype=torch.bool, device=x.device)
        good = idx[ok]
        out[ok] = self.occupied[good[:, 2], good[:, 1], good[:, 0]]
        return out

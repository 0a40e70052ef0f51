"""Regular 3D grids over axis-aligned boxes: voxel centres and trilinear lookups.

Volumes are (B, C, D, H, W) with D along z, H along y, W along x, their corners on the box's
corners (``align_corners=True``).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def grid_points(box_min: torch.Tensor, box_max: torch.Tensor, shape: tuple[int, int, int]) -> torch.Tensor:
    """The grid's sample points in (z, y, x) raster order. shape: (D, H, W) -> (D*H*W, 3) xyz."""
    d, h, w = shape
    zs = torch.linspace(float(box_min[2]), float(box_max[2]), d, device=box_min.device)
    ys = torch.linspace(float(box_min[1]), float(box_max[1]), h, device=box_min.device)
    xs = torch.linspace(float(box_min[0]), float(box_max[0]), w, device=box_min.device)
    z, y, x = torch.meshgrid(zs, ys, xs, indexing="ij")
    return torch.stack([x, y, z], dim=-1).reshape(-1, 3)


def sample_volume(volume: torch.Tensor, x: torch.Tensor, box_min: torch.Tensor, box_max: torch.Tensor) -> torch.Tensor:
    """Trilinear values at points, clamped at the border. volume: (B, C, D, H, W); x: (B, N, 3) -> (B, N, C)."""
    u = (2.0 * (x - box_min) / (box_max - box_min) - 1.0).to(volume.dtype)
    if volume.shape[0] == 1:  # one subject: split its rows over the threads
        return _lookup_rows(volume, u[0])[None]
    out = F.grid_sample(volume, u[:, :, None, None, :], mode="bilinear", padding_mode="border", align_corners=True)
    return out[:, :, :, 0, 0].transpose(1, 2)


def smoothstep_in_cells(x: torch.Tensor, box_min: torch.Tensor, box_max: torch.Tensor,
                        shape: tuple[int, int, int]) -> torch.Tensor:
    """Points moved inside their grid cell so that a trilinear lookup at them blends the cell's corners
    with smoothstep weights 3t^2 - 2t^3 instead of t: values C1 across cell faces (no facets in normals).

    x: (..., 3) xyz; shape: the grid's (D, H, W) -> (..., 3), clamped to the box like border padding.
    """
    cells = torch.tensor(shape[::-1], dtype=x.dtype, device=x.device) - 1.0  # (W, H, D) - 1 along x, y, z
    t = ((x - box_min) / (box_max - box_min)).clamp(0.0, 1.0) * cells
    corner = t.detach().floor().minimum(cells - 1.0)
    f = t - corner
    return box_min + (corner + f * f * (3.0 - 2.0 * f)) / cells * (box_max - box_min)


def voxel_rows(volume: torch.Tensor) -> torch.Tensor:
    """A volume as one row per voxel, for lookups by gather (:func:`sample_rows`).

    volume: (B, C, D, H, W), every side at least 2 -> (B * D * H * W, C), voxels in (subject, z, y, x) raster order.
    """
    b, c, d, h, w = volume.shape
    if min(d, h, w) < 2:
        raise ValueError(f"a trilinear lookup by rows needs at least 2 samples per side, got {(d, h, w)}")
    return volume.permute(0, 2, 3, 4, 1).reshape(-1, c).contiguous()


def sample_rows(rows: torch.Tensor, shape: tuple[int, int, int], x: torch.Tensor, subject: torch.Tensor | None,
                box_min: torch.Tensor, box_max: torch.Tensor) -> torch.Tensor:
    """Trilinear values at points from :func:`voxel_rows`, clamped at the border like :func:`sample_volume`.

    rows: of a (B, C, D, H, W) volume with (D, H, W) = ``shape``; x: (M, 3); subject: (M,) long, or None for one
    subject -> (M, C). Each point's 8 corner rows summed with their trilinear weights by one ``embedding_bag``
    call, which never writes the (M, 8, C) corners out (issue 21: 5 ms against 13 ms for a gather of the corners
    and three lerps, at 65536 points, C = 12, one thread; PyTorch runs grid_sample's 3D kernel without SIMD on
    the CPU). Differentiable in x and in ``rows``.
    """
    d, h, w = shape
    steps = torch.tensor([w - 1, h - 1, d - 1], dtype=x.dtype, device=x.device)  # cells along x, y, z
    t = ((x - box_min) / (box_max - box_min)).clamp(0.0, 1.0) * steps
    corner = t.detach().floor().minimum(steps - 1.0)
    fx, fy, fz = (t - corner).to(rows.dtype).unbind(1)
    ci = corner.long()
    base = (ci[:, 2] * h + ci[:, 1]) * w + ci[:, 0]
    if subject is not None:
        base = base + subject * (d * h * w)
    offsets = torch.tensor([(dz * h + dy) * w + dx for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)], device=x.device)
    gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
    yx = (gy * gx, gy * fx, fy * gx, fy * fx)
    weights = torch.stack([gz * a for a in yx] + [fz * a for a in yx], 1)  # (M, 8), corners in (dz, dy, dx) order
    return F.embedding_bag(base[:, None] + offsets, rows, per_sample_weights=weights, mode="sum")


# PyTorch's CPU 3D grid_sample runs its batch entries in parallel and each entry serially: rows
# are split into one batch entry per thread (of the same volume, expanded without a copy) when
# each gets at least this many.
ROWS_PER_THREAD = 16384


def _lookup_rows(volume: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Trilinear lookups of rows in one volume. volume: (1, C, D, H, W); u: (M, 3) in [-1, 1] -> (M, C),
    a transposed view of a (C, M) tensor (the layout the CPU kernel writes)."""
    m = len(u)
    parts = min(torch.get_num_threads(), m // ROWS_PER_THREAD) if volume.device.type == "cpu" else 1
    if parts <= 1:
        out = F.grid_sample(volume, u[None, :, None, None, :], mode="bilinear", padding_mode="border", align_corners=True)
        return out[0, :, :, 0, 0].transpose(0, 1)
    rows = -(-m // parts)
    u = torch.cat([u, u.new_zeros(parts * rows - m, 3)])
    out = F.grid_sample(volume.expand(parts, -1, -1, -1, -1), u.reshape(parts, rows, 1, 1, 3), mode="bilinear",
                        padding_mode="border", align_corners=True)
    return out[:, :, :, 0, 0].transpose(0, 1).reshape(-1, parts * rows)[:, :m].T

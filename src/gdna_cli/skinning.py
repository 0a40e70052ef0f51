"""Linear blend skinning of many frames at once: the reposing kernel behind ``gdna repose`` and ``api.repose``.

For frames t, bones j and a vertex with weights w_j, position x and normal n, the posed vertex is
``sum_j w_j A_tj [x; 1]`` and the posed normal the re-normalised ``sum_j w_j R_tj n`` (R_tj the
linear part of A_tj). The kernel works on tiles of vertices and chunks of frames:

1. one GEMM blends every frame's transforms for the tile: weights (b, J) @ rows (J, 4 * 3 * T),
   column ``k * 3T + c * T + t`` holding ``A_tj[c, k]``, so the blended matrices come out as
   (b, 4, 3T) planes, one per column k of the 3 x 4 transform;
2. one batched matmul applies them: [[x, 1], [n, 0]] (b, 2, 4) @ (b, 4, 3T) -> positions and
   normals (b, 2, 3, T), component-major, so normalising the normals is a few contiguous
   multiply-adds;
3. the tile is copied into the frame-major output (T, V, 3).

A tile's blended block (b x 12T floats) stays in cache; tiles run on Python threads
(:mod:`gdna_cli.threads`). All weights are used (no top-k), so the result is the exact LBS in
float32 arithmetic. Shapes are in the docstrings; the device is the inputs'.
"""

from __future__ import annotations

import dataclasses

import torch

from gdna_cli.threads import run_ranges, worker_count


@dataclasses.dataclass(frozen=True)
class SkinningConfig:
    """Chunk and tile sizes (measured with benchmarks/repose.py on the 2-core development CPU, 100k vertices)."""

    # Frames blended per GEMM. 32 and 64 ran alike (about 150 frames/s per core); 16 is half as fast, because
    # MKL's batched matmul takes a slow path for (b, 2, 4) @ (b, 4, 48).
    frames: int = 32
    # At most this many output floats per chunk (frames x V x 6): bounds the memory of very large meshes.
    max_chunk_floats: int = 1 << 25
    # Vertices per tile: the tile's blended block is tile x 12 x frames floats (1.5 MB at 1024 x 32, in L3).
    # 512 to 1024 ran alike; 256 was 10 % slower (more operator calls).
    tile: int = 1024
    # Smallest normal length divided by when re-normalising posed normals.
    normal_eps: float = 1e-12


DEFAULT_SKINNING = SkinningConfig()


def frames_per_chunk(num_vertices: int, config: SkinningConfig = DEFAULT_SKINNING) -> int:
    """Frames skinned together for a mesh of num_vertices: config.frames, fewer for meshes too large for the budget."""
    return max(1, min(config.frames, config.max_chunk_floats // (6 * max(num_vertices, 1))))


def blend_rows(transforms: torch.Tensor) -> torch.Tensor:
    """(T, J, 4, 4) bone transforms -> (J, 4 * 3 * T) GEMM rows; column k * 3T + c * T + t holds A_tj[c, k]."""
    t, j = transforms.shape[:2]
    return transforms[:, :, :3, :].permute(1, 3, 2, 0).reshape(j, 12 * t)


def homogeneous_pairs(vertices: torch.Tensor, normals: torch.Tensor) -> torch.Tensor:
    """(V, 3) positions and (V, 3) normals -> (V, 2, 4): rows [x, 1] and [n, 0]."""
    out = vertices.new_zeros(len(vertices), 2, 4)
    out[:, 0, :3] = vertices
    out[:, 0, 3] = 1.0
    out[:, 1, :3] = normals
    return out


def skin_tile(pairs: torch.Tensor, weights: torch.Tensor, rows: torch.Tensor, normal_eps: float,
              blend_buf: torch.Tensor | None = None, out_buf: torch.Tensor | None = None) -> torch.Tensor:
    """One tile: pairs (b, 2, 4), weights (b, J), rows (J, 12T) -> (b, 2, 3, T): posed positions and unit normals.

    blend_buf (>= b, 12T) and out_buf (>= b, 6T): scratch reused across tiles (None: allocated here).
    """
    b = len(weights)
    t = rows.shape[1] // 12
    blended = torch.mm(weights, rows, out=blend_buf[:b]) if blend_buf is not None else torch.mm(weights, rows)
    blended = blended.view(b, 4, 3 * t)
    if out_buf is not None:
        out = torch.bmm(pairs, blended, out=out_buf[:b].view(b, 2, 3 * t))
    else:
        out = torch.bmm(pairs, blended)
    out = out.view(b, 2, 3, t)
    n = out[:, 1]
    inv = n[:, 0] * n[:, 0]
    inv.addcmul_(n[:, 1], n[:, 1]).addcmul_(n[:, 2], n[:, 2]).clamp_min_(normal_eps * normal_eps).rsqrt_()
    n.mul_(inv[:, None])
    return out


def skin_frames(vertices: torch.Tensor, normals: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor,
                config: SkinningConfig = DEFAULT_SKINNING, workers: int | None = None,
                pairs: torch.Tensor | None = None, out: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed positions and unit normals of every frame of one chunk.

    vertices, normals: (V, 3); weights: (V, J); transforms: (T, J, 4, 4) canonical -> posed, all float32 on one
    device -> positions (T, V, 3), normals (T, V, 3), written into ``out`` when given (two (T, V, 3) tensors: a
    caller that reuses them saves the page faults of fresh memory). ``pairs``: :func:`homogeneous_pairs` of the
    mesh, when the caller keeps it across chunks. ``workers``: Python threads over the tiles (None: torch's
    thread count).
    """
    v, t = len(vertices), len(transforms)
    pairs = homogeneous_pairs(vertices, normals) if pairs is None else pairs
    rows = blend_rows(transforms.to(weights.dtype)).contiguous()
    pos, nrm = out if out is not None else (vertices.new_empty(t, v, 3), vertices.new_empty(t, v, 3))
    cpu = vertices.device.type == "cpu"
    step = config.tile if cpu else max(v, 1)  # an accelerator takes the mesh as one tile

    def tiles(start: int, stop: int) -> None:
        size = min(step, stop - start)
        blend_buf, out_buf = vertices.new_empty(size, 12 * t), vertices.new_empty(size, 6 * t)
        for s in range(start, stop, step):
            e = min(s + step, stop)
            tile = skin_tile(pairs[s:e], weights[s:e], rows, config.normal_eps, blend_buf, out_buf)
            pos[:, s:e] = tile[:, 0].permute(2, 0, 1)
            nrm[:, s:e] = tile[:, 1].permute(2, 0, 1)

    run_ranges(tiles, v, worker_count(workers) if cpu else 1, multiple=step)
    return pos, nrm

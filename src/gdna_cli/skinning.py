"""Linear blend skinning of many frames at once: the reposing kernel behind ``gdna repose`` and ``api.repose``.

For frames t, bones j and a vertex with weights w_j, position x and normal n, the posed vertex is
``sum_j w_j A_tj [x; 1]`` and the posed normal the re-normalised ``sum_j w_j R_tj n`` (R_tj the
linear part of A_tj). The kernel works on tiles of vertices and chunks of frames:

1. one GEMM blends every frame's transforms for the tile: weights (b, J) @ rows (J, 4 * T * 3),
   column ``k * 3T + t * 3 + c`` holding ``A_tj[c, k]``, so the blended matrices come out as
   four (b, T * 3) planes, one per column k of the 3 x 4 transform, each row frame-major;
2. three multiply-adds per output apply them: positions ``x_0 P_0 + x_1 P_1 + x_2 P_2 + P_3`` and
   normals ``n_0 P_0 + n_1 P_1 + n_2 P_2``, each a (b, T, 3) block already in the output's order;
3. the normals are re-normalised and the tile copied into the frame-major output (T, V, 3), rows of
   3 contiguous floats.

(The kernel before applied the planes by a batched matmul of (b, 2, 4) @ (b, 4, 3T) in component-major
order and transposed each tile on the way out; benchmarks/repose.py compares the two.) A tile's blended
block (b x 12T floats) stays in cache; tiles run on Python threads (:mod:`gdna_cli.threads`). All weights
are used (no top-k), so the result is the exact LBS in float32 arithmetic. Shapes are in the docstrings;
the device is the inputs'.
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
    """(T, J, 4, 4) bone transforms -> (J, 4 * T * 3) GEMM rows; column k * 3T + t * 3 + c holds A_tj[c, k]."""
    t, j = transforms.shape[:2]
    return transforms[:, :, :3, :].permute(1, 3, 0, 2).reshape(j, 12 * t)


def skin_tile(vertices: torch.Tensor, normals: torch.Tensor, weights: torch.Tensor, rows: torch.Tensor,
              normal_eps: float, scratch: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor] | None = None
              ) -> tuple[torch.Tensor, torch.Tensor]:
    """One tile: vertices, normals (b, 3), weights (b, J), rows (J, 12T) -> positions and unit normals (b, T, 3).

    scratch: (blended (>= b, 12T), positions (>= b, 3T), normals (>= b, 3T), lengths (>= b, T)) reused across
    tiles (None: allocated here); the results are views of it.
    """
    b = len(weights)
    t = rows.shape[1] // 12
    if scratch is None:
        scratch = (weights.new_empty(b, 12 * t), weights.new_empty(b, 3 * t), weights.new_empty(b, 3 * t),
                   weights.new_empty(b, t))
    blend_buf, pos_buf, nrm_buf, len_buf = scratch
    planes = torch.mm(weights, rows, out=blend_buf[:b]).view(b, 4, 3 * t)
    x, n = vertices[:, :, None], normals[:, :, None]  # (b, 3, 1): one scalar per row, broadcast along the plane
    pos = torch.addcmul(planes[:, 3], planes[:, 0], x[:, 0], out=pos_buf[:b])
    pos.addcmul_(planes[:, 1], x[:, 1]).addcmul_(planes[:, 2], x[:, 2])
    nrm = torch.mul(planes[:, 0], n[:, 0], out=nrm_buf[:b])
    nrm.addcmul_(planes[:, 1], n[:, 1]).addcmul_(planes[:, 2], n[:, 2])
    nrm = nrm.view(b, t, 3)
    inv = torch.mul(nrm[..., 0], nrm[..., 0], out=len_buf[:b])
    inv.addcmul_(nrm[..., 1], nrm[..., 1]).addcmul_(nrm[..., 2], nrm[..., 2]).clamp_min_(normal_eps * normal_eps).rsqrt_()
    nrm.mul_(inv[..., None])
    return pos.view(b, t, 3), nrm


def skin_frames(vertices: torch.Tensor, normals: torch.Tensor, weights: torch.Tensor, transforms: torch.Tensor,
                config: SkinningConfig = DEFAULT_SKINNING, workers: int | None = None,
                out: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Posed positions and unit normals of every frame of one chunk.

    vertices, normals: (V, 3); weights: (V, J); transforms: (T, J, 4, 4) canonical -> posed, all float32 on one
    device -> positions (T, V, 3), normals (T, V, 3), written into ``out`` when given (two (T, V, 3) tensors: a
    caller that reuses them saves the page faults of fresh memory). ``workers``: Python threads over the tiles
    (None: torch's thread count).
    """
    v, t = len(vertices), len(transforms)
    rows = blend_rows(transforms.to(weights.dtype)).contiguous()
    pos, nrm = out if out is not None else (vertices.new_empty(t, v, 3), vertices.new_empty(t, v, 3))
    cpu = vertices.device.type == "cpu"
    step = config.tile if cpu else max(v, 1)  # an accelerator takes the mesh as one tile

    def tiles(start: int, stop: int) -> None:
        size = min(step, stop - start)
        scratch = (vertices.new_empty(size, 12 * t), vertices.new_empty(size, 3 * t), vertices.new_empty(size, 3 * t),
                   vertices.new_empty(size, t))
        for s in range(start, stop, step):
            e = min(s + step, stop)
            p, n = skin_tile(vertices[s:e], normals[s:e], weights[s:e], rows, config.normal_eps, scratch)
            pos[:, s:e] = p.transpose(0, 1)
            nrm[:, s:e] = n.transpose(0, 1)

    run_ranges(tiles, v, worker_count(workers) if cpu else 1, multiple=step)
    return pos, nrm

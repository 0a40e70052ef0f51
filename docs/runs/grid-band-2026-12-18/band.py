"""Experiment (issue 17, not in the product): the skinning grid evaluated only within BAND m of each subject's
canonical body, every other voxel taking its nearest evaluated voxel's weights, against the whole grid.

Run from the repository root: python docs/runs/grid-band-2026-12-18/band.py 0.2
The default model's first 8 training subjects, posed by 8 frames of "walk"; 2000 points near each body (3 cm noise)
and 250 uniform in its box grown by 10 cm. Prints the grid build time of each (the second of two, 2 threads) and
how far the posed occupancy of the grid's roots (no correction, as the training's forward before its implicit
step) agrees.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

from gdna_cli.body import load_body_model
from gdna_cli.formats.modelfile import load_model_file
from gdna_cli.formats.poses import load_pose
from gdna_cli.model import deformer
from gdna_cli.model.grids import grid_points

SUBJECTS = 8
NEAR, UNIFORM = 2000, 250


def band_maps(body, betas: torch.Tensor, pts: np.ndarray, band: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows of the (B G) grid points to evaluate, and for every row the evaluated row it takes its weights from."""
    g, sel, src = len(pts), [], []
    for i in range(len(betas)):
        v = body.canonical_vertices(betas[i : i + 1])[0].numpy()
        idx = np.flatnonzero(cKDTree(v).query(pts)[0] < band)
        nearest = idx[cKDTree(pts[idx]).query(pts)[1]]
        sel.append(torch.from_numpy(idx + i * g))
        src.append(torch.from_numpy(nearest + i * g))
    return torch.cat(sel), torch.cat(src)


def band_grid(weights_fn, transforms, box_min, box_max, shape, maps) -> deformer.SkinningGrid:
    """deformer.build_skinning_grid with the field evaluated at the rows ``maps`` selects only."""
    sel, src = maps
    b = transforms.shape[0]
    pts = grid_points(box_min, box_max, shape)
    g = len(pts)
    rows, subject = pts.repeat(b, 1), torch.arange(b).repeat_interleave(g)
    w_sel = deformer.chunked_rows(weights_fn, rows[sel], subject[sel])
    w = torch.zeros(b * g, w_sel.shape[1])
    w[sel] = w_sel
    w = w[src]
    blended = deformer.blend_rows(w, transforms, subject).reshape(b, g, 12)

    def to_grid(t: torch.Tensor) -> torch.Tensor:
        return t.transpose(1, 2).reshape(b, t.shape[-1], *shape).contiguous()

    return deformer.SkinningGrid(to_grid(blended), to_grid(w.reshape(b, g, -1)), box_min, box_max)


def main() -> None:
    band = float(sys.argv[1]) if len(sys.argv) > 1 else 0.2
    torch.set_num_threads(2)
    torch.set_flush_denormal(True)
    mf = load_model_file("src/gdna_cli/assets/models/default.pt")
    model, body = mf.model, load_body_model()
    betas = mf.train_betas[:SUBJECTS].float()
    z = mf.train_latents["z_shape"][:SUBJECTS].float()
    rot = torch.from_numpy(load_pose("walk", rig=mf.rig).rotvec[::4][:SUBJECTS]).float()
    gen = torch.Generator().manual_seed(0)
    shape = model.config.skinning_grid
    maps = band_maps(body, betas, grid_points(model.box_min, model.box_max, shape).numpy(), band)
    whole_build = deformer.build_skinning_grid

    def banded(weights_fn, transforms, box_min, box_max, grid_shape):
        return band_grid(weights_fn, transforms, box_min, box_max, grid_shape, maps)

    with torch.no_grad():
        rest = body.rest(betas)
        transforms = body.bone_transforms(rest.joints, rot) @ torch.linalg.inv(body.canonical_transforms(rest.joints))
        verts = body.posed_vertices(betas, rot)
        near = verts[:, torch.randint(verts.shape[1], (NEAR,), generator=gen)]
        near = near + 0.03 * torch.randn(SUBJECTS, NEAR, 3, generator=gen)
        lo, hi = verts.amin(1, keepdim=True) - 0.1, verts.amax(1, keepdim=True) + 0.1
        x = torch.cat([near, lo + (hi - lo) * torch.rand(SUBJECTS, UNIFORM, 3, generator=gen)], 1)
        volume = model.features(z)
        logits, seconds = {}, {}
        for name, build in (("whole", whole_build), ("band", banded)) * 2:
            start = time.perf_counter()
            build(model.weights_fn(betas, z), transforms, model.box_min, model.box_max, shape)
            seconds[name] = time.perf_counter() - start
            deformer.build_skinning_grid = build
            logits[name] = model.posed_occupancy(x, transforms, betas, z, volume, with_gradients=False).logits
        deformer.build_skinning_grid = whole_build
    a, b = logits["whole"], logits["band"]
    agree = (a > 0) == (b > 0)
    print(f"band {band} m: evaluated {len(maps[0]) / len(maps[1]) * 100:.1f} % of the grid; build {seconds['whole']:.3f} s "
          f"whole, {seconds['band']:.3f} s band; sign agreement near {agree[:, :NEAR].float().mean():.5f}, uniform "
          f"{agree[:, NEAR:].float().mean():.5f}; |logit difference| > 0.01 for {((a - b).abs() > 0.01).float().mean():.4f}")


if __name__ == "__main__":
    main()

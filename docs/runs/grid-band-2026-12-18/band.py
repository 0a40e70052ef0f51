"""Experiment (issue 17; the product's option train.skinning_grid_band): the skinning grid evaluated only within
BAND m of each subject's canonical body, every other voxel taking its nearest evaluated voxel's weights
(deformer.voxel_band, build_skinning_grid's band), against the whole grid.

Run from the repository root: python docs/runs/grid-band-2026-12-18/band.py 0.2
The default model's first 8 training subjects, posed by 8 frames of "walk"; 2000 points near each body (3 cm noise)
and 250 uniform in its box grown by 10 cm. Prints the grid build time of each (the second of two, 2 threads) and
how far the posed occupancy of the grid's roots (no correction, as the training's forward before its implicit
step) agrees.
"""

from __future__ import annotations

import sys
import time

import torch

from gdna_cli.body import load_body_model
from gdna_cli.formats.modelfile import load_model_file
from gdna_cli.formats.poses import load_pose
from gdna_cli.model import deformer
from gdna_cli.model.grids import grid_points

SUBJECTS = 8
NEAR, UNIFORM = 2000, 250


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
    grid = grid_points(model.box_min, model.box_max, shape).numpy()
    bands = [deformer.voxel_band(grid, body.canonical_vertices(betas[i : i + 1])[0].numpy(), band)
             for i in range(SUBJECTS)]
    maps = deformer.stack_bands(bands, len(grid), torch.device("cpu"))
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
        for name, grid_band in (("whole", None), ("band", maps)) * 2:
            start = time.perf_counter()
            deformer.build_skinning_grid(model.weights_fn(betas, z), transforms, model.box_min, model.box_max, shape,
                                         grid_band)
            seconds[name] = time.perf_counter() - start
            logits[name] = model.posed_occupancy(x, transforms, betas, z, volume, with_gradients=False,
                                                 grid_band=grid_band).logits
    a, b = logits["whole"], logits["band"]
    agree = (a > 0) == (b > 0)
    print(f"band {band} m: evaluated {len(maps.rows) / len(maps.source) * 100:.1f} % of the grid; build {seconds['whole']:.3f} s "
          f"whole, {seconds['band']:.3f} s band; sign agreement near {agree[:, :NEAR].float().mean():.5f}, uniform "
          f"{agree[:, NEAR:].float().mean():.5f}; |logit difference| > 0.01 for {((a - b).abs() > 0.01).float().mean():.4f}")


if __name__ == "__main__":
    main()

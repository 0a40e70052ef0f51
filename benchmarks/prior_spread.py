"""Spread of sampled people under the old and the new latent prior (issue 17).

Usage: python benchmarks/prior_spread.py [--model M] [--count 8] [--resolution 128] [--seed 0] [--out DIR]

For the model (default: the shipped default.pt), samples --count avatars with each prior, exactly as
``gdna sample`` does (same seeds, same betas draws): "diagonal" (the per-dimension Gaussian of
``latent_gaussian``, the prior before model file version 2) and "pca" (the full-covariance Gaussian
in the span of the training codes, :mod:`gdna_cli.model.prior`). Also meshes the code of the first scan of
each training person (at most --count) with its own betas ("training codes": what the networks can
represent), and the spread
floor: the Chamfer between two independent point samplings of the same mesh (what identical
people score). Spread = mean pairwise Chamfer x 1e3, 4096 points per mesh, each mesh normalised
into [-1, 1]^3 by its bounding box (gdna_cli.evaluate.generation). With --out, writes a contact
sheet per row (front normal maps). Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--count", type=int, default=8)
    ap.add_argument("--resolution", type=int, default=128)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--truncation", type=float, default=None)
    ap.add_argument("--out", type=Path, default=None, help="folder for one contact sheet per row")
    args = ap.parse_args()

    from gdna_cli.body import load_body_model
    from gdna_cli.evaluate.generation import SPREAD_POINTS, chamfer, mesh_point_set, spread
    from gdna_cli.formats.modelfile import default_model_path, load_model_file
    from gdna_cli.inference import InferenceConfig, canonical_mesh, sample_avatar

    path = args.model or default_model_path()
    mf = load_model_file(path)
    body = load_body_model()
    config = InferenceConfig(resolution=args.resolution)
    meshes: dict[str, list] = {}
    seconds: dict[str, float] = {}
    for prior in ("diagonal", "pca"):
        start = time.perf_counter()
        meshes[prior] = []
        for k in range(args.count):
            a = sample_avatar(mf, body, k, args.seed, truncation=args.truncation, config=config, prior=prior)
            meshes[prior].append((a.vertices, a.faces, a.normals))
        seconds[prior] = (time.perf_counter() - start) / args.count
    start = time.perf_counter()
    meshes["training codes"] = []
    # one code per training person (scan ids <person>_p<k>: the first scan of each), at most --count
    firsts = {}
    for i, sid in enumerate(mf.train_ids):
        firsts.setdefault(sid.split("_p")[0], i)
    for i in list(firsts.values())[:args.count]:
        m = canonical_mesh(mf.model, mf.train_betas[i:i + 1], mf.train_latents["z_shape"][i:i + 1], config)
        meshes["training codes"].append((m.vertices, m.faces, m.normals))
    seconds["training codes"] = (time.perf_counter() - start) / max(len(meshes["training codes"]), 1)

    rows = {}
    for name, ms in meshes.items():
        # the samples' points are those of gdna eval generation (stream 0); the training codes' their own
        seeds = [[args.seed, 0 if name != "training codes" else 3, k, 0] for k in range(len(ms))]
        pts = np.stack([mesh_point_set(v, f, SPREAD_POINTS, seed=s) for s, (v, f, _) in zip(seeds, ms)])
        rows[name] = spread(pts)
    v, f, _ = meshes["pca"][0]
    floor = chamfer(mesh_point_set(v, f, SPREAD_POINTS, seed=1), mesh_point_set(v, f, SPREAD_POINTS, seed=2)) * 1e3
    codes = mf.train_latents["z_shape"].double()
    prior = mf.latent_prior["z_shape"]

    if args.out is not None:
        from gdna_cli.geometry import vertex_normals
        from gdna_cli.render import contact_sheet, render_normal_maps, save_png

        args.out.mkdir(parents=True, exist_ok=True)
        for name, ms in meshes.items():
            images = [render_normal_maps(np.asarray(v, np.float64), f, np.asarray(n if n is not None else vertex_normals(v, f),
                                         np.float64), [0.0], 256, 0.05)[0][0] for v, f, n in ms]
            labels = [f"{name} {k}" for k in range(len(ms))]
            save_png(args.out / f"{name.replace(' ', '_')}.png", contact_sheet(images, labels, columns=len(images)))

    print(f"spread (mean pairwise Chamfer x1e3, {SPREAD_POINTS} points per mesh, bbox-normalised) of {args.count} meshes "
          f"at resolution {args.resolution}; model {path} ({len(codes)} training codes, PCA rank "
          f"{len(prior['scale'])}); seed {args.seed}, truncation {args.truncation}")
    print(f"{'set':>16} {'spread':>8} {'s/mesh':>7}")
    for name, value in rows.items():
        print(f"{name:>16} {value:>8.2f} {seconds[name]:>7.2f}")
    print(f"{'floor':>16} {floor:>8.2f}   (one mesh against itself, two point samplings)")
    print(json.dumps({"benchmark": "prior_spread", "model": str(path), "count": args.count, "resolution": args.resolution,
                      "seed": args.seed, "truncation": args.truncation,
                      "spread_x1e3": {k: round(v, 3) for k, v in rows.items()}, "floor_x1e3": round(floor, 3),
                      "pca_rank": int(len(prior["scale"])),
                      "seconds_per_mesh": {k: round(v, 2) for k, v in seconds.items()}}))


if __name__ == "__main__":
    main()

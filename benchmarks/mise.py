"""Benchmark MISE against dense evaluation of the same network on the same 257^3 grid.

Usage: python benchmarks/mise.py [--model RUN/model.pt] [--resolution 256] [--fit-steps 300] [--samples 4]
                                 [--dense-cache DIR]
Without --model the network is cpu-small's, its occupancy fitted to the neutral canonical Anny
body first (a few minutes; not timed). The grid is a cube around the model's canonical box, so
dense evaluation at --resolution 256 is exactly 257^3 queries. The first case is the model's
first training code; --samples N adds N avatars drawn as ``gdna sample --seed SEED`` draws its
samples 0..N-1 (latents from the model's default prior, betas from inference.py's draws). Three
methods per case, side by side: MISE as ``gdna sample`` runs it (InferenceConfig's defaults: surface
tracking from 8^3), MISE as it ran before (from 32^3, Lipschitz band 0.87, no tracking), and dense.
Dense evaluation is 17M queries a case (15 to 20 minutes on the loaded 2-core machine): with
--dense-cache DIR each case's dense mesh, query count and seconds are kept in DIR (keyed by the
model file's digest, the case and the resolution) and read back by later runs, which say so.
Prints a table (every case), then one JSON line of the figures: the top-level fields are the first
case's, ``samples`` holds each drawn avatar's, ``worst`` the worst over all cases.
Targets (the core issue): at least 60x fewer queries and meshes that agree after keeping the
largest component (exact point-to-triangle Chamfer at most 0.1 mm, max vertex distance at most
2 mm), on every case. The time ratio is reported (the inference issue's 40x) but not a target here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

TARGET_QUERY_RATIO = 60.0
TARGET_CHAMFER_M = 1e-4
TARGET_MAX_VERTEX_M = 2e-3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--fit-steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--samples", type=int, default=0, help="also mesh this many sampled avatars (0..N-1 of --seed)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dense-cache", type=Path, default=None, help="keep and reuse the dense meshes here")
    args = ap.parse_args()
    import numpy as np
    import torch
    from _models import ensure_model

    from gdna_cli.evaluate.chamfer import chamfer_distances
    from gdna_cli.fileio import file_sha256
    from gdna_cli.formats.modelfile import load_model_file
    from gdna_cli.inference import InferenceConfig, draw_betas, draw_latent, extract_canonical_mesh, sample_rng

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        path, what = ensure_model(args.model, Path(tmp), args.fit_steps)
        mf = load_model_file(path)
        digest = file_sha256(path)[:16]
    m = mf.model
    lo, hi = m.box_min.numpy().astype(np.float64), m.box_max.numpy().astype(np.float64)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    cube = (centre - half, centre + half)
    # Both meshes keep their largest component, as sampling does: a briefly fitted network has small
    # floaters far from the body that dense evaluation finds and MISE's 32^3 start may skip.
    config = InferenceConfig(resolution=args.resolution)
    before_config = dataclasses.replace(config, base_resolution=32, track=False, lipschitz_band=0.87)
    dense_config = dataclasses.replace(config, base_resolution=args.resolution)
    cases = [("train code 0", mf.train_betas[:1].float(), mf.train_latents["z_shape"][:1].float())]
    for k in range(args.samples):  # the draws of sample_avatar(index=k, seed=args.seed), no truncation
        rng = sample_rng(args.seed, k)
        prior = mf.prior()
        z_shape = draw_latent(prior["z_shape"], rng, None)
        draw_latent(prior["z_detail"], rng, None)
        betas = draw_betas(mf.train_betas.numpy(), rng, config)
        cases.append((f"sample {k}", torch.from_numpy(betas)[None], torch.from_numpy(z_shape)[None]))

    def dense_mesh(label, betas, z):
        """The dense mesh of a case: (vertices, faces, queries, seconds, cached)."""
        key = f"{digest}-{args.resolution}-{label.replace(' ', '_')}-seed{args.seed}.npz"
        if args.dense_cache is not None and (args.dense_cache / key).is_file():
            d = np.load(args.dense_cache / key)
            return d["vertices"], d["faces"], int(d["queries"]), float(d["seconds"]), True
        start = time.perf_counter()
        v, f, stats = extract_canonical_mesh(m, betas, z, dense_config, bounds=cube)
        seconds = time.perf_counter() - start
        if args.dense_cache is not None:
            args.dense_cache.mkdir(parents=True, exist_ok=True)
            np.savez(args.dense_cache / key, vertices=v, faces=f, queries=stats.queries, seconds=seconds)
        return v, f, stats.queries, seconds, False

    results = []
    warm = False
    load_before = os.getloadavg()[0]
    for label, betas, z in cases:
        if not warm:  # warm-up (imports, allocator), not timed
            extract_canonical_mesh(m, betas, z, config, bounds=cube)
            warm = True
        rows, meshes = {}, {}
        for name, cfg in (("MISE", config), ("before", before_config)):
            start = time.perf_counter()
            v, f, stats = extract_canonical_mesh(m, betas, z, cfg, bounds=cube)  # generator included, as before
            rows[name] = (stats.queries, time.perf_counter() - start)
            meshes[name] = (v, f)
        v, f, q, sec, cached = dense_mesh(label, betas, z)
        rows["dense"], meshes["dense"] = (q, sec), (v, f)
        r = {"case": label, "rows": rows, "faces": {k: len(f) for k, (_, f) in meshes.items()}, "grid": list(stats.shape),
             "dense_cached": cached}
        for name in ("MISE", "before"):
            a, b = chamfer_distances(*meshes[name], *meshes["dense"])
            r[name] = {"q_ratio": q / rows[name][0], "t_ratio": sec / rows[name][1], "chamfer": 0.5 * (a.mean() + b.mean()),
                       "max_dist": float(max(a.max(), b.max()))}
        r.update(r["MISE"])
        results.append(r)
    load_after = os.getloadavg()[0]

    grid = results[0]["grid"]
    print(f"MISE vs dense, {what}; grid {grid[0]}x{grid[1]}x{grid[2]}, MISE from {config.base_resolution}^3 in "
          f"{round(np.log2(args.resolution / config.base_resolution))} steps (before: from 32^3), float32, "
          f"{args.threads} thread(s); load average {load_before:.1f} before, {load_after:.1f} after")
    print(f"{'case':>12} {'method':>6} {'queries':>10} {'% dense':>8} {'seconds':>8} {'faces':>8} {'q ratio':>8} "
          f"{'t ratio':>8} {'Chamfer mm':>10} {'max mm':>8}")
    for r in results:
        for name, (q, s) in r["rows"].items():
            m_ = r.get(name)
            extra = (f"{m_['q_ratio']:>8.1f} {m_['t_ratio']:>8.1f} {m_['chamfer'] * 1e3:>10.4f} {m_['max_dist'] * 1e3:>8.3f}"
                     if m_ else (" (seconds from the cache)" if r["dense_cached"] else ""))
            print(f"{r['case']:>12} {name:>6} {q:>10} {100 * q / r['rows']['dense'][0]:>8.2f} {s:>8.2f} "
                  f"{r['faces'][name]:>8} {extra}")
    first = results[0]
    print(f"ratios dense/MISE ({first['case']}): queries {first['q_ratio']:.1f}x (target {TARGET_QUERY_RATIO:g}x; before "
          f"{first['before']['q_ratio']:.1f}x), time {first['t_ratio']:.1f}x")
    print(f"Chamfer (exact point-to-triangle, symmetric mean): {first['chamfer'] * 1e3:.4f} mm; max vertex distance "
          f"{first['max_dist'] * 1e3:.3f} mm (targets: mean <= {TARGET_CHAMFER_M * 1e3:g} mm, "
          f"max <= {TARGET_MAX_VERTEX_M * 1e3:g} mm, on every case)")

    def meets(r):
        return bool(r["q_ratio"] >= TARGET_QUERY_RATIO and r["chamfer"] <= TARGET_CHAMFER_M
                    and r["max_dist"] <= TARGET_MAX_VERTEX_M)

    def figures(r):
        b = r["before"]
        return {"mise_queries": r["rows"]["MISE"][0], "dense_queries": r["rows"]["dense"][0],
                "mise_seconds": round(r["rows"]["MISE"][1], 3), "dense_seconds": round(r["rows"]["dense"][1], 3),
                "query_ratio": round(r["q_ratio"], 2), "time_ratio": round(r["t_ratio"], 2),
                "chamfer_mm": round(r["chamfer"] * 1e3, 5), "max_vertex_distance_mm": round(r["max_dist"] * 1e3, 4),
                "before_queries": r["rows"]["before"][0], "before_query_ratio": round(b["q_ratio"], 2),
                "before_chamfer_mm": round(b["chamfer"] * 1e3, 5),
                "before_max_vertex_distance_mm": round(b["max_dist"] * 1e3, 4), "dense_cached": r["dense_cached"]}

    worst = {"query_ratio": round(min(r["q_ratio"] for r in results), 2),
             "chamfer_mm": round(max(r["chamfer"] for r in results) * 1e3, 5),
             "max_vertex_distance_mm": round(max(r["max_dist"] for r in results) * 1e3, 4)}
    print(json.dumps({"benchmark": "mise", "network": what, "grid": grid, **figures(first),
                      "samples": [{"case": r["case"], **figures(r)} for r in results[1:]], "worst": worst,
                      "meets_targets": all(meets(r) for r in results), "load_average": [load_before, load_after]}))


if __name__ == "__main__":
    main()

"""Benchmark MISE against dense evaluation of the same network on the same 257^3 grid.

Usage: python benchmarks/mise.py [--model RUN/model.pt] [--resolution 256] [--fit-steps 300]
Without --model the network is cpu-small's, its occupancy fitted to the neutral canonical Anny
body first (a few minutes; not timed). The grid is a cube around the model's canonical box, so
dense evaluation at --resolution 256 is exactly 257^3 queries. Prints a table measured side by
side in this run, then one JSON line of the figures.
Targets (the inference issue): at least 50x fewer queries, at least 40x less time, and meshes
that agree (exact point-to-triangle Chamfer at most 0.1 mm) after keeping the largest component.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

TARGET_QUERY_RATIO = 50.0
TARGET_TIME_RATIO = 40.0
TARGET_CHAMFER_M = 1e-4


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--fit-steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import numpy as np
    import torch

    from _models import ensure_model
    from gdna_cli.inference import InferenceConfig, extract_canonical_mesh
    from gdna_cli.evaluate.chamfer import chamfer_distances
    from gdna_cli.formats.modelfile import load_model_file

    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        path, what = ensure_model(args.model, Path(tmp), args.fit_steps)
        mf = load_model_file(path)
    m = mf.model
    betas, z = mf.train_betas[:1], mf.train_latents["z_shape"][:1]
    lo, hi = m.box_min.numpy().astype(np.float64), m.box_max.numpy().astype(np.float64)
    centre, half = (lo + hi) / 2, (hi - lo).max() / 2
    cube = (centre - half, centre + half)
    # Both meshes keep their largest component, as sampling does: a briefly fitted network has small
    # floaters far from the body that dense evaluation finds and MISE's 32^3 start may skip.
    config = InferenceConfig(resolution=args.resolution)
    dense_config = dataclasses.replace(config, base_resolution=args.resolution)
    rows = {}
    meshes = {}
    extract_canonical_mesh(m, betas, z, config, bounds=cube)  # warm-up (imports, allocator), not timed
    for name, cfg in (("MISE", config), ("dense", dense_config)):
        start = time.perf_counter()
        v, f, stats = extract_canonical_mesh(m, betas, z, cfg, bounds=cube)
        rows[name] = (stats.queries, time.perf_counter() - start)
        meshes[name] = (v, f)
    a, b = chamfer_distances(*meshes["MISE"], *meshes["dense"])
    chamfer = 0.5 * (a.mean() + b.mean())
    grid = stats.shape
    q_ratio = rows["dense"][0] / rows["MISE"][0]
    t_ratio = rows["dense"][1] / rows["MISE"][1]
    print(f"MISE vs dense, {what}; grid {grid[0]}x{grid[1]}x{grid[2]}, MISE from {config.base_resolution}^3 in "
          f"{round(np.log2(args.resolution / config.base_resolution))} steps, float32, {args.threads} thread(s)")
    print(f"{'method':>6} {'queries':>10} {'% dense':>8} {'seconds':>8} {'faces':>8}")
    for name, (q, s) in rows.items():
        print(f"{name:>6} {q:>10} {100 * q / rows['dense'][0]:>8.2f} {s:>8.2f} {len(meshes[name][1]):>8}")
    print(f"ratios dense/MISE: queries {q_ratio:.1f}x (target {TARGET_QUERY_RATIO:g}x), time {t_ratio:.1f}x "
          f"(target {TARGET_TIME_RATIO:g}x)")
    print(f"Chamfer (exact point-to-triangle, symmetric mean): {chamfer * 1e3:.4f} mm; max vertex distance "
          f"{max(a.max(), b.max()) * 1e3:.3f} mm (target mean <= {TARGET_CHAMFER_M * 1e3:g} mm)")
    print(json.dumps({"benchmark": "mise", "network": what, "grid": list(grid), "mise_queries": rows["MISE"][0],
                      "dense_queries": rows["dense"][0], "mise_seconds": round(rows["MISE"][1], 3),
                      "dense_seconds": round(rows["dense"][1], 3), "query_ratio": round(q_ratio, 2),
                      "time_ratio": round(t_ratio, 2), "chamfer_mm": round(chamfer * 1e3, 5),
                      "max_vertex_distance_mm": round(max(a.max(), b.max()) * 1e3, 4),
                      "meets_targets": bool(q_ratio >= TARGET_QUERY_RATIO and t_ratio >= TARGET_TIME_RATIO
                                            and chamfer <= TARGET_CHAMFER_M)}))


if __name__ == "__main__":
    main()

"""Benchmark `gdna sample`: seconds per avatar at 256^3 after a warm-up, and peak RSS; float32 against bf16 autocast.

Usage: python benchmarks/sample.py [--model RUN/model.pt] [--count 3] [--resolution 256] [--fit-steps 300]
Without --model the network is cpu-small's, its occupancy fitted to the neutral canonical Anny
body first (a few minutes; not timed). Each precision runs in its own process (so peak RSS is
its own): load the model and the body, sample one avatar to warm up, then time --count more
(meshing, normals, skinning weights, the avatar; no disk writes). The meshes of both precisions
are compared (exact point-to-triangle Chamfer). Prints a table measured side by side in this run,
then one JSON line of the figures.
Targets (the inference issue): at most 2 s per avatar and 1.5 GB; bf16 only where it moves the mesh < 1 mm.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

TARGET_SECONDS = 2.0
TARGET_RSS_GB = 1.5
TARGET_BF16_CHAMFER_M = 1e-3


def child(model: Path, count: int, resolution: int, bf16: bool, out: Path, threads: int) -> None:
    import torch

    from gdna_cli.body import load_body_model
    from gdna_cli.formats.avatar import write_avatar
    from gdna_cli.formats.modelfile import load_model_file
    from gdna_cli.inference import InferenceConfig, sample_avatar

    torch.set_num_threads(threads)
    mf = load_model_file(model)
    body = load_body_model()
    config = InferenceConfig(resolution=resolution, bf16=bf16)
    sample_avatar(mf, body, 0, 0, config=config)  # warm-up
    seconds, vertices = [], []
    for k in range(1, count + 1):
        start = time.perf_counter()
        avatar = sample_avatar(mf, body, k, 0, config=config)
        seconds.append(time.perf_counter() - start)
        vertices.append(len(avatar.vertices))
        write_avatar(out / f"{k}.ply", avatar)  # outside the timing, for the comparison
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB
    print(json.dumps({"seconds": seconds, "vertices": vertices, "peak_rss_gb": rss_gb}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--count", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--fit-steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--child", nargs=2, metavar=("PRECISION", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.model, args.count, args.resolution, args.child[0] == "bf16", Path(args.child[1]), args.threads)
        return
    import numpy as np
    from _models import ensure_model

    from gdna_cli.evaluate.chamfer import chamfer_distances
    from gdna_cli.formats.avatar import read_avatar

    with tempfile.TemporaryDirectory() as tmp:
        path, what = ensure_model(args.model, Path(tmp), args.fit_steps)
        rows = {}
        for precision in ("float32", "bf16"):
            out = Path(tmp) / precision
            out.mkdir()
            proc = subprocess.run([sys.executable, __file__, "--model", str(path), "--count", str(args.count),
                                   "--resolution", str(args.resolution), "--threads", str(args.threads),
                                   "--child", precision, str(out)], capture_output=True, text=True, check=True)
            rows[precision] = json.loads(proc.stdout.strip().splitlines()[-1])
        dists = []
        for k in range(1, args.count + 1):
            a = read_avatar(Path(tmp) / "float32" / f"{k}.ply")
            b = read_avatar(Path(tmp) / "bf16" / f"{k}.ply")
            d1, d2 = chamfer_distances(a.vertices, a.faces, b.vertices, b.faces)
            dists.append((0.5 * (d1.mean() + d2.mean()), max(d1.max(), d2.max())))
    chamfer_mm = max(d[0] for d in dists) * 1e3
    max_mm = max(d[1] for d in dists) * 1e3
    print(f"gdna sample at {args.resolution}^3, {what}; {args.count} avatars after a warm-up, {args.threads} thread(s)")
    print(f"{'precision':>9} {'s/avatar':>9} {'vertices':>9} {'peak RSS GB':>12} {'target/actual s':>16} "
          f"{'target/actual GB':>17}")
    for name, r in rows.items():
        sec = float(np.mean(r["seconds"]))
        print(f"{name:>9} {sec:>9.2f} {int(np.mean(r['vertices'])):>9} {r['peak_rss_gb']:>12.2f} "
              f"{TARGET_SECONDS / sec:>16.2f} {TARGET_RSS_GB / r['peak_rss_gb']:>17.2f}")
    speedup = np.mean(rows["float32"]["seconds"]) / np.mean(rows["bf16"]["seconds"])
    print(f"bf16 speed-up {speedup:.2f}x; bf16 vs float32 mesh: Chamfer {chamfer_mm:.4f} mm (worst sample), max vertex "
          f"distance {max_mm:.3f} mm (target Chamfer < {TARGET_BF16_CHAMFER_M * 1e3:g} mm)")
    best = "bf16" if chamfer_mm < TARGET_BF16_CHAMFER_M * 1e3 and speedup > 1 else "float32"
    sec_best = float(np.mean(rows[best]["seconds"]))
    print(json.dumps({"benchmark": "sample", "network": what, "resolution": args.resolution, "count": args.count,
                      "seconds_per_avatar_float32": round(float(np.mean(rows["float32"]["seconds"])), 3),
                      "seconds_per_avatar_bf16": round(float(np.mean(rows["bf16"]["seconds"])), 3),
                      "peak_rss_gb_float32": round(rows["float32"]["peak_rss_gb"], 3),
                      "peak_rss_gb_bf16": round(rows["bf16"]["peak_rss_gb"], 3), "bf16_speedup": round(float(speedup), 3),
                      "bf16_chamfer_mm": round(chamfer_mm, 5), "bf16_max_vertex_distance_mm": round(max_mm, 4),
                      "recommended": best, "meets_targets": bool(sec_best <= TARGET_SECONDS and
                                                                 rows[best]["peak_rss_gb"] <= TARGET_RSS_GB)}))


if __name__ == "__main__":
    main()

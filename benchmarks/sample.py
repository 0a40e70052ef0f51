"""Benchmark `gdna sample`: seconds per avatar at 256^3 after a warm-up, where the time goes, and peak RSS;
float32 against bf16 autocast, and against the code before (--baseline-src).

Usage: python benchmarks/sample.py [--model RUN/model.pt] [--count 3] [--resolution 256] [--fit-steps 300]
                                   [--threads N] [--baseline-src OLD_CHECKOUT/src]
Without --model the network is cpu-small's, its occupancy fitted to the neutral canonical Anny
body first (a few minutes; not timed). Each row runs in its own process (so peak RSS is its own):
load the model and the body, sample one avatar to warm up, then time --count more (meshing, normals,
skinning weights, the avatar; no disk writes), each stage timed on its own (wall and CPU seconds:
generator, MISE queries, the rest of MISE with marching cubes, largest component, normal queries,
skinning-weight queries, everything else; writing the avatar file is timed after the loop).
With --baseline-src (the src folder of a checkout of the code before, e.g. `git worktree add
/tmp/before <commit>`), a "before" row runs that code on the same samples, and the meshes are
compared with it. Meshes are compared with exact point-to-triangle Chamfer. Prints tables measured
side by side in this run with the load average, then one JSON line of the figures.
Targets (issue 21): at most 1.2 s per avatar on 2 threads; bf16 only where it moves the mesh < 0.5 mm.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

TARGET_SECONDS = 1.2
TARGET_RSS_GB = 1.5
TARGET_BF16_CHAMFER_M = 0.5e-3
STAGES = ("generator", "MISE queries", "MISE rest", "largest component", "normal queries", "weight queries", "other")


def _instrument(times: dict) -> None:
    """Time the stages of gdna_cli.inference.sample_avatar by wrapping the functions it calls (any version's)."""
    from gdna_cli import inference

    @contextlib.contextmanager
    def timed(name):
        start, cpu = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            w, c = times.setdefault(name, [0.0, 0.0])
            times[name] = [w + time.perf_counter() - start, c + time.process_time() - cpu]

    def wrap(name, label):
        fn = getattr(inference, name)

        def inner(*a, **k):
            with timed(label):
                return fn(*a, **k)

        setattr(inference, name, inner)

    wrap("feature_volume", "generator")
    wrap("extract_isosurface", "MISE all")
    wrap("largest_component", "largest component")
    wrap("occupancy_normals", "normal queries")
    wrap("vertex_skinning_weights", "weight queries")
    field = inference.occupancy_field

    def occupancy_field(*a, **k):
        f = field(*a, **k)

        def g(points):
            with timed("MISE queries"):
                return f(points)

        return g

    inference.occupancy_field = occupancy_field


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
    times: dict = {}
    _instrument(times)
    sample_avatar(mf, body, 0, 0, config=config)  # warm-up
    times.clear()
    seconds, cpu, vertices, queries = [], [], [], []
    for k in range(1, count + 1):
        start, start_cpu = time.perf_counter(), time.process_time()
        avatar = sample_avatar(mf, body, k, 0, config=config)
        seconds.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
        vertices.append(len(avatar.vertices))
        queries.append(int(avatar.provenance.get("mise_queries", 0)))
        start = time.perf_counter()
        write_avatar(out / f"{k}.ply", avatar)  # outside the timing, for the comparison
        w = times.setdefault("writing", [0.0, 0.0])
        times["writing"] = [w[0] + time.perf_counter() - start, w[1]]
    mise = times.pop("MISE all", [0.0, 0.0])
    q = times.get("MISE queries", [0.0, 0.0])
    times["MISE rest"] = [mise[0] - q[0], mise[1] - q[1]]
    staged = [sum(v[i] for k, v in times.items() if k != "writing") for i in (0, 1)]
    times["other"] = [sum(seconds) - staged[0], sum(cpu) - staged[1]]
    rss_gb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # Linux: KiB
    print(json.dumps({"seconds": seconds, "cpu_seconds": cpu, "vertices": vertices, "queries": queries,
                      "peak_rss_gb": rss_gb, "stages": {k: [v[0] / count, v[1] / count] for k, v in times.items()}}))


def _chamfer(dir_a: Path, dir_b: Path, count: int) -> tuple[float, float]:
    """(worst mean Chamfer, worst max vertex distance) in m between the avatars 1..count of two folders."""
    from gdna_cli.evaluate.chamfer import chamfer_distances
    from gdna_cli.formats.avatar import read_avatar

    worst = (0.0, 0.0)
    for k in range(1, count + 1):
        a, b = read_avatar(dir_a / f"{k}.ply"), read_avatar(dir_b / f"{k}.ply")
        d1, d2 = chamfer_distances(a.vertices, a.faces, b.vertices, b.faces)
        worst = (max(worst[0], 0.5 * (d1.mean() + d2.mean())), max(worst[1], float(max(d1.max(), d2.max()))))
    return worst


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--count", type=int, default=3)
    ap.add_argument("--resolution", type=int, default=256)
    ap.add_argument("--fit-steps", type=int, default=300)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--baseline-src", type=Path, default=None, help="src folder of the code to compare with")
    ap.add_argument("--no-bf16-row", action="store_true",
                    help="skip the bf16 row (slow where the CPU has no native bf16, e.g. AVX2 only)")
    ap.add_argument("--child", nargs=2, metavar=("PRECISION", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.model, args.count, args.resolution, args.child[0] == "bf16", Path(args.child[1]), args.threads)
        return
    import numpy as np
    from _models import ensure_model

    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        path, what = ensure_model(args.model, Path(tmp), args.fit_steps)
        runs = [("float32", "float32", None)] + ([] if args.no_bf16_row else [("bf16", "bf16", None)])
        if args.baseline_src is not None:
            runs.insert(0, ("before", "float32", Path(args.baseline_src).resolve()))
        rows = {}
        for name, precision, src in runs:
            out = Path(tmp) / name
            out.mkdir()
            env = dict(os.environ)
            if src is not None:
                env["PYTHONPATH"] = f"{src}{os.pathsep}{env.get('PYTHONPATH', '')}"
            proc = subprocess.run([sys.executable, __file__, "--model", str(path), "--count", str(args.count),
                                   "--resolution", str(args.resolution), "--threads", str(args.threads),
                                   "--child", precision, str(out)], capture_output=True, text=True, check=True, env=env)
            rows[name] = json.loads(proc.stdout.strip().splitlines()[-1])
        bf16_chamfer, bf16_max = (_chamfer(Path(tmp) / "float32", Path(tmp) / "bf16", args.count) if "bf16" in rows
                                  else (float("nan"), float("nan")))
        before = _chamfer(Path(tmp) / "before", Path(tmp) / "float32", args.count) if "before" in rows else None
    load_after = os.getloadavg()[0]

    print(f"gdna sample at {args.resolution}^3, {what}; {args.count} avatars after a warm-up, {args.threads} thread(s); "
          f"load average {load_before:.1f} before, {load_after:.1f} after")
    print(f"{'row':>8} {'s/avatar':>9} {'cpu s':>7} {'vertices':>9} {'queries':>8} {'peak RSS GB':>12} {'x before':>9} "
          f"{'target/actual s':>16}")
    base = float(np.mean(rows["before"]["seconds"])) if "before" in rows else None
    for name, r in rows.items():
        sec = float(np.mean(r["seconds"]))
        print(f"{name:>8} {sec:>9.2f} {np.mean(r['cpu_seconds']):>7.2f} {int(np.mean(r['vertices'])):>9} "
              f"{int(np.mean(r['queries'])):>8} {r['peak_rss_gb']:>12.2f} {base / sec if base else float('nan'):>9.2f} "
              f"{TARGET_SECONDS / sec:>16.2f}")
    print("where the time goes, per avatar (wall s / CPU s):")
    print(f"{'stage':>18} " + " ".join(f"{name:>15}" for name in rows))
    for stage in (*STAGES, "writing"):
        cells = []
        for r in rows.values():
            w, c = r["stages"].get(stage, [0.0, 0.0])
            cells.append(f"{w:>7.2f} / {c:>5.2f}")
        print(f"{stage:>18} " + " ".join(f"{c:>15}" for c in cells))
    speedup = (np.mean(rows["float32"]["seconds"]) / np.mean(rows["bf16"]["seconds"]) if "bf16" in rows
               else float("nan"))
    print(f"bf16 speed-up {speedup:.2f}x; bf16 vs float32 mesh: Chamfer {bf16_chamfer * 1e3:.4f} mm (worst sample), max "
          f"vertex distance {bf16_max * 1e3:.3f} mm (bf16 only where Chamfer < {TARGET_BF16_CHAMFER_M * 1e3:g} mm)")
    if before is not None:
        print(f"float32 mesh vs before: Chamfer {before[0] * 1e3:.4f} mm (worst sample), max vertex distance "
              f"{before[1] * 1e3:.3f} mm")
    best = "bf16" if bf16_chamfer < TARGET_BF16_CHAMFER_M and speedup > 1 else "float32"
    sec_best = float(np.mean(rows[best]["seconds"]))
    figures = {"benchmark": "sample", "network": what, "resolution": args.resolution, "count": args.count,
               "threads": args.threads,
               "seconds_per_avatar_float32": round(float(np.mean(rows["float32"]["seconds"])), 3),
               "seconds_per_avatar_bf16": round(float(np.mean(rows["bf16"]["seconds"])), 3) if "bf16" in rows else None,
               "peak_rss_gb_float32": round(rows["float32"]["peak_rss_gb"], 3),
               "peak_rss_gb_bf16": round(rows["bf16"]["peak_rss_gb"], 3) if "bf16" in rows else None,
               "bf16_speedup": round(float(speedup), 3) if "bf16" in rows else None,
               "bf16_chamfer_mm": round(bf16_chamfer * 1e3, 5) if "bf16" in rows else None,
               "bf16_max_vertex_distance_mm": round(bf16_max * 1e3, 4) if "bf16" in rows else None,
               "recommended": best, "meets_targets": bool(sec_best <= TARGET_SECONDS and
                                                          rows[best]["peak_rss_gb"] <= TARGET_RSS_GB),
               "cpu_seconds_per_avatar_float32": round(float(np.mean(rows["float32"]["cpu_seconds"])), 3),
               "stages_float32": {k: [round(w, 3), round(c, 3)] for k, (w, c) in rows["float32"]["stages"].items()},
               "load_average": [load_before, load_after]}
    if before is not None:
        figures.update({"seconds_per_avatar_before": round(base, 3),
                        "cpu_seconds_per_avatar_before": round(float(np.mean(rows["before"]["cpu_seconds"])), 3),
                        "speedup_over_before": round(base / float(np.mean(rows["float32"]["seconds"])), 3),
                        "chamfer_vs_before_mm": round(before[0] * 1e3, 5),
                        "max_vertex_distance_vs_before_mm": round(before[1] * 1e3, 4)})
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

"""Benchmark body registration (`gdna fit --body-only`) on synthetic scans with GT bodies.

Usage: python benchmarks/register.py DATA [--count 20] [--seed 0] [--threads 1] [--library-starts N]
[--keep DIR] [--only ID ...]
DATA is a `gdna synth` folder (e.g. the benchmark set of docs/registration.md: `gdna synth
--subjects 10 --poses-per-subject 2 --seed 7 --out DATA`). Each scan gets a random rotation (one
of the 24 axis-aligned frames times a random turn about the body's up), a unit change (m, cm, mm
in turn) and 1% outliers (debris triangles of the mean face size scattered in the box grown by
20%, so ~1% of the surface samples).
Prints a table of per-scan results measured in this run, then one JSON line of the figures.
Targets (the body-registration issue): mean vertex-to-vertex error against the GT posed naked body
at most 25 mm; correct units and up axis on all scans; at most 30 s per scan on the 2-core machine.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TARGET_V2V_MM = 25.0
TARGET_SECONDS = 30.0
UNIT_CYCLE = (("m", 1.0), ("cm", 100.0), ("mm", 1000.0))
OUTLIER_FRACTION = 0.01
OUTLIER_BOX_GROWTH = 0.2


def axis_frames() -> list[np.ndarray]:
    """The 24 proper rotations that permute the coordinate axes with signs."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            m = np.zeros((3, 3))
            m[range(3), perm] = signs
            if np.linalg.det(m) > 0:
                out.append(m)
    return out


def perturb(vertices: np.ndarray, faces: np.ndarray, rng: np.random.Generator, index: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, str, str]:
    """The scan moved to a random frame and unit, with outlier debris.

    Returns vertices, faces, the rotation (3, 3) applied (x' = f R x), the factor f (units per
    metre), the unit name and the true up axis.
    """
    yaw = rng.uniform(0, 2 * np.pi)
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    frames = axis_frames()
    rot = frames[rng.integers(len(frames))] @ rz
    unit, factor = UNIT_CYCLE[index % len(UNIT_CYCLE)]
    v = factor * vertices @ rot.T
    tri = v[faces]
    mean_edge = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1).mean()
    n_out = int(OUTLIER_FRACTION * len(faces))
    lo, hi = v.min(0), v.max(0)
    pad = OUTLIER_BOX_GROWTH * (hi - lo)
    centres = rng.uniform(lo - pad, hi + pad, size=(n_out, 3))
    debris = centres[:, None] + rng.normal(scale=mean_edge, size=(n_out, 3, 3))
    v_all = np.concatenate([v, debris.reshape(-1, 3)])
    f_all = np.concatenate([faces, len(v) + np.arange(3 * n_out).reshape(-1, 3)])
    up = rot @ np.array([0.0, 0.0, 1.0])
    i = int(np.argmax(np.abs(up)))
    return v_all, f_all, rot, factor, unit, ("-" if up[i] < 0 else "") + "xyz"[i]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path)
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--library-starts", type=int, default=None,
                    help="start poses from the pose library (RegistrationConfig.library_starts; default: the config's)")
    ap.add_argument("--only", action="append", default=[], metavar="ID",
                    help="register only this scan of the first --count (repeatable); the others' frames are "
                    "still drawn, so it gets the frame, unit and debris of a full run")
    ap.add_argument("--keep", type=Path, default=None, help="write each scan's outputs (overlay.png, ...) to KEEP/<id>")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a number (or name) field of RegistrationConfig (--set weight_pose=0.001) or of one of its "
                    "stages (--set orient.weight_tips=1); repeatable")
    args = ap.parse_args()
    import dataclasses

    import torch
    import trimesh

    torch.set_num_threads(args.threads)
    from gdna_cli.fit.config import RegistrationConfig

    config = RegistrationConfig()
    if args.library_starts is not None:
        config = dataclasses.replace(config, library_starts=args.library_starts)
    for item in args.set:
        name, _, value = item.partition("=")
        stage_name, _, field = name.rpartition(".")
        stages = {s.name: s for s in (*config.stages, config.limb_stage)}
        target = stages.get(stage_name) if stage_name else config
        if target is None or not isinstance(getattr(target, field, None), (int, float, str)):
            sys.exit(f"--set {item}: not a number or name field of RegistrationConfig or of a stage "
                     f"({', '.join(stages)})")
        current = getattr(target, field)
        parsed = value.lower() in ("1", "true", "yes") if isinstance(current, bool) else type(current)(value)
        changed = dataclasses.replace(target, **{field: parsed})
        if stage_name == config.limb_stage.name:
            config = dataclasses.replace(config, limb_stage=changed)
        elif stage_name:
            config = dataclasses.replace(config, stages=tuple(changed if s.name == stage_name else s for s in config.stages))
        else:
            config = changed
        print(f"RegistrationConfig.{name} = {value}")
    from gdna_cli.body import load_body_model
    from gdna_cli.fit.command import register_scan, write_registration

    load_body_model()  # built once per process, not part of the per-scan time
    ids = sorted(p.stem for p in (args.data / "gt").glob("*.npz"))[: args.count]
    if len(ids) < args.count:
        sys.exit(f"{args.data}: only {len(ids)} scans with GT; make more with gdna synth")
    rng = np.random.default_rng(args.seed)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, sid in enumerate(ids):
            mesh = trimesh.load(args.data / "scans" / f"{sid}.ply", process=False)
            v, f, rot, factor, unit, up = perturb(np.asarray(mesh.vertices), np.asarray(mesh.faces), rng, k)
            if args.only and sid not in args.only:
                continue
            path = Path(tmp) / f"{sid}.ply"
            trimesh.Trimesh(v, f, process=False).export(path)
            start = time.perf_counter()
            reg = register_scan(path, config=config, log=lambda m: None)
            seconds = time.perf_counter() - start
            if args.keep is not None:
                write_registration(reg, args.keep / sid)
            body = (reg.body_scan.astype(np.float64) / factor) @ rot  # back to the GT frame, metres
            gt = np.load(args.data / "gt" / f"{sid}.npz")["posed_body_vertices"]
            v2v = float(np.linalg.norm(body - gt, axis=1).mean() * 1000)
            m = reg.metrics
            rows.append(dict(id=sid, unit=unit, unit_found=m["units"], up=up, up_found=m["up"], v2v_mm=v2v,
                             s2b_mm=m["scan_to_body_mean_m"] * 1000, b2s_mm=m["body_to_scan_mean_m"] * 1000,
                             seconds=seconds, start=m["start"]))
            r = rows[-1]
            print(f"{sid:>10} {unit:>4} {r['unit_found']:>5} {up:>3} {r['up_found']:>3} {v2v:>8.1f} "
                  f"{r['s2b_mm']:>7.1f} {r['b2s_mm']:>7.1f} {seconds:>6.1f}  {r['start']}", file=sys.stderr, flush=True)
    print(f"body registration, {len(rows)} synthetic scans of {args.data}, seed {args.seed} "
          f"(random axis frame + turn, m/cm/mm, {OUTLIER_FRACTION:.0%} outliers); {args.threads} thread(s), "
          f"{config.library_starts} library start poses")
    print(f"{'scan':>10} {'unit':>4} {'found':>5} {'up':>3} {'fnd':>3} {'v2v mm':>8} {'s2b mm':>7} {'b2s mm':>7} "
          f"{'s':>6}  best start")
    for r in rows:
        print(f"{r['id']:>10} {r['unit']:>4} {r['unit_found']:>5} {r['up']:>3} {r['up_found']:>3} {r['v2v_mm']:>8.1f} "
              f"{r['s2b_mm']:>7.1f} {r['b2s_mm']:>7.1f} {r['seconds']:>6.1f}  {r['start']}")
    v2v = np.array([r["v2v_mm"] for r in rows])
    secs = np.array([r["seconds"] for r in rows])
    units_ok = sum(r["unit"] == r["unit_found"] for r in rows)
    up_ok = sum(r["up"] == r["up_found"] for r in rows)
    print(f"mean v2v {v2v.mean():.1f} mm (median {np.median(v2v):.1f}, target <= {TARGET_V2V_MM:g}); units "
          f"{units_ok}/{len(rows)}, up {up_ok}/{len(rows)}; {secs.mean():.1f} s per scan (max {secs.max():.1f}, "
          f"target <= {TARGET_SECONDS:g})")
    print(json.dumps({"benchmark": "register", "scans": len(rows), "mean_v2v_mm": round(float(v2v.mean()), 2),
                      "median_v2v_mm": round(float(np.median(v2v)), 2), "units_correct": units_ok,
                      "up_correct": up_ok, "mean_seconds": round(float(secs.mean()), 2),
                      "max_seconds": round(float(secs.max()), 2), "target_v2v_mm": TARGET_V2V_MM,
                      "target_seconds": TARGET_SECONDS, "threads": args.threads,
                      "library_starts": config.library_starts,
                      "meets_target": bool(v2v.mean() <= TARGET_V2V_MM and units_ok == up_ok == len(rows)
                                           and secs.mean() <= TARGET_SECONDS)}))


if __name__ == "__main__":
    main()

"""Benchmark the correspondence search: ours (Fast-SNARF voxel grid) against a SNARF-style search.

Usage: python benchmarks/deformer.py [--model RUN/model.pt] [--points 100000] [--pose walk] [--threads 2]

Both searches start from the rigid inverses of the same init bones (the model's, 9 by
default) for the same posed points of the same model:
- (a) ours: the skinning MLP evaluated once on the voxel grid, blended transforms looked up
  trilinearly inside Broyden (the model's settings: Fast-SNARF's 10 iterations, tol 1e-4);
- (b) SNARF-style: the skinning MLP (and the size warp) evaluated inside every Broyden
  iteration, up to 50 iterations with SNARF's tol 1e-5.
Then (a)'s converged roots are refined by Broyden on the MLP itself, from the grid's roots and
final inverse Jacobians (distinct roots only; rows already within tol cost one evaluation), and
the roots of candidates converged in both are compared. Points are sampled near the body
surface posed by a library pose (1 cm noise).

Agreement, three ways: per candidate (the same init bone's roots within 1 mm, where both converged);
per root (each of (b)'s distinct roots has one of (a)'s within 1 mm); and per point, the root the
model uses: posed occupancy is the max over a point's valid roots (gDNA), so each point's winning
root (the occupancy network evaluated at every valid root of both searches, not timed) is compared,
with the occupancy's inside/outside sign. Several roots of a point are often far apart (a thigh
point's root on the other leg), and a root one search finds and the other misses seldom wins.
The grid's roots before refinement are scored the same way (not timed): they are what
``GDNAModel.posed_occupancy`` uses (training, as Fast-SNARF; the stage-one metrics), while the detail
stage's correspondences and this benchmark's (a) refine them.
Targets (issue 21): (a) at most 1.2 s for 100k points on 2 threads; at least 99.5 % of the points
(b) solves also solved by (a), and for at least 99.5 % of the points both solve the winning roots
within 1 mm; peak memory under 1 GB.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import tempfile
import time
from pathlib import Path

TARGET_SECONDS = 1.2
TARGET_SOLVED = 0.995
TARGET_AGREEMENT = 0.995
AGREEMENT_TOL = 1e-3  # m
TARGET_PEAK_GB = 1.0
OCCUPANCY_CHUNK = 8192  # points per occupancy call when scoring the roots
SNARF_ITERS, SNARF_TOL, SNARF_DIVERGE = 50, 1e-5, 1.0  # SNARF's public settings
NEAR_SIGMA = 0.01  # m, as the training samples


def peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def winning_roots(model, x, valid, betas, volume):
    """Each point's max-occupancy valid root and its logit: x (1, N, K, 3), valid (1, N, K) -> (1, N, 3), (1, N)
    (-inf and the first candidate where no root is valid)."""
    import torch

    logits = torch.full(valid.shape, -torch.inf)
    rows = valid.reshape(-1).nonzero(as_tuple=True)[0]
    pts = x.reshape(-1, 3)[rows]
    parts = [model.occupancy_logits(pts[None, i:i + OCCUPANCY_CHUNK], betas, volume)[0][0]
             for i in range(0, len(pts), OCCUPANCY_CHUNK)]
    logits.reshape(-1)[rows] = torch.cat(parts) if parts else logits.new_zeros(0)
    best, pick = logits.max(-1)
    return torch.gather(x, 2, pick[..., None, None].expand(-1, -1, 1, 3))[:, :, 0], best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", type=Path, help="a model file (default: a cpu-small network fitted to a body)")
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--pose", default="walk")
    ap.add_argument("--frame", type=int, default=8)
    ap.add_argument("--refine-iters", type=int, default=None,
                    help="Broyden iterations on the MLP after the grid search (default: the model's broyden_iters)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=1,
                    help="time each search this many times and keep the fastest (the machine's noise)")
    args = ap.parse_args()

    import torch
    from _models import ensure_model

    from gdna_cli.body import load_body_model
    from gdna_cli.formats.modelfile import load_model_file
    from gdna_cli.formats.poses import load_pose
    from gdna_cli.model import deformer

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    body = load_body_model()
    with tempfile.TemporaryDirectory() as tmp:
        path, description = ensure_model(args.model, Path(tmp))
        mf = load_model_file(path)
    model = mf.model
    betas = mf.train_betas[:1].float()
    z = mf.train_latents["z_shape"][:1].float()
    pose = load_pose(args.pose, rig=mf.rig)
    frame = min(args.frame, pose.rotvec.shape[0] - 1)
    rotvec = torch.from_numpy(pose.rotvec[frame : frame + 1]).float()
    with torch.no_grad():
        rest = body.rest(betas)
        posed_bones = body.bone_transforms(rest.joints, rotvec)
        transforms = posed_bones @ torch.linalg.inv(body.canonical_transforms(rest.joints))  # canonical -> posed
        verts = body.posed_vertices(betas, rotvec)[0]
    gen = torch.Generator().manual_seed(args.seed)
    pick = torch.randint(len(verts), (args.points,), generator=gen)
    x_posed = (verts[pick] + NEAR_SIGMA * torch.randn(args.points, 3, generator=gen))[None]
    weights_fn = model.weights_fn(betas, z)
    bones = model.init_bones

    def ours():
        grid = deformer.build_skinning_grid(weights_fn, transforms, model.box_min, model.box_max, model.config.skinning_grid)
        return deformer.search_roots(x_posed, transforms, bones, deformer.grid_blended_fn(grid), model.broyden)

    snarf_cfg = deformer.BroydenConfig(max_iter=SNARF_ITERS, tol=SNARF_TOL, diverge=SNARF_DIVERGE)

    def snarf():
        return deformer.search_roots(x_posed, transforms, bones, deformer.field_blended_fn(weights_fn, transforms), snarf_cfg)

    with torch.no_grad():
        ours()  # warm-up (allocator, MKL)
        refine_cfg = dataclasses.replace(model.broyden, max_iter=args.refine_iters or model.broyden.max_iter)
        t_ours = t_snarf = float("inf")
        for _ in range(max(1, args.repeats)):
            start = time.perf_counter()
            fast = ours()
            refined = deformer.refine_roots(fast, x_posed, weights_fn, transforms, refine_cfg,
                                            model.config.duplicate_root_tol)
            t_ours = min(t_ours, time.perf_counter() - start)
        mem_ours = peak_rss_gb()
        for _ in range(max(1, args.repeats)):
            start = time.perf_counter()
            slow = snarf()
            t_snarf = min(t_snarf, time.perf_counter() - start)
    both = refined.valid & slow.valid
    gap = (refined.x - slow.x).norm(dim=-1)[both]
    agree = float((gap < AGREEMENT_TOL).float().mean()) if both.any() else 0.0
    gap_raw = (fast.x - slow.x).norm(dim=-1)[fast.valid & slow.valid]
    k = bones.numel()
    # Points with a valid SNARF-style root that ours also solves (a valid root for at least one candidate),
    # and the SNARF-style roots that ours also finds (a valid root of ours within 1 mm, any candidate).
    snarf_solved = slow.valid.any(-1)
    solved_by_ours = float(refined.valid.any(-1)[snarf_solved].float().mean()) if snarf_solved.any() else 0.0
    nearest = torch.where(refined.valid[:, :, None, :], torch.cdist(slow.x[0], refined.x[0])[None], torch.inf).min(-1).values
    roots_found = float((nearest[slow.valid] < AGREEMENT_TOL).float().mean()) if slow.valid.any() else 0.0
    print(f"correspondence search, {args.points} posed points x {k} init bones, pose {args.pose}[{frame}], "
          f"{args.threads} threads, best of {max(1, args.repeats)}; model: {description}")
    print(f"{'search':>34} {'seconds':>8} {'points/s':>10} {'speed-up':>9} {'converged':>10}")
    rows = [("(a) ours: grid, then MLP refinement", t_ours, refined), ("(b) SNARF-style: MLP every iteration", t_snarf, slow)]
    for name, sec, roots in rows:
        print(f"{name:>34} {sec:>8.2f} {args.points / sec:>10.0f} {t_snarf / sec:>9.2f} "
              f"{float(roots.valid.float().mean()):>10.3f}")
    print(f"roots converged in both: {int(both.sum())}; within 1 mm after refinement: {agree:.4f} "
          f"(grid roots before refinement: {float((gap_raw < AGREEMENT_TOL).float().mean()):.4f}); "
          f"median gap {float(gap.median()):.2e} m")
    print(f"points solved by (b) also solved by (a): {solved_by_ours:.5f}; "
          f"(b)'s roots with a root of (a) within 1 mm: {roots_found:.4f}")
    mem_snarf = peak_rss_gb()
    with torch.inference_mode():
        volume = model.features(z)
        win_ours, logit_ours = winning_roots(model, refined.x, refined.valid, betas, volume)
        win_snarf, logit_snarf = winning_roots(model, slow.x, slow.valid, betas, volume)
        win_grid, logit_grid = winning_roots(model, fast.x, fast.valid, betas, volume)
    both_solved = snarf_solved & refined.valid.any(-1)
    winner_agree = float(((win_ours - win_snarf).norm(dim=-1)[both_solved] < AGREEMENT_TOL).float().mean())
    sign_agree = float(((logit_ours > 0) == (logit_snarf > 0))[both_solved].float().mean())
    print(f"per point, the winning (max-occupancy) roots within 1 mm: {winner_agree:.4f}; occupancy sign agrees: "
          f"{sign_agree:.4f} (of the {int(both_solved.sum())} points both solve)")
    grid_solved = snarf_solved & fast.valid.any(-1)
    grid_agree = float(((win_grid - win_snarf).norm(dim=-1)[grid_solved] < AGREEMENT_TOL).float().mean())
    grid_sign = float(((logit_grid > 0) == (logit_snarf > 0))[grid_solved].float().mean())
    print(f"the grid's roots before refinement (the posed occupancy of training and the stage-one metrics): winning roots "
          f"within 1 mm {grid_agree:.4f}, occupancy sign {grid_sign:.4f}")
    print(f"peak RSS after (a): {mem_ours:.2f} GB; after (b): {mem_snarf:.2f} GB")
    figures = {"benchmark": "deformer", "points": args.points, "init_bones": k, "threads": args.threads,
               "repeats": max(1, args.repeats),
               "seconds_ours": round(t_ours, 3), "seconds_snarf": round(t_snarf, 3), "speedup": round(t_snarf / t_ours, 2),
               "points_per_second_ours": round(args.points / t_ours), "points_per_second_snarf": round(args.points / t_snarf),
               "roots_within_1mm": round(agree, 4),
               "snarf_solved_by_ours": round(solved_by_ours, 5), "snarf_roots_found_by_ours": round(roots_found, 4),
               "winning_roots_within_1mm": round(winner_agree, 5), "occupancy_sign_agreement": round(sign_agree, 5),
               "grid_winning_roots_within_1mm": round(grid_agree, 5), "grid_occupancy_sign_agreement": round(grid_sign, 5),
               "peak_rss_gb_ours": round(mem_ours, 3),
               "meets_targets": bool(t_ours <= TARGET_SECONDS and solved_by_ours >= TARGET_SOLVED
                                     and winner_agree >= TARGET_AGREEMENT and mem_ours < TARGET_PEAK_GB)}
    print(json.dumps(figures))


if __name__ == "__main__":
    main()

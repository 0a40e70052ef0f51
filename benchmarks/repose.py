"""Benchmark `gdna repose`: frames per second of LBS reposing (vertices and normals) for a 100k-vertex avatar.

Usage: python benchmarks/repose.py [--vertices 100000] [--frames 256] [--threads N] [--repeats 3]
The avatar is the Anny body subdivided twice (weights interpolated), cut to --vertices vertices, 31 bones.
The kernel uses every bone's weight (a dense GEMM), so its speed does not depend on how sparse the weights are.

Measured side by side in this run (best of --repeats, interleaved, wall clock, no disk writes):
- ours: gdna_cli.formats.avatar.iter_reposed(reuse=True), the path `gdna repose` takes, and
  gdna_cli.formats.avatar.repose (all frames into one array), the path `api.repose` takes
  (gdna_cli.skinning: vertex tiles x 32-frame chunks, one GEMM and one batched matmul per tile, Python threads);
- before: the chunked all-vertex GEMM this replaced (4 frames per chunk, torch's own threads);
- per-frame: a loop of gdna_cli.body.linear_blend_skinning (positions, then normals re-normalised).

The memory-bandwidth bound: a plain copy of a 256 MB float32 array, measured in the same run, moves B bytes/s
(bytes read + bytes written). Reposing must at least write every frame's positions and normals
(V x 6 float32) and read the mesh and weights once per chunk (V x (J + 6) float32 / frames per chunk), so
    bound frames/s = B / (24 V + 4 V (J + 6) / chunk).
Target (issue 21): at least 300 frames/s, or within 1.5x of that bound, whichever is lower.
Prints a table, then one JSON line of the figures. The load average is printed beside the figures: on the
shared 2-core machine, timings vary with what else runs.
"""

from __future__ import annotations

import argparse
import json
import os
import time

TARGET_FPS = 300.0
BOUND_FACTOR = 1.5  # the issue: within 1.5x of the bandwidth bound
COPY_FLOATS = 1 << 26  # 256 MB: far beyond the caches
PREVIOUS_CHUNK_FLOATS = 1 << 22  # the replaced path's chunk budget: 4 frames of 100k vertices


def big_avatar(vertices: int):
    import numpy as np

    from gdna_cli.body import load_body_model
    from gdna_cli.formats.avatar import body_avatar, make_avatar
    from gdna_cli.geometry import vertex_normals

    body = load_body_model()
    base = body_avatar(body)
    v, f = base.vertices.astype(np.float64), base.faces
    attrs = base.weights.astype(np.float64)
    while len(v) < vertices:
        v, f, attrs = _subdivide(v, f, attrs)
    keep = np.arange(vertices)
    faces = f[(f < vertices).all(1)]
    w = attrs[keep] / attrs[keep].sum(1, keepdims=True)
    n = vertex_normals(v, f)[keep]
    return make_avatar(v[keep], faces, n, w, bone_names=base.bone_names, parents=base.parents,
                       rest_joints=base.rest_joints, canonical_transforms=base.canonical_transforms, betas=base.betas,
                       model_id="benchmark")


def _subdivide(v, f, attrs):
    import trimesh

    v2, f2, extra = trimesh.remesh.subdivide(v, f, vertex_attributes={"w": attrs})
    return v2, f2, extra["w"]


def previous_skin(vertices, normals, weights, transforms):
    """The replaced kernel (for the side-by-side figure): one GEMM over all vertices per chunk of frames."""
    t, j = transforms.shape[:2]
    rows = transforms[:, :, :3, :].permute(0, 2, 3, 1).reshape(t * 12, j).to(weights.dtype)
    blended = (rows @ weights.T).view(t, 3, 4, -1)
    x, n = vertices.T, normals.T
    pos = blended[:, :, 0] * x[0] + blended[:, :, 1] * x[1] + blended[:, :, 2] * x[2] + blended[:, :, 3]
    nrm = blended[:, :, 0] * n[0] + blended[:, :, 1] * n[1] + blended[:, :, 2] * n[2]
    length = (nrm[:, 0] * nrm[:, 0] + nrm[:, 1] * nrm[:, 1] + nrm[:, 2] * nrm[:, 2]).sqrt_().clamp_min_(1e-12)
    nrm = nrm / length[:, None]
    return pos.transpose(1, 2), nrm.transpose(1, 2)


def copy_bandwidth(repeats: int) -> float:
    """Bytes per second (read + written) of numpy copying a COPY_FLOATS float32 array, best of repeats."""
    import numpy as np

    src = np.ones(COPY_FLOATS, np.float32)
    dst = np.empty_like(src)
    best = float("inf")
    for _ in range(max(repeats, 2)):
        start = time.perf_counter()
        np.copyto(dst, src)
        best = min(best, time.perf_counter() - start)
    return 2 * src.nbytes / best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vertices", type=int, default=100_000)
    ap.add_argument("--frames", type=int, default=256)
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import numpy as np
    import torch

    from gdna_cli.body import linear_blend_skinning
    from gdna_cli.formats.avatar import iter_reposed, pose_transforms, repose
    from gdna_cli.formats.poses import load_pose
    from gdna_cli.skinning import frames_per_chunk

    torch.set_num_threads(args.threads)
    avatar = big_avatar(args.vertices)
    seq = load_pose("walk")
    idx = np.arange(args.frames) % seq.num_frames
    rotvec, transl = seq.rotvec[idx], seq.transl[idx]
    nv, nj = avatar.weights.shape
    transforms = torch.from_numpy(pose_transforms(avatar, rotvec, transl)).float()
    pts, w = torch.from_numpy(avatar.vertices), torch.from_numpy(avatar.weights)
    nrm = torch.from_numpy(avatar.normals)
    rotations = transforms.clone()
    rotations[..., :3, 3] = 0.0

    def ours() -> None:
        for v, _n in iter_reposed(avatar, rotvec, transl, reuse=True):
            v[0, 0]

    def all_frames() -> None:
        repose(avatar, rotvec, transl)

    def before() -> None:
        step = max(1, PREVIOUS_CHUNK_FLOATS // (12 * nv))
        for s in range(0, args.frames, step):
            pos, n = previous_skin(pts, nrm, w, transforms[s:s + step])
            for i in range(len(pos)):
                pos[i].contiguous().numpy(), n[i].contiguous().numpy()

    loop_frames = min(args.frames, 32)  # the slow loop on fewer frames

    def per_frame() -> None:
        for t in range(loop_frames):
            linear_blend_skinning(pts[None], w, transforms[t:t + 1])
            torch.nn.functional.normalize(linear_blend_skinning(nrm[None], w, rotations[t:t + 1]), dim=-1)

    # Correctness beside speed: ours against a float64 evaluation of the same formula, on 8 frames.
    got = [p for p, _ in iter_reposed(avatar, rotvec[:8], transl[:8])]
    ref = linear_blend_skinning(pts[None].double(), w.double(), transforms[:8].double()).numpy()
    max_err = float(max(np.abs(g - r).max() for g, r in zip(got, ref)))

    load_before = os.getloadavg()[0]
    runs = {"ours": (ours, args.frames), "api": (all_frames, args.frames), "before": (before, args.frames),
            "per_frame": (per_frame, loop_frames)}
    best = {k: float("inf") for k in runs}
    cpu = {k: float("inf") for k in runs}
    for _ in range(args.repeats):
        for name, (fn, _frames) in runs.items():
            start, start_cpu = time.perf_counter(), time.process_time()
            fn()
            best[name] = min(best[name], time.perf_counter() - start)
            cpu[name] = min(cpu[name], time.process_time() - start_cpu)
    fps = {name: frames / best[name] for name, (_fn, frames) in runs.items()}
    per_cpu = {name: frames / cpu[name] for name, (_fn, frames) in runs.items()}
    bandwidth = copy_bandwidth(args.repeats)
    load_after = os.getloadavg()[0]
    chunk = frames_per_chunk(nv)
    bytes_per_frame = 24 * nv + 4 * nv * (nj + 6) / chunk
    bound = bandwidth / bytes_per_frame
    target = min(TARGET_FPS, bound / BOUND_FACTOR)

    print(f"LBS reposing, {nv}-vertex avatar, {nj} bones, {args.frames} frames of walk, {args.threads} thread(s), "
          f"no disk writes, best of {args.repeats}; load average {load_before:.1f} before, {load_after:.1f} after")
    print(f"copy bandwidth {bandwidth / 1e9:.2f} GB/s (read + write) -> bound {bound:.0f} frames/s "
          f"= B / (24 V + 4 V (J + 6) / {chunk}), {bytes_per_frame / 1e6:.2f} MB per frame")
    print(f"{'method':>44} {'frames/s':>9} {'x before':>9} {'of bound':>9} {'frames/cpu-s':>13}")
    labels = {"ours": "ours: iter_reposed (gdna repose)", "api": "ours: avatar.repose (api.repose)",
              "before": "before: all-vertex GEMM, 4-frame chunks", "per_frame": "per-frame linear_blend_skinning"}
    for name, label in labels.items():
        print(f"{label:>44} {fps[name]:>9.1f} {fps[name] / fps['before']:>9.2f} {fps[name] / bound:>9.3f} "
              f"{per_cpu[name]:>13.1f}")
    print("frames/cpu-s: frames per second of CPU time used by this process (all its threads); under load it is "
          "the steadier figure, and threads x it is the rate on idle cores if the threads scale")
    print(f"target {target:.0f} frames/s (min of {TARGET_FPS:.0f} and bound / {BOUND_FACTOR}); ours max |error| "
          f"{max_err * 1e3:.5f} mm against float64")
    print(json.dumps({"benchmark": "repose", "vertices": nv, "bones": nj, "frames": args.frames, "threads": args.threads,
                      "frames_per_second": round(fps["ours"], 1), "baseline_frames_per_second": round(fps["per_frame"], 1),
                      "before_frames_per_second": round(fps["before"], 1),
                      "api_frames_per_second": round(fps["api"], 1),
                      "frames_per_cpu_second": round(per_cpu["ours"], 1),
                      "before_frames_per_cpu_second": round(per_cpu["before"], 1),
                      "speedup": round(fps["ours"] / fps["per_frame"], 2),
                      "speedup_over_before": round(fps["ours"] / fps["before"], 2),
                      "copy_bandwidth_gb_per_s": round(bandwidth / 1e9, 2),
                      "bandwidth_bound_frames_per_second": round(bound, 1),
                      "target_frames_per_second": round(target, 1), "meets_target": fps["ours"] >= target,
                      "max_error_mm": round(max_err * 1e3, 6), "load_average": [load_before, load_after]}))


if __name__ == "__main__":
    main()

"""Benchmark `gdna repose`: frames per second of LBS reposing (vertices and normals) for a 100k-vertex avatar.

Usage: python benchmarks/repose.py [--vertices 100000] [--frames 128]
The avatar is the Anny body subdivided twice (weights interpolated), cut to --vertices vertices.
Measured side by side in this run: the chunked all-frames GEMM path of gdna_cli.formats.avatar against a
per-frame loop of gdna_cli.body.linear_blend_skinning (positions, then normals re-normalised). Disk writes excluded.
Prints a table, then one JSON line of the figures. Target (the inference issue): at least 100 frames/s.
"""

from __future__ import annotations

import argparse
import json
import time

TARGET_FPS = 100.0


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--vertices", type=int, default=100_000)
    ap.add_argument("--frames", type=int, default=128)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import numpy as np
    import torch

    from gdna_cli.body import linear_blend_skinning
    from gdna_cli.formats.avatar import iter_reposed, pose_transforms
    from gdna_cli.formats.poses import load_pose

    torch.set_num_threads(args.threads)
    avatar = big_avatar(args.vertices)
    seq = load_pose("walk")
    idx = np.arange(args.frames) % seq.num_frames
    rotvec, transl = seq.rotvec[idx], seq.transl[idx]
    for _ in iter_reposed(avatar, rotvec[:4], transl[:4]):  # warm-up
        pass
    start = time.perf_counter()
    checksum = 0.0
    for v, _n in iter_reposed(avatar, rotvec, transl):
        checksum += float(v[0, 0])
    ours = args.frames / (time.perf_counter() - start)
    start = time.perf_counter()
    transforms = torch.from_numpy(pose_transforms(avatar, rotvec, transl)).float()
    pts, w = torch.from_numpy(avatar.vertices)[None], torch.from_numpy(avatar.weights)
    nrm = torch.from_numpy(avatar.normals)[None]
    rotations = transforms.clone()
    rotations[..., :3, 3] = 0.0
    for t in range(args.frames):  # the straightforward way: per frame, positions then normals
        linear_blend_skinning(pts, w, transforms[t:t + 1])
        torch.nn.functional.normalize(linear_blend_skinning(nrm, w, rotations[t:t + 1]), dim=-1)
    loop = args.frames / (time.perf_counter() - start)
    print(f"LBS reposing, {len(avatar.vertices)}-vertex avatar, {args.frames} frames of walk, {args.threads} thread(s), "
          f"no disk writes")
    print(f"{'method':>36} {'frames/s':>9} {'ratio':>6} {'target/actual':>14}")
    print(f"{'avatar.iter_reposed (pos+normals)':>36} {ours:>9.1f} {ours / loop:>6.2f} {TARGET_FPS / ours:>14.2f}")
    print(f"{'per-frame linear_blend (pos+normals)':>36} {loop:>9.1f} {1.0:>6.2f} {TARGET_FPS / loop:>14.2f}")
    print(json.dumps({"benchmark": "repose", "vertices": len(avatar.vertices), "frames": args.frames,
                      "frames_per_second": round(ours, 1), "baseline_frames_per_second": round(loop, 1),
                      "speedup": round(ours / loop, 2), "target_frames_per_second": TARGET_FPS,
                      "meets_target": ours >= TARGET_FPS}))


if __name__ == "__main__":
    main()

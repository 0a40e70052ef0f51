# ruff: noqa  (a one-off measurement script, kept as it was run)
"""How far a solid skirt's shell edges stretch in the walk (tests/test_outfits.py cases). Run from the repo root:
python docs/runs/solid-skirts/cap_stretch.py  (2026-12-25: tank+skirt up to 5.9x on 25-69 of 42982 edges near the midline)."""

import sys, numpy as np, trimesh, dataclasses

sys.path.insert(0, "tests")
import test_outfits as T
from gdna_cli.body import load_body_model
from gdna_cli.formats.poses import load_pose
from gdna_cli.data.shells import Tube
from gdna_cli.data.synth import pose_subject

body = load_body_model()
for case in ("tank+skirt", "dress+ponytail+cap"):
    subj = T.build(body, case)
    tube = next(v for v in subj.outfit.volumes if isinstance(v, Tube))
    shell = (subj.labels == T.LABEL[tube.label]) & (subj.vertices[:, 2] < tube.blend.full_z)
    mesh = trimesh.Trimesh(subj.vertices, subj.faces, process=False)
    edges = mesh.edges_unique[shell[mesh.edges_unique].all(1)]
    walk = load_pose("walk", bone_names=body.bone_names)
    worst = None
    for t in range(0, walk.num_frames, max(walk.num_frames // 6, 1)):
        posed, _, _ = pose_subject(subj, body, walk.rotvec[t].astype(np.float32), np.zeros(3, np.float32))
        a = np.linalg.norm(subj.vertices[edges[:, 0]] - subj.vertices[edges[:, 1]], axis=1)
        b = np.linalg.norm(posed[edges[:, 0]] - posed[edges[:, 1]], axis=1)
        r = b / np.maximum(a, T.FAST_VOXEL)
        bad = edges[r > 3.0]
        if len(bad):
            mid = subj.vertices[bad].mean(1)
            print(
                case,
                t,
                len(bad),
                "of",
                len(edges),
                "max",
                r.max().round(2),
                "canonical z of bad edges",
                mid[:, 2].min().round(3),
                mid[:, 2].max().round(3),
                "|x|",
                np.abs(mid[:, 0]).max().round(3),
                "hem_z",
                round(float(tube.hem_z), 3),
            )

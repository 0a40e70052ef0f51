"""Same-shape disentanglement figure for a `gdna sample --same-shape` folder.

Usage: python same_shape_angle.py OUT
Prints whether the avatars' geometry is identical and the mean pairwise angle (degrees) between their
normal renders (over the pixels both cover) and between their vertex normals.
"""

import itertools
import json
import sys
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from gdna_cli.evaluate.detail import as_maps
from gdna_cli.formats.avatar import read_avatar


def pairwise_angles(a: np.ndarray) -> list[float]:
    """Mean angle (degrees) between the unit rows of every pair of (N, 3) arrays."""
    return [float(np.degrees(np.arccos(np.clip((a[i] * a[j]).sum(-1), -1, 1))).mean())
            for i, j in itertools.combinations(range(len(a)), 2)]


def main() -> None:
    out = Path(sys.argv[1])
    meshes = [read_avatar(p) for p in sorted(out.glob("avatar_*.ply"))]
    first = meshes[0]
    same = all(np.array_equal(m.vertices, first.vertices) and np.array_equal(m.faces, first.faces) for m in meshes)
    images = np.stack([np.asarray(Image.open(p).convert("RGB")) for p in sorted(out.glob("avatar_*.png"))])
    maps, masks = as_maps(images)
    map_pairs = []
    for i, j in itertools.combinations(range(len(images)), 2):
        both = masks[i] & masks[j]
        cos = (maps[i] * maps[j]).sum(0)[both].clamp(-1, 1)
        map_pairs.append(float(torch.rad2deg(torch.acos(cos)).mean()))
    vertex_pairs = pairwise_angles(np.stack([m.normals for m in meshes]))
    print(json.dumps({"avatars": len(meshes), "identical_geometry": same,
                      "mean_pairwise_map_angle_deg": round(float(np.mean(map_pairs)), 3),
                      "map_pairs": [round(p, 3) for p in map_pairs],
                      "mean_pairwise_vertex_normal_angle_deg": round(float(np.mean(vertex_pairs)), 3)}))


if __name__ == "__main__":
    main()

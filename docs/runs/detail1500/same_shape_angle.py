"""Same-shape disentanglement figure: identical geometry? mean pairwise angle between the avatars' normal renders."""
import sys, json, itertools
from pathlib import Path
import numpy as np, torch
from PIL import Image
from gdna_cli.evaluate.detail import as_maps
from gdna_cli.formats.avatar import read_avatar
out = Path(sys.argv[1])
avatars = sorted(out.glob("avatar_*.ply"))
meshes = [read_avatar(p) for p in avatars]
v0 = np.asarray(meshes[0].vertices)
same = all(np.array_equal(np.asarray(m.vertices), v0) and np.array_equal(np.asarray(m.faces), np.asarray(meshes[0].faces)) for m in meshes)
pngs = sorted(p for p in out.glob("avatar_*.png"))
maps, masks = as_maps(np.stack([np.asarray(Image.open(p).convert("RGB")) for p in pngs]))
pair = []
for i, j in itertools.combinations(range(len(pngs)), 2):
    m = masks[i] & masks[j]
    cos = (maps[i] * maps[j]).sum(0)[m].clamp(-1, 1)
    pair.append(float(torch.rad2deg(torch.acos(cos)).mean()))
vn = [np.asarray(m.vertex_normals if hasattr(m, "vertex_normals") else m.normals) for m in meshes]
vpair = [float(np.degrees(np.arccos(np.clip((vn[i] * vn[j]).sum(1), -1, 1))).mean()) for i, j in itertools.combinations(range(len(vn)), 2)]
print(json.dumps({"avatars": len(avatars), "identical_geometry": same, "mean_pairwise_map_angle_deg": round(float(np.mean(pair)), 3),
                  "map_pairs": [round(p, 3) for p in pair], "mean_pairwise_vertex_normal_angle_deg": round(float(np.mean(vpair)), 3)}))

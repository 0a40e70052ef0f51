# ruff: noqa  (a one-off measurement script, kept as it was run: 32 samples of the default model, seed 0, meshed at 128 without and with top_padding)
import numpy as np, torch, trimesh, dataclasses
from gdna_cli.api import load_model
from gdna_cli.inference import InferenceConfig, extract_canonical_mesh, mise_steps, draw_latents
torch.set_num_threads(1)
m = load_model(None, "cpu")
cfg = InferenceConfig(resolution=128); mise_steps(cfg)
def open_edges(v, f): return len(trimesh.grouping.group_rows(trimesh.Trimesh(v, f, process=False).edges_sorted, require_count=1))
import sys; cut = 0
for i in range(32):
    lat = draw_latents(m.modelfile, 0, i, i)
    betas = torch.as_tensor(lat.betas, dtype=torch.float32)[None]; z = torch.as_tensor(lat.z_shape, dtype=torch.float32)[None]
    out = []
    for c in (dataclasses.replace(cfg, top_padding=0.0), cfg):
        v, fa, st = extract_canonical_mesh(m.modelfile.model, betas, z, c)
        out.append((round(float(v[:, 2].max()), 3), open_edges(v, fa), len(v), int(st.queries)))
    cut += out[0][1] > 0
    print(i, out, flush=True)
print('open before', cut)

# ruff: noqa  (a one-off measurement script, kept as it was run: the fitted avatars of a gdna eval fit folder re-meshed without and with top_padding)
import numpy as np, torch, trimesh, sys, glob, dataclasses
from gdna_cli.api import load_model
from gdna_cli.formats.avatar import read_avatar
from gdna_cli.inference import InferenceConfig, extract_canonical_mesh, mise_steps
torch.set_num_threads(1)
m = load_model(None, "cpu")
cfg = InferenceConfig(resolution=128); mise_steps(cfg)
def open_edges(v, f): return len(trimesh.grouping.group_rows(trimesh.Trimesh(v, f, process=False).edges_sorted, require_count=1))
rows = []
for f in sorted(glob.glob(sys.argv[1] + '/*/avatar.ply')):
    a = read_avatar(f)
    betas = torch.as_tensor(a.betas, dtype=torch.float32)[None]; z = torch.as_tensor(a.z_shape, dtype=torch.float32)[None]
    out = []
    for c in (dataclasses.replace(cfg, top_padding=0.0), cfg):
        v, fa, st = extract_canonical_mesh(m.modelfile.model, betas, z, c)
        out.append((round(float(v[:, 2].max()), 3), open_edges(v, fa), len(v), int(st.queries)))
    print(f.split('/')[-2], out, flush=True)

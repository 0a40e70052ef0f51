# ruff: noqa  (a one-off measurement script, kept as it was run)
import sys, numpy as np, torch
from gdna_cli.api import load_model
from gdna_cli.body import load_body_model
from gdna_cli.data.dataset import ScanDataset
from gdna_cli.model.targets import body_targets
from gdna_cli.model.deformer import skin_points
from gdna_cli.train.pullback import SurfaceVote, surfaces_of
from gdna_cli.config import CanonicalSampling
from gdna_cli.data.scans import load_scan_mesh
from gdna_cli.geometry import inside

model = load_model(sys.argv[1], device="cpu")
mf = model.modelfile
net = mf.model
cfg = mf.config
body = load_body_model()
ds = ScanDataset(sys.argv[2], split="train", config=cfg.sampling, seed=0, body=body, prepare=False, progress=False)
targets = body_targets(body, ds.betas, cfg.train.bone_samples_per_bone, cfg.train.skinning_prior, 0)
vote = SurfaceVote(surfaces_of(ds), CanonicalSampling())
for j in range(3):
    idx = torch.tensor([mf.train_ids.index(ds.entries[j].id)])
    x = targets.bone_points[[j]]
    transforms = ds.bone_transforms[[j]] @ torch.linalg.inv(targets.canonical[[j]])
    with torch.no_grad():
        posed = skin_points(x, net.skinning_weights(x, ds.betas[[j]], net.z_shape(idx)), transforms)
    v = vote.inside([j], posed.numpy())[0]
    verts, faces = load_scan_mesh(ds.entries[j].mesh_path)
    ex = inside(verts, faces, posed[0].numpy().astype(np.float64))
    top = x[0, :, 2] > 0.45
    print(
        ds.entries[j].id,
        "bone points inside: vote",
        v.mean(),
        "exact",
        ex.mean(),
        "| head-high: vote",
        v[top.numpy()].mean(),
        "exact",
        ex[top.numpy()].mean(),
        "z range",
        float(x[0, :, 2].min()),
        float(x[0, :, 2].max()),
    )
print("--- with the body's weights at the nearest canonical body vertex")
from scipy.spatial import cKDTree

for j in range(3):
    x = targets.bone_points[[j]]
    bv = targets.body_vertices[j].numpy()
    _, nn = cKDTree(bv).query(x[0].numpy())
    w = targets.body_weights[nn][None]
    transforms = ds.bone_transforms[[j]] @ torch.linalg.inv(targets.canonical[[j]])
    posed = skin_points(x, w.float(), transforms)
    verts, faces = load_scan_mesh(ds.entries[j].mesh_path)
    ex = inside(verts, faces, posed[0].numpy().astype(np.float64))
    top = (x[0, :, 2] > 0.45).numpy()
    body_posed = skin_points(targets.body_vertices[[j]], targets.body_weights[None].float(), transforms)[0].numpy()
    gtz = np.load(f"{sys.argv[2]}/gt/{ds.entries[j].id}.npz")["posed_body_vertices"]
    print(
        ds.entries[j].id,
        "exact",
        ex.mean(),
        "head-high",
        ex[top].mean(),
        "| posed body vs GT posed body: max",
        np.abs(body_posed - gtz).max(),
    )

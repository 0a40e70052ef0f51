# ruff: noqa  (a one-off measurement script, kept as it was run)
"""Where the posed training labels get no valid canonical root: inside points of skirt scans, split by body/garment."""

import sys, numpy as np, torch
from gdna_cli.api import load_model
from gdna_cli.body import load_body_model
from gdna_cli.data.dataset import ScanDataset
from gdna_cli.model.targets import body_targets
from gdna_cli.evaluate.stage_one import held_out_points
from gdna_cli.data.scans import load_scan_mesh
from gdna_cli.geometry import inside

torch.set_flush_denormal(True)
model = load_model(sys.argv[1], device="cpu")
mf = model.modelfile
net = mf.model
cfg = mf.config
body = load_body_model()
ds = ScanDataset(sys.argv[2], split="train", config=cfg.sampling, seed=0, body=body, prepare=False, progress=False)
t = cfg.train
targets = body_targets(body, ds.betas, t.bone_samples_per_bone, t.skinning_prior, t.seed)
for i, e in enumerate(ds.entries[: int(sys.argv[3]) if len(sys.argv) > 3 else 4]):
    verts, faces = load_scan_mesh(e.mesh_path)
    pts, gt = held_out_points(verts, faces, cfg, np.random.default_rng([5, i]))
    gtz = np.load(f"{sys.argv[2]}/gt/{e.id}.npz")
    inbody = inside(gtz["posed_body_vertices"].astype(np.float64), gtz["body_faces"], pts)
    idx = torch.tensor([mf.train_ids.index(e.id)])
    j = i
    transforms = ds.bone_transforms[[j]] @ torch.linalg.inv(targets.canonical[[j]])
    with torch.no_grad():
        z = net.z_shape(idx)
        vol = net.features(z)
        valid, pred = [], []
        for s in range(0, len(pts), 4096):
            x = torch.from_numpy(pts[s : s + 4096]).float()[None]
            q = net.posed_occupancy(x, transforms, ds.betas[[j]], z, vol, with_gradients=False)
            valid.append(q.roots.valid[0].any(-1))
            pred.append(q.logits[0] > 0)
    valid = torch.cat(valid).numpy()
    pred = torch.cat(pred).numpy()
    garment = gt & ~inbody

    def r(m):
        return f"n={m.sum():5d} rootless {1 - valid[m].mean():.3f} pred-in {pred[m].mean():.3f}"

    print(e.id, "| body-inside", r(gt & inbody), "| garment-inside", r(garment), "| outside", r(~gt))

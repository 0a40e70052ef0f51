# ruff: noqa  (a one-off measurement script, kept as it was run)
"""Transverse slices: the model's canonical occupancy, and the pullback label (scan at the forward image)."""

import sys, numpy as np, torch
from PIL import Image
from scipy.spatial import cKDTree
from gdna_cli.api import load_model
from gdna_cli.body import load_body_model
from gdna_cli.data.dataset import ScanDataset
from gdna_cli.data.cache import npz_views
from gdna_cli.model.targets import body_targets
from gdna_cli.model.deformer import skin_points
from gdna_cli.inference import feature_volume

torch.set_flush_denormal(True)
model = load_model(sys.argv[1], device="cpu")
mf = model.modelfile
net = mf.model
cfg = mf.config
body = load_body_model()
ds = ScanDataset(sys.argv[2], split="train", config=cfg.sampling, seed=0, body=body, prepare=False, progress=False)
targets = body_targets(body, ds.betas, cfg.train.bone_samples_per_bone, cfg.train.skinning_prior, 0)
heights = [0.1, 0.0, -0.1, -0.2, -0.3]
W, D = 190, 90
xs = torch.linspace(-0.95, 0.95, W)
ys = torch.linspace(-0.5, 0.4, D)
Y, X = torch.meshgrid(ys, xs, indexing="ij")
rows = []
for sid in sys.argv[4].split(","):
    j = [e.id for e in ds.entries].index(sid)
    idx = torch.tensor([mf.train_ids.index(sid)])
    c = npz_views(ds.cache_paths[sid])
    sp = np.asarray(c["surface_points"][:50000])
    sn = np.asarray(c["surface_normals"][:50000])
    tree = cKDTree(sp)
    transforms = ds.bone_transforms[[j]] @ torch.linalg.inv(targets.canonical[[j]])
    z = net.z_shape(idx)
    b = ds.betas[[j]]
    vol = feature_volume(net, z)
    top, bot = [], []
    for h in heights:
        pts = torch.stack([X, Y, torch.full_like(X, h)], -1).reshape(1, -1, 3)
        with torch.no_grad():
            w = net.skinning_weights(pts, b, z)
            posed = skin_points(pts, w, transforms)[0].numpy()
            occ = torch.sigmoid(net.occupancy_logits(pts, b, vol)[0][0]).numpy()
        _, k = tree.query(posed, 8)
        vote = (((posed[:, None] - sp[k]) * sn[k]).sum(-1) < 0).mean(1) > 0.5
        a = np.repeat((occ.reshape(D, W) > 0.5)[..., None] * 255, 3, -1).astype(np.uint8)
        a[:, -1] = 128
        l = np.repeat(vote.reshape(D, W)[..., None] * 255, 3, -1).astype(np.uint8)
        l[:, -1] = 128
        top.append(a)
        bot.append(l)
    rows += [np.concatenate(top, 1), np.concatenate(bot, 1), np.full((3, W * len(heights), 3), 90, np.uint8)]
Image.fromarray(np.concatenate(rows, 0)).resize((W * len(heights) * 2, sum(r.shape[0] for r in rows) * 2), 0).save(sys.argv[3])

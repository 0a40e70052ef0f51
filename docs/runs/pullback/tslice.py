# ruff: noqa  (a one-off measurement script, kept as it was run)
"""Transverse (horizontal) slices of canonical occupancy at several heights, per training code; and the grid parts."""

import sys, numpy as np, torch
from PIL import Image
from gdna_cli.api import load_model
from gdna_cli.inference import feature_volume

torch.set_flush_denormal(True)
model = load_model(sys.argv[1], device="cpu")
mf = model.modelfile
net = mf.model
ids = sys.argv[3].split(",")
heights = [0.1, 0.0, -0.1, -0.2, -0.3, -0.45]
W, D = 380, 180
xs = torch.linspace(-0.95, 0.95, W)
ys = torch.linspace(-0.5, 0.4, D)
Y, X = torch.meshgrid(ys, xs, indexing="ij")
rows = []
for sid in ids:
    i = mf.train_ids.index(sid)
    z = torch.as_tensor(np.asarray(mf.train_latents["z_shape"][i]))[None].float()
    b = mf.train_betas[i][None].float()
    vol = feature_volume(net, z)
    row = []
    for h in heights:
        pts = torch.stack([X, Y, torch.full_like(X, h)], -1).reshape(1, -1, 3)
        with torch.no_grad():
            lg = net.occupancy_logits(pts, b, vol)[0][0]
        occ = torch.sigmoid(lg).reshape(D, W).numpy()
        img = np.stack([occ * 255, (occ > 0.5) * 255, (np.abs(occ - 0.5) < 0.3) * 255], -1).astype(np.uint8)
        img[:, -2:] = 128
        row.append(img)
    rows.append(np.concatenate(row, 1))
    rows.append(np.full((4, rows[-1].shape[1], 3), 128, np.uint8))
Image.fromarray(np.concatenate(rows, 0)).save(sys.argv[2])

"""Discriminator-only probe: how fast does the discriminator tell the scans' real maps from the coarse ones?

Usage (from the repository root, after a detail run has cached RUN/correspondences):
  python docs/runs/detail1500/discriminator_probe.py DATA RUN '[{"gamma": 10, "ch": [8, 16, 32, 64, 128, 128]}]' 200
Trains each variant's discriminator alone (lazy R1 every 16 steps) on a fixed pool of batches of the training
scans (real maps against the untrained residual network's, i.e. the coarse normals), then prints its mean logit
gap and accuracy on the pool's last 8 batches, which it did not train on.
"""
import dataclasses
import json
import sys
import time
from pathlib import Path

import torch

from gdna_cli.body import RIG, load_body_model
from gdna_cli.config import load_config
from gdna_cli.fileio import file_sha256
from gdna_cli.formats.modelfile import load_model_file
from gdna_cli.model.nets.discriminator import NormalMapDiscriminator
from gdna_cli.train.adversarial import discriminator_loss, lazy_r1_weight, r1_penalty
from gdna_cli.train.ddp import setup_distributed
from gdna_cli.train.detail import DetailNetworks, batches, build_data, coarse_rows, step_outputs
from gdna_cli.train.loop import _training_scans

data_dir, run_dir = Path(sys.argv[1]), Path(sys.argv[2])
variants = json.loads(sys.argv[3])  # [{"gamma":10,"ch":[8,...],"lr":2e-3}, ...]
steps = int(sys.argv[4])
dev = torch.device("cpu")
config = load_config("cpu-small")
model_path = Path("src/gdna_cli/assets/models/default.pt")
mf = load_model_file(model_path, dev)
config = dataclasses.replace(config, model=mf.config.model)
core = mf.model.eval()
core.requires_grad_(False)
body = load_body_model()
dist = setup_distributed(dev)
ds = _training_scans(data_dir, config, body, RIG, dist, False)
rows = coarse_rows(mf.train_ids, ds.ids, model_path)
data = build_data(core, ds, rows, body, config, run_dir, file_sha256(model_path), dev, False, write=False)
torch.manual_seed(0)
nets = DetailNetworks(config, data.num_scans)
# fixed pool of batches (real, fake) from the coarse normals
pool = []
it = batches(data, 8, 0, 200, 0, 0)
with torch.no_grad():
    for _ in range(steps // 4 + 8):
        _, _, items = next(it)
        o = step_outputs(core, nets, data, items, True, dev)
        pool.append((o.real, o.fake))
print("pool", len(pool))
for v in variants:
    torch.manual_seed(1)
    disc = NormalMapDiscriminator(tuple(v["ch"]), 4, 1)
    opt = torch.optim.Adam(disc.parameters(), lr=v.get("lr", 2e-3), betas=(0.0, 0.99))
    t = time.time()
    gaps = []
    for s in range(steps):
        real, fake = pool[s % (len(pool) - 8)]
        if s % 16 == 0:
            r1, rl = r1_penalty(disc, real)
        else:
            r1, rl = None, disc(real)
        fl = disc(fake)
        loss = discriminator_loss(rl, fl) + (lazy_r1_weight(v["gamma"], 16) * r1 if r1 is not None else 0)
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        for real, fake in pool[-8:]:
            gaps.append(float(disc(real).mean() - disc(fake).mean()))
    acc = []
    with torch.no_grad():
        for real, fake in pool[-8:]:
            acc.append(float(((disc(real) > 0).float().mean() + (disc(fake) < 0).float().mean()) / 2))
    print(json.dumps({**v, "steps": steps, "heldout_gap": round(sum(gaps) / len(gaps), 3),
                      "heldout_acc": round(sum(acc) / len(acc), 3), "s": round(time.time() - t, 1)}), flush=True)

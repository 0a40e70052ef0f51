"""Share of the skinning grid's voxels that one training step's root search reads (trilinear corners)."""

import sys
from pathlib import Path

import torch

from gdna_cli.body import load_body_model
from gdna_cli.config import CPU_SMALL
from gdna_cli.data.dataset import ScanDataset, make_loader, set_loader_epoch
from gdna_cli.model import deformer, grids
from gdna_cli.model.fields import GDNAModel
from gdna_cli.model.targets import body_targets
from gdna_cli.train.checkpoints import load_checkpoint

torch.set_num_threads(2)
torch.set_flush_denormal(True)
body = load_body_model()
config = CPU_SMALL
t = config.train
ds = ScanDataset(Path(sys.argv[1]), split="train", config=config.sampling, seed=t.seed, body=body, progress=False)
loader = make_loader(ds, batch_size=8, shuffle=True, seed=t.seed, drop_last=True)
set_loader_epoch(loader, 0)
targets = body_targets(body, ds.betas, t.bone_samples_per_bone, t.skinning_prior, t.seed)
state = load_checkpoint(Path(sys.argv[2]))
core = GDNAModel(config.model, body.num_bones, 6, ds.num_scans, body.bone_names)
core.load_state_dict(state["model"])
touched = []
orig = grids.sample_rows


def rec(rows, shape, x, subject, bmin, bmax):
    d, h, w = shape
    steps = torch.tensor([w - 1, h - 1, d - 1], dtype=x.dtype)
    tt = ((x - bmin) / (bmax - bmin)).clamp(0.0, 1.0) * steps
    c = tt.floor().minimum(steps - 1.0).long()
    base = (c[:, 2] * h + c[:, 1]) * w + c[:, 0] + (subject * (d * h * w) if subject is not None else 0)
    off = torch.tensor([(dz * h + dy) * w + dx for dz in (0, 1) for dy in (0, 1) for dx in (0, 1)])
    touched.append((base[:, None] + off).reshape(-1))
    return orig(rows, shape, x, subject, bmin, bmax)


deformer.sample_rows = rec
for i, batch in enumerate(loader):
    if i == 3:
        break
    touched.clear()
    transforms = batch["bone_transforms"] @ torch.linalg.inv(targets.canonical[batch["index"]])
    z = core.z_shape(batch["index"]).detach()
    with torch.no_grad():
        vol = core.features(z)
        core.posed_occupancy(batch["points"], transforms, batch["betas"], z, vol, with_gradients=False)
    g = 1
    for s in config.model.skinning_grid:
        g *= s
    mask = torch.zeros(8 * g, dtype=torch.bool)
    calls = len(touched)
    per_call = []
    for ids in touched:
        new = ~mask[ids]
        mask[ids] = True
        per_call.append(int(mask.sum()))
    print(f"batch {i}: {calls} lookups, voxels read {mask.float().mean():.3f} of {8 * g}; cumulative by call {per_call[:12]}")

"""Diagnose correspondences: how far the model's canonical roots of posed scan vertices are from GT.

Run from a checkout on a synthetic dataset (it needs gt/):
    python scripts/diagnose_roots.py DATA [--checkpoint RUN/checkpoint.pt] [--scan 0] [--points 3000]
Without a checkpoint it builds a fresh cpu-small model and runs the skinning warm-up first.
Prints the fraction of points with a valid root and the error of the best valid candidate.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import trimesh

from gdna_cli.body import load_body_model
from gdna_cli.config import CPU_SMALL, Config
from gdna_cli.data.dataset import ScanDataset
from gdna_cli.model import deformer
from gdna_cli.model.fields import GDNAModel
from gdna_cli.model.targets import body_targets
from gdna_cli.train.checkpoints import load_checkpoint
from gdna_cli.train.coarse import warm_up_skinning


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("data", type=Path)
    ap.add_argument("--checkpoint", type=Path)
    ap.add_argument("--scan", type=int, default=0)
    ap.add_argument("--points", type=int, default=3000)
    args = ap.parse_args()
    body = load_body_model()
    state = load_checkpoint(args.checkpoint) if args.checkpoint else None
    config = Config.from_dict(state["config"]) if state else CPU_SMALL
    ds = ScanDataset(args.data, split="train", config=config.sampling, body=body, progress=False)
    targets = body_targets(body, ds.betas, config.train.bone_samples_per_bone)
    torch.manual_seed(config.train.seed)
    model = GDNAModel(config.model, body.num_bones, 6, ds.num_scans, body.bone_names)
    if state:
        model.load_state_dict(state["model"])
    else:
        print("skinning warm-up MSE", warm_up_skinning(model, targets, ds.betas, config, torch.Generator().manual_seed(0)))
    i = args.scan
    sid = ds.ids[i]
    with np.load(args.data / "gt" / f"{sid}.npz", allow_pickle=False) as gt:
        canon = gt["canonical_vertices"]
        dense = np.zeros((len(canon), body.num_bones), np.float32)
        np.put_along_axis(dense, gt["weight_index"].astype(np.int64), gt["weight_value"], 1)
    scan = trimesh.load(ds.entries[i].mesh_path, process=False)
    pick = np.random.default_rng(0).choice(len(scan.vertices), min(args.points, len(scan.vertices)), replace=False)
    posed = torch.from_numpy(np.asarray(scan.vertices)[pick]).float()[None]
    truth = torch.from_numpy(canon[pick])
    index = torch.tensor([i])
    transforms = ds.bone_transforms[index] @ torch.linalg.inv(targets.canonical[index])
    check = deformer.skin_points(truth[None], torch.from_numpy(dense[pick])[None], transforms)
    gap = (check[0] - posed[0]).norm(dim=-1)
    print(f"GT weights (top 4) reproduce the scan: median {float(gap.median()):.1e} m, max {float(gap.max()):.1e} m")
    z = model.z_shape(index)
    with torch.no_grad():
        query = model.posed_occupancy(posed, transforms, ds.betas[index], z, model.features(z), with_gradients=False)
        w = model.skinning_weights(truth[None], ds.betas[index], z)[0]
    err = (query.roots.x[0] - truth[:, None]).norm(dim=-1)
    err = torch.where(query.roots.valid[0], err, torch.full_like(err, torch.inf)).min(-1).values
    found = torch.isfinite(err)
    print(f"scan {sid}: valid roots {found.float().mean():.3f}; best-root error median {err[found].median():.4f} m, "
          f"within 1 cm {(err < 0.01).float().mean():.3f}, within 2 cm {(err < 0.02).float().mean():.3f}")
    print(f"skinning L1 vs GT at these vertices {float((w - torch.from_numpy(dense[pick])).abs().sum(-1).mean()):.3f}")


if __name__ == "__main__":
    main()

"""Pose each GT canonical clothed mesh with a trained model's skinning field and with its GT weights.

Usage: python learned_vs_gt.py MODEL DATA. The same vertices and figures as prior_vs_gt.py, with the weights
the model's skinning field gives at the GT canonical vertices (its training code and betas for each scan).
"""

from __future__ import annotations

import glob
import os
import sys
from pathlib import Path

import numpy as np
import torch

from gdna_cli.body import linear_blend_skinning, load_body_model
from gdna_cli.fit.latent import canonical_to_posed
from gdna_cli.formats.modelfile import load_model_file

LOOSE = ["skirt", "dress", "long-coat"]


def main(model_path: str, data: str) -> None:
    torch.set_num_threads(1)
    body, modelfile = load_body_model(), load_model_file(Path(model_path))
    rows = []
    for gt_path in sorted(glob.glob(f"{data}/gt/*.npz")):
        name = os.path.basename(gt_path)[:-4]
        gt, scan = np.load(gt_path), np.load(f"{data}/scans/{name}.npz")
        i = modelfile.train_ids.index(name)
        betas = modelfile.train_betas[i:i + 1]
        pick = np.random.default_rng(0).choice(len(gt["canonical_vertices"]), 20000, replace=False)
        x = torch.from_numpy(gt["canonical_vertices"][pick]).float()[None]
        w_gt = np.zeros((len(pick), body.num_bones))
        np.put_along_axis(w_gt, gt["weight_index"][pick].astype(int), gt["weight_value"][pick], 1)
        with torch.no_grad():
            w = modelfile.model.skinning_weights(x, betas, modelfile.train_latents["z_shape"][i:i + 1])[0].double().numpy()
            rest = body.rest(torch.from_numpy(scan["betas"]).float()[None])
            transforms = canonical_to_posed(body, rest.joints, torch.from_numpy(scan["rotvec"]).float()[None],
                                            torch.from_numpy(scan["transl"]).float()[None])
            posed = linear_blend_skinning(x, torch.from_numpy(w).float()[None], transforms)[0].numpy()
            reference = linear_blend_skinning(x, torch.from_numpy(w_gt).float()[None], transforms)[0].numpy()
        err = np.linalg.norm(posed - reference, axis=1) * 1000
        l1 = np.abs(w - w_gt).sum(1)
        loose = np.isin(gt["label_names"][gt["labels"][pick]], LOOSE)
        rows.append((name, err[loose].mean(), np.percentile(err[loose], 95), l1[loose].mean(), err[~loose].mean(),
                     l1[~loose].mean()))
        print(f"{name:10} loose {rows[-1][1]:6.1f} mm p95 {rows[-1][2]:6.1f} L1 {rows[-1][3]:.3f} | other {rows[-1][4]:5.1f} mm "
              f"L1 {rows[-1][5]:.3f}", flush=True)
    m = np.mean([r[1:] for r in rows], 0)
    print(f"mean over scans: loose mm {m[0]:.1f} p95 {m[1]:.1f} L1 {m[2]:.3f} | other mm {m[3]:.1f} L1 {m[4]:.3f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])

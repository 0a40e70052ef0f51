"""Pose each GT canonical clothed mesh with the skinning prior's weights and with its GT weights; how far apart?

Usage: python prior_vs_gt.py DATA  (a gdna synth folder with gt/). 20k GT canonical vertices per scan;
"loose" = vertices labelled skirt, dress or long-coat. Prints mm between the two posings and the L1 of the weights.
"""

from __future__ import annotations

import glob
import os
import sys

import numpy as np
import torch

from gdna_cli.body import linear_blend_skinning, load_body_model
from gdna_cli.config import PriorSampling
from gdna_cli.fit.latent import canonical_to_posed
from gdna_cli.model.targets import prior_weights

PRIORS = (("closest", PriorSampling()), ("diffused", PriorSampling(spread=1.0)))
LOOSE = ["skirt", "dress", "long-coat"]


def scan_rows(body, data: str, name: str) -> list[tuple]:
    gt, scan = np.load(f"{data}/gt/{name}.npz"), np.load(f"{data}/scans/{name}.npz")
    betas = torch.from_numpy(scan["betas"]).float()[None]
    pick = np.random.default_rng(0).choice(len(gt["canonical_vertices"]), 20000, replace=False)
    x = gt["canonical_vertices"][pick].astype(np.float64)
    w_gt = np.zeros((len(pick), body.num_bones))
    np.put_along_axis(w_gt, gt["weight_index"][pick].astype(int), gt["weight_value"][pick], 1)
    verts = body.canonical_vertices(betas)[0].double().numpy()
    faces, weights = body.faces.numpy(), body.skinning_weights.double().numpy()
    rest = body.rest(betas)
    rotvec, transl = torch.from_numpy(scan["rotvec"]).float()[None], torch.from_numpy(scan["transl"]).float()[None]
    transforms = canonical_to_posed(body, rest.joints, rotvec, transl)

    def pose(w: np.ndarray) -> np.ndarray:
        return linear_blend_skinning(torch.from_numpy(x).float()[None], torch.from_numpy(w).float()[None], transforms)[0].numpy()

    reference = pose(w_gt)
    loose = np.isin(gt["label_names"][gt["labels"][pick]], LOOSE)
    rows = []
    for key, sampling in PRIORS:
        w = prior_weights(verts, faces, weights, x, sampling, np.random.default_rng(1))
        err = np.linalg.norm(pose(w) - reference, axis=1) * 1000
        l1 = np.abs(w - w_gt).sum(1)
        rows.append((name, key, int(loose.sum()), err[loose].mean(), np.percentile(err[loose], 95), l1[loose].mean(),
                     err[~loose].mean(), l1[~loose].mean()))
    return rows


def main(data: str) -> None:
    body = load_body_model()
    names = sorted(os.path.basename(p)[:-4] for p in glob.glob(f"{data}/gt/*.npz"))
    rows = [r for name in names for r in scan_rows(body, data, name)]
    print(f"{'scan':10} {'prior':8} {'loose n':>7} {'loose mm':>8} {'p95 mm':>7} {'loose L1':>8} {'other mm':>8} {'other L1':>8}")
    for r in rows:
        print(f"{r[0]:10} {r[1]:8} {r[2]:7d} {r[3]:8.1f} {r[4]:7.1f} {r[5]:8.3f} {r[6]:8.1f} {r[7]:8.3f}")
    for key, _ in PRIORS:
        m = np.mean([r[3:] for r in rows if r[1] == key and r[2] > 0], 0)
        print(f"{key} mean over scans: loose mm {m[0]:.1f} p95 {m[1]:.1f} L1 {m[2]:.3f} | other mm {m[3]:.1f} L1 {m[4]:.3f}")


if __name__ == "__main__":
    main(sys.argv[1])

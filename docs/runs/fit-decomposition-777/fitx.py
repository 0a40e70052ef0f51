"""Register each synth scan once, then run the latent fit from the registration or from the scan's GT pose and
betas (mapped into the registration's normalised frame), with the variants of SETTINGS; mesh and measure each.

Usage: python fitx.py MODEL OUT VARIANTS SCAN [SCAN ...] (VARIANTS: comma-separated names of SETTINGS). One JSON
line per scan and variant (mm; betas_err: mean |betas - GT|; pose_err: mean |rotvec - GT| of the local rotations,
rad), also appended to OUT/rows.jsonl; before them one line of the registration's five worst joints.
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from arm_twist import gt_in_normalised  # this folder's script (on sys.path when run as python .../fitx.py)

from gdna_cli.body import load_body_model
from gdna_cli.evaluate.surface import compare_surfaces
from gdna_cli.fit.command import register_loaded
from gdna_cli.fit.config import RegistrationConfig
from gdna_cli.fit.full import labelled_points, make_fitted_avatar, scan_samples, torch_threads
from gdna_cli.fit.latent import LatentFitConfig, fit_latent
from gdna_cli.fit.scan import load_scan
from gdna_cli.formats.avatar import repose
from gdna_cli.formats.modelfile import load_model_file

THREADS = int(os.environ.get("FITX_THREADS", "2"))
B = LatentFitConfig()
SETTINGS = {
    "base": (B, False),
    "gt": (B, True),
    "long": (dataclasses.replace(B, rounds=12), False),
    "gt_long": (dataclasses.replace(B, rounds=12), True),
    "cand8": (dataclasses.replace(B, nearest_codes=8), False),
    "lr_hi": (dataclasses.replace(B, lr_pose=0.02, lr_rot=0.01, lr_transl=0.006, lr_betas=0.006), False),
    "lowreg": (dataclasses.replace(B, weight_pose=0.1, weight_betas=0.01), False),
    "slowdecay": (dataclasses.replace(B, lr_decay=0.95), False),
    "free": (dataclasses.replace(B, weight_pose=0.1, weight_betas=0.01, lr_pose=0.02, lr_rot=0.01, lr_transl=0.006,
                                 lr_betas=0.006, lr_decay=0.9, rounds=10), False),
    "free_gt": (dataclasses.replace(B, weight_pose=0.1, weight_betas=0.01, lr_pose=0.02, lr_rot=0.01, lr_transl=0.006,
                                 lr_betas=0.006, lr_decay=0.9, rounds=10), True),
    # the registration with one part of the GT put in (global: the root rotation and translation)
    "gt_betas": (B, "betas"),
    "gt_pose": (B, "pose"),
    "gt_arms": (B, "arms"),
    "gt_global": (B, "global"),
}
ARM_WORDS = ("Arm", "Shoulder", "Hand", "Finger", "Thumb")


def main(model_path, out, variants, scans):
    out.mkdir(parents=True, exist_ok=True)
    modelfile, body, rc = load_model_file(model_path), load_body_model("cpu"), RegistrationConfig()
    for path in scans:
        scan = load_scan(Path(path), rc)
        gt = np.load(str(path).replace(".ply", ".npz"))
        t0 = time.time()
        with torch_threads(THREADS):
            reg = register_loaded(scan, config=rc, log=lambda m: None)
        register_s = time.time() - t0
        M = reg.scan_to_normalised
        s = np.cbrt(np.linalg.det(M[:3, :3]))
        rot_ok = abs(s - 1) < 1e-6  # a rigid map (synth scans are in metres): the GT pose maps over exactly
        gt_rotvec, gt_transl = (a.astype(np.float32) for a in gt_in_normalised(body, gt, M))
        err = np.abs(reg.rotvec[1:] - gt["rotvec"][1:]).sum(1)
        worst = np.argsort(-err)[:5] + 1
        print(json.dumps({"scan": Path(path).stem,
                          "reg_worst_joints": [(body.bone_names[j], round(float(err[j - 1]), 3)) for j in worst],
                          "reg_root_err": float(np.abs(reg.rotvec[0] - gt_rotvec[0]).sum()),
                          "reg_transl_err": float(np.abs(reg.transl - gt_transl).sum())}), flush=True)
        for name in variants.split(","):
            cfg, from_gt = SETTINGS[name]
            if from_gt and not rot_ok:
                print(json.dumps({"scan": Path(path).stem, "variant": name, "skip": "not a rigid map", "M": M.tolist()}))
                continue
            betas, rotvec, transl = reg.betas, reg.rotvec.copy(), reg.transl
            if from_gt is True:
                betas, rotvec, transl = gt["betas"], gt_rotvec, gt_transl
            elif from_gt == "betas":
                betas = gt["betas"]
            elif from_gt == "pose":
                rotvec, transl = gt_rotvec, gt_transl
            elif from_gt == "arms":
                arms = [j for j, n in enumerate(body.bone_names) if any(w in n for w in ARM_WORDS)]
                rotvec[arms] = gt_rotvec[arms]
            elif from_gt == "global":
                rotvec[0], transl = gt_rotvec[0], gt_transl
            rng = np.random.default_rng(cfg.seed)
            labelled, space = labelled_points(reg, cfg, rc, rng, lambda m: None)
            t1 = time.time()
            with torch_threads(THREADS):
                fit = fit_latent(modelfile, body, labelled.points, labelled.labels, betas, rotvec, transl, cfg,
                                 space=space)
            latent_s = time.time() - t1
            avatar = make_fitted_avatar(modelfile, body, fit, cfg, "x", Path(path).name)
            posed, _ = repose(avatar, fit.rotvec[None], fit.transl[None])
            samples, scan_norm = scan_samples(reg, cfg.metric_samples, rc, rng)
            mesh = None if reg.scan.faces is None else (scan_norm, reg.scan.faces)
            f = compare_surfaces(samples, mesh, posed[0].astype(np.float64), avatar.faces, cfg.metric_samples, rng, 1.0)
            b = compare_surfaces(samples, mesh, reg.body_norm.astype(np.float64), reg.faces, cfg.metric_samples, rng, 1.0)
            row = {"scan": Path(path).stem, "variant": name, "s2f": round(f["scan_to_fit_mean_m"] * 1000, 2),
                   "f2s": round(f["fit_to_scan_mean_m"] * 1000, 2),
                   "body_s2f": round(b["scan_to_fit_mean_m"] * 1000, 2),
                   "body_f2s": round(b["fit_to_scan_mean_m"] * 1000, 2), "code_sd": fit.code_sd, "start": fit.label,
                   "loss": fit.loss, "latent_s": round(latent_s, 1), "register_s": round(register_s, 1),
                   "betas_err": float(np.abs(fit.betas - gt["betas"]).mean()),
                   "pose_err": float(np.abs(fit.rotvec[1:] - gt["rotvec"][1:]).mean())}
            print(json.dumps(row), flush=True)
            with open(out / "rows.jsonl", "a") as fh:
                fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]), sys.argv[3], sys.argv[4:])

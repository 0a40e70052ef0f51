"""Register each scan once, then run the latent fit with several settings; mesh and measure each.

Usage: python latvar.py MODEL OUT SCAN [SCAN ...]. One JSON line per scan and setting (mm, code_sd, seconds),
also appended to OUT/rows.jsonl.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from gdna_cli.body import load_body_model
from gdna_cli.evaluate.surface import compare_surfaces
from gdna_cli.fit.command import register_loaded
from gdna_cli.fit.config import RegistrationConfig
from gdna_cli.fit.full import labelled_points, make_fitted_avatar, scan_samples, torch_threads
from gdna_cli.fit.latent import LatentFitConfig, fit_latent
from gdna_cli.fit.scan import load_scan
from gdna_cli.formats.avatar import repose
from gdna_cli.formats.modelfile import load_model_file

BASE = LatentFitConfig()
SETTINGS = {
    "bound": BASE,
    "nobound": dataclasses.replace(BASE, max_code_sd=0.0),
    "bound_noglobal": dataclasses.replace(BASE, lr_rot=0.0, lr_transl=0.0),
    "bound_nopose": dataclasses.replace(BASE, lr_rot=0.0, lr_transl=0.0, lr_pose=0.0),
}


def main(model_path: str, out: Path, scans: list[str]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    modelfile, body, rc = load_model_file(model_path), load_body_model("cpu"), RegistrationConfig()
    for path in scans:
        scan = load_scan(Path(path), rc)
        start = time.time()
        with torch_threads(1):
            reg = register_loaded(scan, config=rc, log=lambda m: None)
        register_s = time.time() - start
        for name, cfg in SETTINGS.items():
            rng = np.random.default_rng(cfg.seed)
            labelled, space = labelled_points(reg, cfg, rc, rng, lambda m: None)
            start = time.time()
            fit = fit_latent(modelfile, body, labelled.points, labelled.labels, reg.betas, reg.rotvec, reg.transl, cfg,
                             space=space)
            latent_s = time.time() - start
            avatar = make_fitted_avatar(modelfile, body, fit, cfg, "x", Path(path).name)
            posed, _ = repose(avatar, fit.rotvec[None], fit.transl[None])
            samples, scan_norm = scan_samples(reg, cfg.metric_samples, rc, rng)
            mesh = None if reg.scan.faces is None else (scan_norm, reg.scan.faces)
            f = compare_surfaces(samples, mesh, posed[0].astype(np.float64), avatar.faces, cfg.metric_samples, rng, 1.0)
            b = compare_surfaces(samples, mesh, reg.body_norm.astype(np.float64), reg.faces, cfg.metric_samples, rng, 1.0)
            row = {"scan": Path(path).stem, "variant": name, "s2f": f["scan_to_fit_mean_m"] * 1000,
                   "f2s": f["fit_to_scan_mean_m"] * 1000, "body_s2f": b["scan_to_fit_mean_m"] * 1000,
                   "body_f2s": b["fit_to_scan_mean_m"] * 1000, "code_sd": fit.code_sd, "start": fit.label,
                   "loss": fit.loss, "latent_s": latent_s, "register_s": register_s}
            print(json.dumps(row), flush=True)
            with open(out / "rows.jsonl", "a") as fh:
                fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main(sys.argv[1], Path(sys.argv[2]), sys.argv[3:])

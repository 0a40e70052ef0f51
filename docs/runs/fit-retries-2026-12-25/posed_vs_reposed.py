# ruff: noqa  (a one-off measurement script, kept as it was run)
"""The fitted surface two ways, against the same scan samples: the canonical avatar reposed by its vertex weights
(what `gdna fit` writes as fitted.ply) and MISE of the posed occupancy through the deformer (the max over the
canonical roots the fit itself optimises).

Usage: python posed_vs_reposed.py OUT SCAN.ply [SCAN.ply ...]   (default model; one JSON line per scan in OUT)
"""

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from gdna_cli.api import load_model
from gdna_cli.body import load_body_model
from gdna_cli.evaluate.surface import compare_surfaces
from gdna_cli.fit.full import fit_scan, scan_samples, to_normalised
from gdna_cli.fit.latent import LatentFitConfig, canonical_to_posed
from gdna_cli.fit.config import RegistrationConfig
from gdna_cli.inference import largest_component
from gdna_cli.model.mise import extract_isosurface

out = Path(sys.argv[1])
model = load_model(None, "cpu")
body = load_body_model("cpu")
net = model.modelfile.model
for path in sys.argv[2:]:
    t0 = time.perf_counter()
    res = fit_scan(Path(path), model.modelfile, model.model_id, log=lambda m: None)
    t_fit = time.perf_counter() - t0
    fit = res.latent
    betas = torch.as_tensor(fit.betas, dtype=torch.float32)[None]
    z = torch.as_tensor(fit.z_shape, dtype=torch.float32)[None]
    with torch.no_grad():
        joints = body.rest(betas).joints
        A = canonical_to_posed(body, joints, torch.as_tensor(fit.rotvec, dtype=torch.float32)[None],
                               torch.as_tensor(fit.transl, dtype=torch.float32)[None])
        volume = net.features(z)

    def field(p):
        outv = np.empty(len(p), np.float32)
        with torch.no_grad():
            for s in range(0, len(p), 16384):
                x = torch.as_tensor(p[s:s + 16384], dtype=torch.float32)[None]
                outv[s:s + 16384] = net.posed_occupancy(x, A, betas, z, volume, with_gradients=False).logits[0].numpy()
        return outv

    t1 = time.perf_counter()
    lo, hi = res.fitted_norm.min(0) - 0.1, res.fitted_norm.max(0) + 0.1
    base = float((hi - lo).max()) / 8
    v, f, _, stats = extract_isosurface(field, lo, hi, base_spacing=base, steps=4, track=True)
    v, f = largest_component(v, f)
    t_posed = time.perf_counter() - t1
    rng = np.random.default_rng(0)
    samples, scan_norm = scan_samples(res.registration, 30000, RegistrationConfig(), rng)
    mesh = None if res.registration.scan.faces is None else (scan_norm, res.registration.scan.faces)
    mpu = float(res.registration.metrics["metres_per_unit"])
    rep = compare_surfaces(samples, mesh, res.fitted_norm.astype(np.float64), res.faces, 30000, np.random.default_rng(1), mpu)
    pos = compare_surfaces(samples, mesh, v, f, 30000, np.random.default_rng(1), mpu)
    body_m = compare_surfaces(samples, mesh, res.registration.body_norm.astype(np.float64), res.registration.faces, 30000,
                              np.random.default_rng(1), mpu)
    row = {"scan": Path(path).stem, "fit_seconds": round(t_fit, 1), "posed_mise_seconds": round(t_posed, 1),
           "posed_mise_queries": int(stats.queries)}
    for name, m in (("reposed", rep), ("posed_mise", pos), ("body", body_m)):
        row[name] = [round(m["scan_to_fit_mean_m"] * 1e3, 2), round(m["fit_to_scan_mean_m"] * 1e3, 2), round(m["fscore"], 3)]
    print(json.dumps(row), flush=True)
    with open(out, "a") as fh:
        fh.write(json.dumps(row) + "\n")
    import trimesh
    trimesh.Trimesh(v, f, process=False).export(str(out.with_suffix("")) + f"_{Path(path).stem}_posed.ply")
    trimesh.Trimesh(res.fitted_norm, res.faces, process=False).export(str(out.with_suffix("")) + f"_{Path(path).stem}_reposed.ply")

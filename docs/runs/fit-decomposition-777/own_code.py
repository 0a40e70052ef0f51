"""The capacity floor of the latent fit: training scans meshed with their own training code, GT betas and GT pose.

Usage: python own_code.py MODEL DATA N (N training scans spread over the model's train_ids; DATA is its training
data). Prints scan-to-fit and fit-to-scan (mm) and the F-score at 1 cm, MISE resolution 128 as gdna fit.
"""

from __future__ import annotations

import sys
import time
import types

import numpy as np
import torch

from gdna_cli.api import load_model
from gdna_cli.evaluate.surface import compare_surfaces, mesh_samples
from gdna_cli.fit.full import make_fitted_avatar
from gdna_cli.fit.latent import LatentFitConfig
from gdna_cli.formats.avatar import repose
from gdna_cli.formats.meshes import read_mesh


def main(model_path: str, data: str, count: int) -> None:
    torch.set_num_threads(1)
    model = load_model(model_path, "cpu")
    modelfile = model.modelfile
    rows = []
    for i in np.linspace(0, len(modelfile.train_ids) - 1, count).round().astype(int):
        start = time.time()
        scan_id = modelfile.train_ids[i]
        gt = np.load(f"{data}/scans/{scan_id}.npz")
        code = np.asarray(modelfile.train_latents["z_shape"][i], np.float32)
        fit = types.SimpleNamespace(betas=gt["betas"].astype(np.float32), z_shape=code, label=f"train {i}", loss=0.0)
        avatar = make_fitted_avatar(modelfile, model.body, fit, LatentFitConfig(), model.model_id, scan_id)
        posed, _ = repose(avatar, gt["rotvec"][None], gt["transl"][None])
        vertices, faces = read_mesh(f"{data}/scans/{scan_id}.ply")[:2]
        rng = np.random.default_rng(0)
        samples = mesh_samples(vertices, faces, 30000, rng)
        m = compare_surfaces(samples, (vertices, faces), posed[0].astype(np.float64), avatar.faces, 30000, rng)
        rows.append((m["scan_to_fit_mean_m"] * 1e3, m["fit_to_scan_mean_m"] * 1e3, m["fscore"]))
        print(f"{scan_id} s2f {rows[-1][0]:.1f} mm f2s {rows[-1][1]:.1f} mm F@1cm {rows[-1][2]:.3f} "
              f"({time.time() - start:.0f} s)", flush=True)
    r = np.array(rows)
    print(f"mean s2f {r[:, 0].mean():.1f} f2s {r[:, 1].mean():.1f} median {np.median(r[:, 0]):.1f} "
          f"{np.median(r[:, 1]):.1f} F {r[:, 2].mean():.3f}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], int(sys.argv[3]))

"""The first measurement of the code mixture (2026-12-18, before it was in the product): gdna eval generation with a
shrunk-KDE prior over the training codes, monkeypatched in. The product's --prior mixture draws the same formula.
z = mean + a (c_j - mean) + h (scale eps) @ basis, a = sqrt(1 - h^2): the training codes' covariance kept.
usage: python mixprior.py MODEL HELDOUT OUT H [per-subject]"""
import sys
from pathlib import Path

import numpy as np

import gdna_cli.inference as inf
from gdna_cli.evaluate import generation_command as gc

model, heldout, out, h = sys.argv[1], sys.argv[2], sys.argv[3], float(sys.argv[4])
orig_prior = inf.draw_latent


def mixture_draw(prior, rng, truncation):
    if "codes" not in prior:
        return orig_prior(prior, rng, truncation)
    codes = prior["codes"]
    mean = np.asarray(prior["mean"], np.float64)
    basis = np.asarray(prior["basis"], np.float64)
    scale = np.asarray(prior["scale"], np.float64)
    j = rng.integers(len(codes))
    a = (1 - h * h) ** 0.5
    eps = rng.standard_normal(len(scale))
    return (mean + a * (codes[j] - mean) + h * (scale * eps) @ basis).astype(np.float32)


inf.draw_latent = mixture_draw
from gdna_cli.formats import modelfile as mf  # noqa: E402

orig = mf.ModelFile.prior


def prior(self, kind="pca"):
    p = orig(self, "pca")
    zs = dict(p["z_shape"])
    zs["codes"] = self.train_latents["z_shape"].double().numpy()
    return {"z_shape": zs, "z_detail": p["z_detail"]}


mf.ModelFile.prior = prior
req = gc.GenerationRequest(model=Path(model), heldout=Path(heldout), count=32, out=Path(out))
doc = gc.run_generation(req, show_progress=False)
print({k: v for k, v in doc.items() if k in ("samples", "train", "heldout")})

"""Tune the code mixture's bandwidth on a tuning held-out set: gdna eval generation (the product's) per h.
usage: python tune_prior.py MODEL HELDOUT OUTROOT H1 [H2 ...]   (h = 1 also runs as "pca" for comparison: pass pca)"""
import json
import sys
import time
from pathlib import Path

import gdna_cli.model.prior as prior_module
from gdna_cli.evaluate import generation_command as gc

model, heldout, root = sys.argv[1], Path(sys.argv[2]), Path(sys.argv[3])
for h in sys.argv[4:]:
    t = time.time()
    kind = "pca" if h == "pca" else "mixture"
    if kind == "mixture":
        prior_module.MIXTURE_BANDWIDTH = float(h)
    req = gc.GenerationRequest(model=Path(model), heldout=heldout, count=32, out=root / f"h{h}", prior=kind,
                               render=False)
    doc = gc.run_generation(req, show_progress=False)
    s = doc["samples"]
    print(json.dumps({"h": h, "spread_ratio": round(s["spread_ratio"], 3), "mmd": round(s["mmd_cd_x1e3"], 3),
                      "cov": s["cov_cd_percent"], "nna": s["one_nna_cd_percent"], "s": round(time.time() - t)}),
          flush=True)

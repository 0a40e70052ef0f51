# ruff: noqa  (a one-off measurement script, kept as it was run: gdna fit over scans with LatentFitConfig fields overridden; usage: EXTRA="field=value ..." python fitrun.py OUTDIR SCAN...)
import sys, os, time, dataclasses
from pathlib import Path
import torch
torch.set_num_threads(2); torch.set_flush_denormal(True)
import gdna_cli.api as api
from gdna_cli.fit.latent import LatentFitConfig
from gdna_cli.fit.full import write_fit
extra = {k: float(v) if "." in v else int(v) for k, v in (a.split("=") for a in os.environ.get("EXTRA", "").split())}
cfg = dataclasses.replace(LatentFitConfig(), **extra)
out = Path(sys.argv[1]); out.mkdir(parents=True, exist_ok=True)
print(extra, flush=True)
for scan in sys.argv[2:]:
    d = out / Path(scan).stem
    if (d / "metrics.json").exists():
        continue
    t = time.time()
    r = api.fit(scan, body_only=False, latent_config=cfg)
    write_fit(r, d)
    m, b = r.metrics['fit'], r.metrics['body_only']
    print(Path(scan).stem, 'fit', round(m['scan_to_fit_mean_m']*1e3,1), round(m['fit_to_scan_mean_m']*1e3,1),
          'body', round(b['scan_to_fit_mean_m']*1e3,1), round(b['fit_to_scan_mean_m']*1e3,1),
          'code_sd', r.metrics['latent']['code_sd'], 'limb', r.metrics['latent'].get('limb_search_won'),
          'poor', r.poor, 's', round(time.time()-t,1), flush=True)

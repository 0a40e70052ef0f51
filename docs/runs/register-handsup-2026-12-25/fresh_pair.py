# ruff: noqa  (a one-off measurement script: gdna fit --body-only of each scan without and with the "both-hands-up" start, which was named "arms-up" when it ran; usage: python fresh_pair.py SCAN...)
import sys, dataclasses, torch, time, json
torch.set_num_threads(1); torch.set_flush_denormal(True)
import gdna_cli.api as api
from gdna_cli.fit.config import RegistrationConfig
new = RegistrationConfig()
old = dataclasses.replace(new, start_poses=tuple(p for p in new.start_poses if p != "both-hands-up"))
for scan in sys.argv[1:]:
    for name, cfg in (("without", old), ("arms-up", new)):
        t = time.time()
        r = api.fit(scan, body_only=True, config=cfg, verbose=False)
        m = r.metrics
        print(json.dumps({"scan": scan.split('/')[-1], "variant": name, "scan_to_body_mm": round(m['scan_to_body_mean_m']*1e3, 1),
              "body_to_scan_mm": round(m['body_to_scan_mean_m']*1e3, 1), "start": m.get('start'), "loss": m.get('loss'), "s": round(time.time()-t, 1)}), flush=True)

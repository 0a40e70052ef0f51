# ruff: noqa  (a one-off measurement script, kept as it was run)
"""The skirt16 subjects (seed 0: s0002 s0003 s0005 s0006 s0008 s0013 s0015 s0020, 2 poses) with solid loose shells."""

import dataclasses, sys, time
from pathlib import Path
from gdna_cli.body import load_body_model
from gdna_cli.data.outfits import OutfitConfig
from gdna_cli.data.synth import SynthConfig, _run_subject
from gdna_cli.fileio import ensure_output_dir

out = Path("/work/dev/solid16")
for sub in ("scans", "gt", ".synth"):
    (out / sub).mkdir(parents=True, exist_ok=True)
load_body_model()
config = dataclasses.replace(SynthConfig(), outfit=dataclasses.replace(OutfitConfig(), solid_loose=True))
t = time.time()
for s in [int(a) for a in sys.argv[1:]]:
    r = _run_subject((s, 0, 2, out, config))
    print(s, r.get("outfit", r.get("labels")), time.time() - t, flush=True)

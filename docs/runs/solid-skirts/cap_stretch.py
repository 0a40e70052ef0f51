# ruff: noqa  (a one-off measurement script; the figures in its docstring are what it printed on 2026-12-25)
"""How far a solid skirt's shell edges stretch in the walk (tests/test_outfits.py cases). Run from the repo root:
python docs/runs/solid-skirts/cap_stretch.py  (2026-12-25: tank+skirt up to 5.9x on 25-69 of 42982 edges near the midline)."""

import sys
import numpy as np

sys.path.insert(0, "tests")
import test_outfits as T
from gdna_cli.body import load_body_model

body = load_body_model()
for case in ("tank+skirt", "dress+ponytail+cap"):
    subj = T.build(body, case)
    tube, shell = T.loose_shell(subj)
    edges = T.shell_edges(subj, shell)
    for t, rotvec in T.walk_frames(body):
        r = T.edge_stretch(body, subj, edges, rotvec)
        bad = edges[r > 3.0]
        if len(bad):
            mid = subj.vertices[bad].mean(1)
            print(
                case,
                t,
                len(bad),
                "of",
                len(edges),
                "max",
                r.max().round(2),
                "canonical z of bad edges",
                mid[:, 2].min().round(3),
                mid[:, 2].max().round(3),
                "|x|",
                np.abs(mid[:, 0]).max().round(3),
                "hem_z",
                round(float(tube.hem_z), 3),
            )

"""Run a gdna command with the canonical leg spread changed (experiment only: the model file does not record it).

Usage: GDNA_LEG_SPREAD=15 python spread.py train DATA --out RUN ...  |  python spread.py --sheet MODEL OUT.png
"""

import os
import runpy
import sys

import gdna_cli.body as body

spread = float(os.environ.get("GDNA_LEG_SPREAD", "15"))
body.BodyConfig.__init__.__defaults__ = (spread, 1e-4)
assert body.BodyConfig().canonical_leg_spread_deg == spread
if sys.argv[1] == "--sheet":
    sys.argv = ["training_codes.py"] + sys.argv[2:]
    runpy.run_path(os.path.join(os.path.dirname(os.path.abspath(__file__)), "training_codes.py"), run_name="__main__")
else:
    from gdna_cli.cli import main

    sys.argv = ["gdna"] + sys.argv[1:]
    main()

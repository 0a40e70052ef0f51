"""Shared by the benchmarks: a model file to measure when none is given (a cpu-small network fitted to a body)."""

from __future__ import annotations

import time
from pathlib import Path

# The benchmark network: cpu-small's architecture, its occupancy fitted to the neutral canonical body.
FIT_STEPS = 300
FIT_POINTS = 4096
FIT_SKINNING_STEPS = 50


def ensure_model(path: Path | None, scratch: Path, steps: int = FIT_STEPS) -> tuple[Path, str]:
    """The given model file, or a freshly fitted cpu-small body model in scratch. Returns (path, description)."""
    if path is not None:
        return Path(path), str(path)

    from gdna_cli.body import load_body_model
    from gdna_cli.config import CPU_SMALL
    from gdna_cli.devmodels import BodyFit, write_body_model

    body = load_body_model()
    start = time.perf_counter()
    out = write_body_model(scratch / "body-cpu-small.pt", body, body.neutral_betas(), CPU_SMALL,
                           BodyFit(steps=steps, skinning_steps=FIT_SKINNING_STEPS, points=FIT_POINTS))
    return out, f"cpu-small network fitted to the neutral canonical body ({steps} steps, {time.perf_counter() - start:.0f} s)"

"""Shared by the DDP tests: run a worker script under torchrun with two CPU (gloo) ranks."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

WORKER_TAIL = "    Path(sys.argv[-1], f\"rank{os.environ['RANK']}.json\").write_text(json.dumps(out))\n"


def run_two_ranks(tmp_path: Path, worker_body: str, args: list, port: int, timeout: float) -> tuple[dict, dict]:
    """Write ``worker_body`` (which sets ``out`` under ``if __name__ == '__main__':``) as a script, run it on two
    ranks with ``args`` and return each rank's ``out`` as (rank0, rank1). The script's last argument is the folder
    the ranks write rankN.json to."""
    script = tmp_path / "worker.py"
    script.write_text("import json, os, sys\nfrom pathlib import Path\n" + worker_body + WORKER_TAIL)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                           str(port), str(script), *map(str, args), str(tmp_path)],
                          capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    rank0, rank1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    assert rank0["world_size"] == 2 and rank1["rank"] == 1
    assert rank0["weights_sha256"] == rank1["weights_sha256"]
    return rank0, rank1

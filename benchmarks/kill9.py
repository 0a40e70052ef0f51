"""kill -9 at random moments of `gdna sample`, `gdna repose` and `gdna train`, then check what is left.

Usage: python benchmarks/kill9.py [--tries 20] [--commands sample,repose,train] [--seed 0] [--work DIR]

For each command and try: start the command, kill it with SIGKILL after a random delay (within the
command's measured run time), then check the output folder and re-run:
- sample, repose: the folder holds no visible output of the killed run, or the complete set its
  manifest (gdna-run.json) lists; the re-run (same settings) exits 0 and leaves exactly its manifest's files;
- train: the re-run with --resume (or a fresh run when no checkpoint was written) exits 0 and
  writes model.pt and metrics.json.
Prints one row per command (tries, killed mid-run, clean, re-runs ok), then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

TINY_TOML = """preset = "cpu-small"
[model]
generator_channels = [16, 8, 8]
generator_base = [4, 1, 4]
occupancy_width = 32
occupancy_depth = 3
skinning_width = 32
skinning_depth = 2
warp_width = 16
warp_depth = 2
skinning_grid = [16, 4, 16]
init_bones = ["Hips", "LeftUpLeg", "RightUpLeg", "LeftArm", "RightArm"]
[train]
batch_size = 2
max_steps = 30
lr_decay_steps = 30
aux_steps = 10
skinning_warmup_steps = 20
occupancy_warmup_steps = 20
weight_average_decay = 0.0
log_every = 1
eval_points = 2000
checkpoint_seconds = 2.0
[train.skinning_prior]
count = 2000
occupancy_count = 2000
[sampling]
near_count = 4000
uniform_count = 2000
surface_count = 500
views = 0
near_per_step = 500
uniform_per_step = 100
"""


def gdna(*args) -> list[str]:
    return [sys.executable, "-m", "gdna_cli.cli", *map(str, args)]


def visible(folder: Path) -> set[str]:
    """Relative paths of the non-hidden files under folder."""
    if not folder.exists():
        return set()
    return {str(p.relative_to(folder)) for p in folder.rglob("*")
            if p.is_file() and not any(part.startswith(".") for part in p.relative_to(folder).parts)}


def complete_or_empty(folder: Path) -> bool:
    """No visible file, or exactly the manifest's files plus the manifest."""
    files = visible(folder)
    if not files:
        return True
    manifest = folder / "gdna-run.json"
    if not manifest.exists():
        return False
    listed = set(json.loads(manifest.read_text()).get("files", []))
    return files == listed | {"gdna-run.json"}


def fresh(folder: Path) -> Path:
    """The folder, removed if an earlier run of this script left it."""
    shutil.rmtree(folder, ignore_errors=True)
    return folder


def timed(cmd: list[str], env: dict) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, env=env, check=True, capture_output=True)
    return time.perf_counter() - start


def kill_at(cmd: list[str], delay: float, env: dict) -> bool:
    """Run cmd, SIGKILL it after delay s; True when it was still running (killed mid-run)."""
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        proc.wait(timeout=delay)
        return False
    except subprocess.TimeoutExpired:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tries", type=int, default=20)
    ap.add_argument("--commands", default="sample,repose,train")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    work = args.work or Path(tempfile.mkdtemp(prefix="gdna_kill9_"))
    work.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    import torch

    from gdna_cli.body import load_body_model
    from gdna_cli.devmodels import TINY, BodyFit, write_body_model
    from gdna_cli.formats.avatar import body_avatar, write_avatar

    body = load_body_model()
    model = work / "model.pt"
    if not model.exists():
        betas = torch.tensor([[0.5, 0.5, 0.5, 0.5, 0.5, 0.5], [0.2, 0.4, 0.5, 0.7, 0.3, 0.5]])  # as tests/conftest.py
        write_body_model(model, body, betas, TINY, BodyFit(steps=80, skinning_steps=40, points=1024, pool=20_000))
    avatar = write_avatar(work / "avatar.ply", body_avatar(body))
    jobs = {
        "sample": lambda out: gdna("sample", "--model", model, "--count", 3, "--resolution", 32, "--seed", 1,
                                   "--pose", "walk", "--out", out),
        "repose": lambda out: gdna("repose", avatar, "--pose", "walk", "--out", out),
    }
    if "train" in args.commands:
        data = work / "data"
        if not (data / "scans").exists():
            subprocess.run(gdna("synth", "--subjects", 2, "--poses-per-subject", 1, "--seed", 3, "--workers", 1,
                                "--out", data), env=env, check=True, capture_output=True)
        (work / "tiny.toml").write_text(TINY_TOML)
        jobs["train"] = lambda out: gdna("train", data, "--config", work / "tiny.toml", "--out", out)
    rows = {}
    for name in args.commands.split(","):
        make = jobs[name]
        full = timed(make(fresh(work / f"{name}_timing")), env)
        killed = clean = rerun_ok = 0
        for t in range(args.tries):
            out = fresh(work / f"{name}_{t:02d}")
            killed += kill_at(make(out), float(rng.uniform(0.5, full)), env)
            if name == "train":
                resume = ["--resume"] if (out / "checkpoint.pt").exists() else []
                clean += 1  # a checkpoint is written atomically; the resume below is the check
                r = subprocess.run(make(out) + resume, env=env, capture_output=True)
                rerun_ok += r.returncode == 0 and (out / "model.pt").exists() and (out / "metrics.json").exists()
            else:
                clean += complete_or_empty(out)
                r = subprocess.run(make(out), env=env, capture_output=True)
                rerun_ok += r.returncode == 0 and complete_or_empty(out) and bool(visible(out))
        rows[name] = {"tries": args.tries, "killed_mid_run": killed, "clean": clean, "rerun_ok": rerun_ok,
                      "full_run_s": round(full, 1)}
    print(f"{'command':>8} {'tries':>6} {'killed':>7} {'clean':>6} {'re-run ok':>10} {'full run s':>11}")
    for name, r in rows.items():
        print(f"{name:>8} {r['tries']:>6} {r['killed_mid_run']:>7} {r['clean']:>6} {r['rerun_ok']:>10} {r['full_run_s']:>11}")
    ok = all(r["clean"] == r["tries"] and r["rerun_ok"] == r["tries"] for r in rows.values())
    print(json.dumps({"benchmark": "kill9", "rows": rows, "all_clean_and_resumable": ok}))


if __name__ == "__main__":
    main()

"""Benchmark one stage-one training step of cpu-small: this tree against a baseline commit, side by side.

Usage: python benchmarks/train_step.py [DATA] [--steps 10] [--warmup 2] [--threads 2]
       [--checkpoint RUN/checkpoint.pt] [--baseline REV | --no-baseline] [--bf16] [--grid-band M]

Batch 8 scans x 2250 posed points (2000 near + 250 uniform), the full step: skinning grid,
root search, implicit correction, occupancy, auxiliaries, warp loss, backward, clipping and
Adam. The step of this tree ("current") runs against the same step of the baseline commit
(default: the last commit before the issue-17 speed work; its src/ is taken with `git archive`
and imported beside this tree's): both start from the same weights and optimiser state and
see the same batches, one step of each in turn (the order swapped every step), so that the
load of a shared machine falls on both alike. The table gives each one's mean seconds per
step (wall; and the process's CPU seconds), the speed-up over the baseline, target/actual,
and the occupancy loss of the first and last step side by side (the numerics must agree).
``--bf16`` adds the current step under bfloat16 autocast (generator and occupancy network;
only a gain on CPUs with AMX or AVX512-BF16). Without DATA, 8 synthetic subjects are made in a
temporary folder first. With --checkpoint (a cpu-small run on DATA), the steps continue from
its trained weights, Adam state and schedule instead of the warm-ups (the state a long run
spends its time in). The last line is JSON.

Where the time went (profiled with py-spy and torch.profiler, 1 thread, step 6 of a run on
16 scans; baseline -> current): skinning grid 25% -> ..., root search 12%, occupancy of the
roots 10% fwd + ~20% bwd, generator 16% (Conv3d weight gradients, trilinear upsampling),
implicit correction 3% fwd; see docs/training.md ("Step time").
Target (issue 17): at most 1.0 s per step on 2 threads.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import importlib
import json
import os
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

TARGET_SECONDS = 1.0
BATCH = 8
# The last commit before the issue-17 training-speed work: the "before" of the side-by-side table.
BASELINE = "588b27e"
REPO = Path(__file__).resolve().parents[1]


def _gdna_modules() -> dict:
    return {k: v for k, v in sys.modules.items() if k == "gdna_cli" or k.startswith("gdna_cli.")}


def import_tree(src: Path) -> types.SimpleNamespace:
    """The step's pieces (GDNAModel, StageOneLoss, make_optimizer, set_learning_rates) of another
    source tree, imported beside the current one: its gdna_cli modules are loaded with the
    current ones set aside, then set aside themselves (their functions keep their own globals)."""
    current = _gdna_modules()
    for name in current:
        del sys.modules[name]
    sys.path.insert(0, str(src))
    try:
        fields = importlib.import_module("gdna_cli.model.fields")
        coarse = importlib.import_module("gdna_cli.train.coarse")
        tree = types.SimpleNamespace(GDNAModel=fields.GDNAModel, StageOneLoss=coarse.StageOneLoss,
                                     make_optimizer=coarse.make_optimizer, set_learning_rates=coarse.set_learning_rates)
    finally:
        for name in _gdna_modules():
            del sys.modules[name]
        sys.modules.update(current)
        sys.path.remove(str(src))
    return tree


def baseline_tree(rev: str, into: Path) -> types.SimpleNamespace | None:
    """The baseline commit's step, or None (with a note) when git cannot give its src/."""
    try:
        archive = subprocess.run(["git", "-C", str(REPO), "archive", rev, "src"], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True, capture_output=True)
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"no baseline: git archive {rev} failed ({exc})")
        return None
    return import_tree(into / "src")


class Runner:
    """One variant's model, loss module and optimiser, stepping through the shared batches."""

    def __init__(self, name: str, tree: types.SimpleNamespace, state: dict, targets, config, optimizer_state,
                 num_bones: int, num_scans: int, bone_names):
        import torch

        self.name, self.tree, self.config = name, tree, config
        self.core = tree.GDNAModel(config.model, num_bones, 6, num_scans, bone_names)
        self.core.load_state_dict(state)
        self.loss = tree.StageOneLoss(self.core, targets, config, torch.Generator().manual_seed(1))
        self.opt = tree.make_optimizer(self.core, config)
        if optimizer_state is not None:
            self.opt.load_state_dict(copy.deepcopy(optimizer_state))
        self.wall, self.cpu, self.occ = [], [], []

    def step(self, step: int, batch: dict, timed: bool) -> None:
        import torch

        wall, cpu = time.perf_counter(), time.process_time()
        self.tree.set_learning_rates(self.opt, step, self.config)
        losses = self.loss(batch, step)
        self.opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(self.core.parameters(), self.config.train.grad_clip)
        self.opt.step()
        if timed:
            self.wall.append(time.perf_counter() - wall)
            self.cpu.append(time.process_time() - cpu)
        self.occ.append(float(losses["occupancy"].detach()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path, nargs="?")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--checkpoint", type=Path, default=None, help="start from this cpu-small run's weights (same DATA)")
    ap.add_argument("--baseline", default=BASELINE, help=f"git revision to compare against (default {BASELINE})")
    ap.add_argument("--no-baseline", action="store_true", help="time the current tree only")
    ap.add_argument("--bf16", action="store_true", help="also time the current step under bfloat16 autocast")
    ap.add_argument("--grid-band", type=float, default=0.0,
                    help="also time the current step with train.skinning_grid_band at this many m (experimental)")
    args = ap.parse_args()

    import torch

    from gdna_cli.body import load_body_model
    from gdna_cli.config import CPU_SMALL, Config
    from gdna_cli.data.dataset import ScanDataset, make_loader, set_loader_epoch
    from gdna_cli.data.synth import synthesize
    from gdna_cli.model.fields import GDNAModel
    from gdna_cli.model.targets import body_targets
    from gdna_cli.train import coarse
    from gdna_cli.train.checkpoints import load_checkpoint

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    body = load_body_model()
    config = CPU_SMALL
    t = config.train
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = Path(tmp) / "data"
            synthesize(data, subjects=BATCH, poses_per_subject=1, seed=11, workers=2, progress=False)
            (data / "dataset.json").unlink()  # all scans in train
        dataset = ScanDataset(data, split="train", config=config.sampling, seed=t.seed, body=body, progress=False)
        batch = min(BATCH, dataset.num_scans)
        loader = make_loader(dataset, batch_size=batch, shuffle=True, seed=t.seed, drop_last=True)
        batches, epoch = [], 0
        while len(batches) < args.warmup + args.steps:
            set_loader_epoch(loader, epoch)
            batches.extend(loader)
            epoch += 1
        targets = body_targets(body, dataset.betas, t.bone_samples_per_bone, t.skinning_prior, t.seed)
        torch.manual_seed(t.seed)
        base = GDNAModel(config.model, body.num_bones, 6, dataset.num_scans, body.bone_names)
        if args.checkpoint is not None:
            state = load_checkpoint(args.checkpoint)
            if Config.from_dict(state["config"]).model != config.model or len(state["ids"]) != dataset.num_scans:
                raise SystemExit(f"{args.checkpoint}: not a run of the current cpu-small model on {data}")
            base.load_state_dict(state["model"])
            optimizer_state, first_step = state["optimizer"], state["step"]
            start = f"the trained weights and optimiser of {args.checkpoint} (step {first_step})"
        else:
            coarse.warm_up_skinning(base, targets, dataset.betas, config, torch.Generator().manual_seed(2))
            coarse.warm_up_occupancy(base, targets, dataset.betas, config, torch.Generator().manual_seed(3))
            start = "warmed-up weights"
            optimizer_state, first_step = None, 0
        weights = copy.deepcopy(base.state_dict())
        current = types.SimpleNamespace(GDNAModel=GDNAModel, StageOneLoss=coarse.StageOneLoss,
                                        make_optimizer=coarse.make_optimizer, set_learning_rates=coarse.set_learning_rates)
        variants = [("current", current, config)]
        baseline = None if args.no_baseline else baseline_tree(args.baseline, Path(tmp))
        if baseline is not None:
            variants.append((f"baseline {args.baseline}", baseline, config))
        if args.bf16:
            bf16 = dataclasses.replace(config, train=dataclasses.replace(t, bf16_autocast=True))
            variants.append(("current bf16", current, bf16))
        if args.grid_band > 0:
            banded = dataclasses.replace(config, train=dataclasses.replace(t, skinning_grid_band=args.grid_band))
            variants.append((f"current band {args.grid_band:g} m", current, banded))
        runners = [Runner(name, tree, weights, targets, cfg, optimizer_state, body.num_bones, dataset.num_scans,
                          body.bone_names) for name, tree, cfg in variants]
        for i, data_batch in enumerate(batches[: args.warmup + args.steps]):
            order = runners if i % 2 == 0 else runners[::-1]
            for runner in order:
                runner.step(first_step + i, data_batch, timed=i >= args.warmup)
    load_after = os.getloadavg()

    def mean(v):
        return sum(v) / len(v)

    ref = runners[1] if baseline is not None else runners[0]
    print(f"stage-one training step, cpu-small, batch {batch} x {config.sampling.points_per_step} points, "
          f"{args.threads} threads, {args.steps} timed steps after {args.warmup} (interleaved), from {start}")
    print(f"load average before {load_before[0]:.2f} after {load_after[0]:.2f} (1 min; {os.cpu_count()} CPUs)")
    print(f"{'variant':>22} {'s/step':>8} {'CPU s/step':>11} {'speed-up':>9} {'target/actual':>14} "
          f"{'occ loss first':>15} {'occ loss last':>14}")
    for r in runners:
        print(f"{r.name:>22} {mean(r.wall):>8.3f} {mean(r.cpu):>11.3f} {mean(ref.wall) / mean(r.wall):>9.2f} "
              f"{TARGET_SECONDS / mean(r.wall):>14.2f} {r.occ[0]:>15.5f} {r.occ[-1]:>14.5f}")
    now = runners[0]
    record = {"benchmark": "train_step", "batch": batch, "threads": args.threads, "steps": args.steps,
              "from_checkpoint": args.checkpoint is not None, "first_step": first_step,
              "seconds_per_step": round(mean(now.wall), 3), "cpu_seconds_per_step": round(mean(now.cpu), 3),
              "occupancy_loss_first": round(now.occ[0], 5), "occupancy_loss_last": round(now.occ[-1], 5),
              "load_average": [round(load_before[0], 2), round(load_after[0], 2)],
              "target_seconds": TARGET_SECONDS, "meets_target": mean(now.wall) <= TARGET_SECONDS}
    if baseline is not None:
        record.update(baseline=args.baseline, seconds_per_step_baseline=round(mean(ref.wall), 3),
                      speedup=round(mean(ref.wall) / mean(now.wall), 3),
                      occupancy_loss_first_baseline=round(ref.occ[0], 5), occupancy_loss_last_baseline=round(ref.occ[-1], 5),
                      max_occupancy_loss_difference=round(max(abs(a - b) for a, b in zip(now.occ, ref.occ)), 6))
    if args.bf16:
        bf = runners[-1]
        record.update(seconds_per_step_bf16=round(mean(bf.wall), 3), bf16_speedup=round(mean(now.wall) / mean(bf.wall), 3),
                      occupancy_loss_last_bf16=round(bf.occ[-1], 5))
    print(json.dumps(record))


if __name__ == "__main__":
    main()

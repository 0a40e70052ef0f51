"""Benchmark one stage-one training step of cpu-small: float32 against bfloat16 autocast.

Usage: python benchmarks/train_step.py [DATA] [--steps 10] [--threads 2] [--checkpoint RUN/checkpoint.pt]

Batch 8 scans x 2250 posed points (2000 near + 250 uniform), the full step: skinning grid,
root search, implicit correction, occupancy, auxiliaries, warp loss, backward, clipping and
Adam. Both precisions start from the same warmed-up weights and see the same batches; their
losses are printed side by side. Without DATA, 8 synthetic subjects are made in a temporary
folder first. With --checkpoint (a cpu-small run on DATA), the steps start from its trained
weights instead of the warm-ups (minutes faster, and the state a long run spends its time in).
Target (the core issue): at most 1.5 s per step on the 2-core machine.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import tempfile
import time
from pathlib import Path

TARGET_SECONDS = 1.5
BATCH = 8


def run_steps(core, targets, config, batches, steps: int, warmup: int, optimizer_state=None,
              first_step: int = 0) -> tuple[float, list[float]]:
    """Seconds per step (after ``warmup`` steps) and the occupancy loss of every step.

    optimizer_state / first_step: continue a run's Adam state and learning-rate schedule.
    """
    import torch

    from gdna_cli.train.coarse import StageOneLoss, make_optimizer, set_learning_rates

    noise = torch.Generator().manual_seed(1)
    runner = StageOneLoss(core, targets, config, noise)
    opt = make_optimizer(core, config)
    if optimizer_state is not None:
        opt.load_state_dict(copy.deepcopy(optimizer_state))
    occ, times = [], []
    for step, batch in enumerate(batches[: warmup + steps], start=first_step):
        start = time.perf_counter()
        set_learning_rates(opt, step, config)
        losses = runner(batch, step)
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(core.parameters(), config.train.grad_clip)
        opt.step()
        times.append(time.perf_counter() - start)
        occ.append(float(losses["occupancy"].detach()))
    return sum(times[warmup:]) / steps, occ


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("data", type=Path, nargs="?")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--checkpoint", type=Path, default=None, help="start from this cpu-small run's weights (same DATA)")
    args = ap.parse_args()

    import torch

    from gdna_cli.body import load_body_model
    from gdna_cli.config import CPU_SMALL, Config
    from gdna_cli.data.dataset import ScanDataset, make_loader
    from gdna_cli.data.synth import synthesize
    from gdna_cli.model.fields import GDNAModel
    from gdna_cli.model.targets import body_targets
    from gdna_cli.train.checkpoints import load_checkpoint
    from gdna_cli.train.coarse import warm_up_occupancy, warm_up_skinning

    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    body = load_body_model()
    config = CPU_SMALL
    t = config.train
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data
        if data is None:
            data = Path(tmp) / "data"
            synthesize(data, subjects=BATCH, poses_per_subject=1, seed=11, workers=2, progress=False)
            (data / "dataset.json").unlink()  # all scans in train
        dataset = ScanDataset(data, split="train", config=config.sampling, seed=t.seed, body=body, progress=False)
        batch = min(BATCH, dataset.num_scans)
        loader = make_loader(dataset, batch_size=batch, shuffle=True, seed=t.seed, drop_last=True)
        batches = []
        epoch = 0
        while len(batches) < args.warmup + args.steps:
            from gdna_cli.data.dataset import set_loader_epoch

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
            start = "the trained weights and optimiser of " + str(args.checkpoint)
        else:
            warm_up_skinning(base, targets, dataset.betas, config, torch.Generator().manual_seed(2))
            warm_up_occupancy(base, targets, dataset.betas, config, torch.Generator().manual_seed(3))
            start = "warmed-up weights"
            optimizer_state, first_step = None, 0
        rows = {}
        for name, bf16 in (("float32", False), ("bf16 autocast", True)):
            cfg = dataclasses.replace(config, train=dataclasses.replace(t, bf16_autocast=bf16))
            rows[name] = run_steps(copy.deepcopy(base), targets, cfg, batches, args.steps, args.warmup, optimizer_state,
                                   first_step)
    fp, bf = rows["float32"], rows["bf16 autocast"]
    print(f"stage-one training step, cpu-small, batch {batch} x "
          f"{config.sampling.near_per_step + config.sampling.uniform_per_step} "
          f"points, {args.threads} threads, {args.steps} timed steps after {args.warmup}, from {start}")
    print(f"{'precision':>14} {'s/step':>8} {'speed-up':>9} {'target/actual':>14} {'occ loss first':>15} {'occ loss last':>14}")
    for name, (sec, occ) in rows.items():
        print(f"{name:>14} {sec:>8.3f} {fp[0] / sec:>9.2f} {TARGET_SECONDS / sec:>14.2f} {occ[0]:>15.5f} {occ[-1]:>14.5f}")
    print(json.dumps({"benchmark": "train_step", "batch": batch, "threads": args.threads, "steps": args.steps,
                      "from_checkpoint": args.checkpoint is not None,
                      "seconds_per_step_fp32": round(fp[0], 3), "seconds_per_step_bf16": round(bf[0], 3),
                      "bf16_speedup": round(fp[0] / bf[0], 3), "occupancy_loss_first_fp32": round(fp[1][0], 5),
                      "occupancy_loss_first_bf16": round(bf[1][0], 5), "occupancy_loss_last_fp32": round(fp[1][-1], 5),
                      "occupancy_loss_last_bf16": round(bf[1][-1], 5), "target_seconds": TARGET_SECONDS,
                      "meets_target": min(fp[0], bf[0]) <= TARGET_SECONDS}))


if __name__ == "__main__":
    main()

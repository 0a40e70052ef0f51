"""``gdna train``: the stage-one training loop over the scans, with checkpoints, resume and DDP.

The losses, warm-ups and schedule are train.coarse's, the checkpoints train.checkpoints',
the process group train.ddp's and the final metrics evaluate.stage_one's. Under ``torchrun``
the same command runs DDP (gloo on CPU, nccl on GPU); only rank 0 logs and writes.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch

from gdna_cli.config import Config
from gdna_cli.errors import GdnaError
from gdna_cli.fileio import atomic_output, ensure_output_dir
from gdna_cli.model.targets import body_targets
from gdna_cli.train.averaging import WeightAverage
from gdna_cli.train.checkpoints import (
    CHECKPOINT_NAME,
    check_scans,
    checkpoint_state,
    fitting,
    open_run,
    restore,
    save_checkpoint,
    schedule_changes,
    tidy_resumed_run,
    weights_digest,
)
from gdna_cli.train.coarse import StageOneLoss, learning_rate, make_optimizer, set_learning_rates, warm_up
from gdna_cli.train.ddp import Distributed, main_first, setup_distributed, wrap_module
from gdna_cli.train.stopping import stop_on_signals

LOG_NAME = "log.jsonl"


def train(data_dir: Path, out_dir: Path, config: Config, *, max_steps: int | None = None, resume: bool = False,
          device: str | None = None, progress: bool = True) -> dict:
    """Stage one. Writes RUN/checkpoint.pt, log.jsonl, loss.png, model.pt and metrics.json.

    Returns the metrics (rank 0) or {"rank", "weights_sha256"} (the other ranks of a DDP run).
    """
    from gdna_cli.body import RIG, load_body_model
    from gdna_cli.data.dataset import make_loader
    from gdna_cli.devices import choose_device
    from gdna_cli.model.fields import GDNAModel

    dev = choose_device(device)
    # Softplus(beta=100) underflows into denormal floats, which run 10-100x slower on x86 CPUs.
    torch.set_flush_denormal(True)
    dist = setup_distributed(dev)
    t = config.train
    steps_total = max_steps if max_steps is not None else t.max_steps
    out_dir = Path(out_dir)
    ckpt_path = out_dir / CHECKPOINT_NAME
    state = open_run(out_dir, config, resume)
    if dist.main:
        for change in schedule_changes(state, config):  # the learning rate follows the new length from here on
            print(f"resuming at step {state['step']} with a new schedule: {change}", file=sys.stderr)

    body = load_body_model()
    dataset = _training_scans(data_dir, config, body, RIG, dist, progress)
    check_scans(state, dataset.ids, ckpt_path, data_dir)
    if dist.main:  # only once the data is usable: a failing run leaves no empty run folder
        ensure_output_dir(out_dir)
    batch = min(t.batch_size, dataset.num_scans)
    loader = make_loader(dataset, batch_size=max(batch // dist.world, 1), shuffle=True, seed=t.seed,
                         num_workers=t.workers, distributed=dist.world > 1, drop_last=True)
    targets = body_targets(body, dataset.betas, t.bone_samples_per_bone, t.skinning_prior, t.seed).to(dev)

    torch.manual_seed(t.seed)
    model = GDNAModel(config.model, body.num_bones, len(dataset.betas[0]), dataset.num_scans, body.bone_names).to(dev)
    optimizer = make_optimizer(model, config)
    step, epoch, position, seconds = 0, 0, 0, 0.0
    if state is not None:
        step, epoch, position, seconds = restore(state, model, optimizer, ckpt_path)
    else:
        warm_up(model, targets, dataset.betas.to(dev), config)
    noise = torch.Generator().manual_seed(t.seed + 1)
    if state is not None:
        with fitting(ckpt_path):
            noise.set_state(state["rng"]["warp"])
    runner = wrap_module(StageOneLoss(model, targets, config, noise), dist)
    # after DDP's broadcast of rank 0's weights, so every rank averages the same weights
    with fitting(ckpt_path):
        average = _weight_average(model, t.weight_average_decay, state)

    def checkpoint() -> None:
        if dist.main:
            save_checkpoint(ckpt_path, checkpoint_state(config, model, optimizer, step=step, epoch=epoch, position=position,
                                                         seconds=seconds, ids=dataset.ids, noise=noise, average=average))

    if state is not None and dist.main:
        tidy_resumed_run(out_dir, out_dir / LOG_NAME, step)
    log = (out_dir / LOG_NAME).open("a") if dist.main else None
    bar = _progress(progress and dist.main, steps_total, step)
    last_ckpt = time.perf_counter()
    batches = _batches(loader, epoch, position + 1 if state is not None else 0)
    with stop_on_signals() as stop:
        try:
            while stop.another_step(step, steps_total, dist):
                epoch, position, data = next(batches)
                started = time.perf_counter()
                losses = _optimise(runner, model, optimizer, average, {k: v.to(dev) for k, v in data.items()}, step, config,
                                   ckpt_path)
                step += 1
                seconds += time.perf_counter() - started
                if log is not None and (step % t.log_every == 0 or step == steps_total):
                    _write_log_line(log, step, epoch, seconds, losses, config)
                if bar is not None:
                    bar.update(step, losses, seconds / max(step, 1))
                if time.perf_counter() - last_ckpt > t.checkpoint_seconds:
                    checkpoint()
                    last_ckpt = time.perf_counter()
        finally:
            if bar is not None:
                bar.close()
            if log is not None:
                log.close()
        checkpoint()
    stop.raise_if_stopped(step, steps_total, ckpt_path)
    if average is not None:  # the model file and the metrics come from the averaged weights
        average.copy_to(model)
    digest = weights_digest(model)
    if not dist.main:
        return {"rank": dist.rank, "weights_sha256": digest}
    return _finish(out_dir, Path(data_dir), model, dataset, targets, body, config, dist,
                   {"steps": step, "seconds_per_step": seconds / max(step, 1)}, digest)


def _training_scans(data_dir: Path, config: Config, body, rig: str, dist: Distributed, progress: bool):
    """The train split as a ScanDataset (rank 0 prepares the caches first); GdnaError when empty or of another rig."""
    from gdna_cli.data.dataset import ScanDataset

    with main_first(dist):
        dataset = ScanDataset(data_dir, split="train", config=config.sampling, seed=config.train.seed, body=body,
                              prepare=dist.main or dist.world == 1, progress=progress and dist.main)
    if dataset.num_scans == 0:
        raise GdnaError(f"{data_dir}: no training scans")
    if any(e.params.rig != rig for e in dataset.entries):
        raise GdnaError(f"{data_dir}: scans of another rig than {rig!r}")
    return dataset


def _weight_average(model: torch.nn.Module, decay: float, state: dict | None) -> WeightAverage | None:
    """The weight average (None when ``decay`` is 0), resumed from the checkpoint's when there is one."""
    average = WeightAverage(model, decay) if decay > 0 else None
    if average is not None and state is not None:
        average.load_state_dict(state["average"])
    return average


def _batches(loader, epoch: int, skip: int):
    """Iterate (epoch, position, batch) forever, starting at position ``skip`` of ``epoch``."""
    from gdna_cli.data.dataset import set_loader_epoch

    while True:
        set_loader_epoch(loader, epoch)
        for position, batch in enumerate(loader):
            if position < skip:
                continue
            yield epoch, position, batch
        epoch, skip = epoch + 1, 0


def _optimise(runner, model: torch.nn.Module, optimizer: torch.optim.Optimizer, average: WeightAverage | None, data: dict,
              step: int, config: Config, ckpt_path: Path) -> dict:
    """One training step on a batch (already on the device): scheduled rates, losses, clipped Adam step, average.

    Returns the losses; GdnaError, naming the last good checkpoint, when the loss is not finite.
    """
    set_learning_rates(optimizer, step, config)
    losses = runner(data, step)
    if not torch.isfinite(losses["total"]):
        values = ", ".join(f"{k} {float(v.detach()):.4g}" for k, v in losses.items())
        raise GdnaError(f"training stopped at step {step + 1}: the loss became non-finite ({values}); "
                        f"the last good checkpoint is {ckpt_path}")
    optimizer.zero_grad(set_to_none=True)
    losses["total"].backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), config.train.grad_clip)
    optimizer.step()
    if average is not None:
        average.update(model)
    return losses


def _write_log_line(log, step: int, epoch: int, seconds: float, losses: dict, config: Config) -> None:
    """One JSON line after ``step`` steps: step, epoch, rate, seconds per step and every loss."""
    record = {"step": step, "epoch": epoch, "lr": learning_rate(step - 1, config),
              "seconds_per_step": seconds / step, **{k: round(float(v.detach()), 6) for k, v in losses.items()}}
    log.write(json.dumps(record) + "\n")
    log.flush()


def _finish(out_dir: Path, data_dir: Path, model, dataset, targets, body, config: Config, dist: Distributed, counts: dict,
            digest: str) -> dict:
    """Rank 0 after the last step: loss.png, model.pt and metrics.json (returned)."""
    from gdna_cli.evaluate.stage_one import posed_iou, skinning_l1
    from gdna_cli.formats.modelfile import write_model_file
    from gdna_cli.train.plots import write_loss_plot

    write_loss_plot(out_dir / LOG_NAME, out_dir / "loss.png")
    write_model_file(out_dir / "model.pt", model, config, body.bone_names, dataset.betas, dataset.ids)
    model.eval()
    metrics = {**counts, "scans": dataset.num_scans, "world_size": dist.world, "weights_sha256": digest,
               "posed_iou_train": posed_iou(model, dataset, targets, config, config.train.seed),
               "skinning_l1_vs_gt": skinning_l1(model, dataset, data_dir)}
    with atomic_output(out_dir / "metrics.json") as tmp:
        tmp.write_text(json.dumps(metrics, indent=1) + "\n")
    return metrics


class _progress:
    """A rich progress bar with step, losses, steps per second and ETA (None when disabled)."""

    def __new__(cls, enabled: bool, total: int, start: int):
        if not enabled:
            return None
        return super().__new__(cls)

    def __init__(self, enabled: bool, total: int, start: int):
        from gdna_cli.progress import progress_bar

        self.progress = progress_bar(transient=False, info=True)
        self.task = self.progress.add_task("train", total=total, completed=start, info="")
        self.progress.start()

    def update(self, step: int, losses: dict, seconds_per_step: float) -> None:
        total, occ = float(losses["total"].detach()), float(losses["occupancy"].detach())
        info = f"loss {total:.4f} occ {occ:.4f} {1 / max(seconds_per_step, 1e-9):.2f} it/s"
        self.progress.update(self.task, completed=step, info=info)

    def close(self) -> None:
        self.progress.stop()

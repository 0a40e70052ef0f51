"""``gdna train``: stage one (coarse shape, skinning, body-size warp), checkpoints, resume, DDP.

One step over a batch of scans:
  posed occupancy BCE at 2000 near-surface + 250 uniform points per scan
  + (first aux_steps steps, the reference's first epoch) bone occupancy (points on bones are inside) and joint skinning (half on each
    adjacent bone at joints)
  + warp loss (shaped canonical body vertices -> the neutral body's) + latent L2,
weighted as in the reference (config.TrainConfig). Adam, gradient clipping, cosine schedule.

Checkpoints (``RUN/checkpoint.pt``) are written atomically every few minutes and at the end;
``--resume`` continues bit-exactly: sample randomness derives from (seed, epoch, index) and the
checkpoint keeps the position within the epoch. Under ``torchrun`` the same command runs DDP
(gloo on CPU, nccl on GPU); only rank 0 logs and writes.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from gdna_cli.train.averaging import WeightAverage
from gdna_cli.config import Config
from gdna_cli.errors import GdnaError
from gdna_cli.fileio import atomic_output, ensure_output_dir
from gdna_cli.formats.modelfile import write_model_file
from gdna_cli.model.targets import BodyTargets, body_targets

CHECKPOINT_VERSION = 3  # 2: two optimizer groups (networks, latent codes); 3: the shared feature grid
CHECKPOINT_NAME = "checkpoint.pt"
LOG_NAME = "log.jsonl"
EVAL_CHUNK = 4096  # posed points per evaluation call


@dataclasses.dataclass
class Distributed:
    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device: torch.device) -> Distributed:
    """Join the process group when started by torchrun (WORLD_SIZE > 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Distributed(dist.get_rank(), dist.get_world_size())


# --------------------------------------------------------------------------------------
# Losses
# --------------------------------------------------------------------------------------


def step_losses(core, batch: dict, targets: BodyTargets, config: Config, step: int, generator: torch.Generator) -> dict:
    """All stage-one losses for one batch at a step (0-based). Returns a dict of scalar tensors incl. 'total'."""
    t = config.train
    index = batch["index"]
    betas = batch["betas"]
    transforms = batch["bone_transforms"] @ torch.linalg.inv(targets.canonical[index])  # canonical -> posed
    z = core.z_shape(index)
    with torch.autocast(betas.device.type, dtype=torch.bfloat16, enabled=t.bf16_autocast):
        volume = core.features(z).float()
    query = core.posed_occupancy(batch["points"], transforms, betas, z, volume, bf16=t.bf16_autocast)
    # Points without any valid root carry no gradient (their logit is a constant): leave them out,
    # so the loss measures what the model can learn at this step.
    found = query.roots.valid.any(-1)
    losses = {"occupancy": F.binary_cross_entropy_with_logits(query.logits[found], batch["occupancy"][found])}
    total = t.w_occupancy * losses["occupancy"]
    if step < t.aux_steps:
        bone_logits, _ = core.occupancy_logits(targets.bone_points[index], betas, volume)
        losses["bone_occupancy"] = F.binary_cross_entropy_with_logits(bone_logits, torch.ones_like(bone_logits))
        w = core.skinning_weights(targets.joint_points[index], betas, z)
        losses["joint_skinning"] = F.mse_loss(w, targets.joint_weights.expand_as(w))  # as SNARF's joint loss
        total = total + t.w_bone_occupancy * losses["bone_occupancy"] + t.w_joint_skinning * losses["joint_skinning"]
    if step < t.body_skinning_steps and t.w_body_skinning > 0 and targets.prior_points.shape[1] > 0:
        pick = torch.randint(targets.prior_points.shape[1], (t.warp_vertices,), generator=generator)
        w_body = core.skinning_weights(targets.prior_points[index][:, pick], betas, z)
        losses["body_skinning"] = F.mse_loss(w_body, targets.prior_weights[index][:, pick])
        total = total + t.w_body_skinning * losses["body_skinning"]
    losses["warp"] = warp_loss(core, targets, index, betas, t.warp_vertices, generator)
    losses["latent"] = (z**2).sum(-1).mean()
    total = total + t.w_warp * losses["warp"] + t.w_latent * losses["latent"]
    losses["total"] = total
    losses["valid_roots"] = found.float().mean().detach()
    return losses


class StageOneLoss(torch.nn.Module):
    """The model with its stage-one losses as one module, so that DDP wraps a single forward.

    forward(batch, step) -> the dict of :func:`step_losses`.
    """

    def __init__(self, core, targets: BodyTargets, config: Config, generator: torch.Generator):
        super().__init__()
        self.core = core
        self.targets = targets
        self.config = config
        self.generator = generator

    def forward(self, batch: dict, step: int) -> dict:
        return step_losses(self.core, batch, self.targets, self.config, step, self.generator)


def warp_loss(core, targets: BodyTargets, index: torch.Tensor, betas: torch.Tensor, count: int,
              generator: torch.Generator) -> torch.Tensor:
    """MSE between warped shaped body vertices and the neutral body's (reference). index, betas: (B,), (B, 6)."""
    pick = torch.randint(targets.body_vertices.shape[1], (count,), generator=generator)
    warped = core.warp(targets.body_vertices[index][:, pick], betas[:, None].expand(-1, count, -1))
    return F.mse_loss(warped, targets.neutral_vertices[pick].expand_as(warped))


def warm_up_skinning(core, targets: BodyTargets, betas: torch.Tensor, config: Config, generator: torch.Generator) -> float:
    """Fit the size warp and the skinning field (nothing else) to the body before step one.

    Ours, not the reference's: with random initial weights the first correspondences are
    meaningless and the occupancy cannot start to learn. A few hundred cheap steps fit the warp
    to its loss and the skinning field, on warped points, to the skinning prior (body weights
    around the body), so the search finds sensible roots from step one. With the warp still the
    identity, one field could not serve bodies of different sizes. Returns the final prior MSE.
    """
    t = config.train
    if t.skinning_warmup_steps <= 0 or targets.prior_points.shape[1] == 0:
        return float("nan")
    opt = torch.optim.Adam([*core.skinning.parameters(), *core.warp.parameters()], lr=t.skinning_warmup_lr)
    z = core.z_shape.weight.detach()
    everyone = torch.arange(len(betas), device=betas.device)
    loss = torch.tensor(float("nan"))
    for _ in range(t.skinning_warmup_steps):
        pick = torch.randint(targets.prior_points.shape[1], (t.warp_vertices,), generator=generator)
        with torch.no_grad():
            x = core.warp(targets.prior_points[:, pick], betas[:, None].expand(-1, len(pick), -1))
        w = core.skinning(x, z[:, None].expand(-1, len(pick), -1))
        loss = F.mse_loss(w, targets.prior_weights[:, pick])
        total = loss + t.w_warp * warp_loss(core, targets, everyone, betas, t.warp_vertices, generator)
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
    return float(loss.detach())


def warm_up_occupancy(core, targets: BodyTargets, betas: torch.Tensor, config: Config, generator: torch.Generator) -> float:
    """Fit the occupancy field, the generator (latent codes at zero) and the shared grid to the naked canonical bodies.

    Ours, not the reference's (whose bone-occupancy loss is a weak form of it): the occupancy
    then starts from a body and training only has to learn the clothes and hair. Returns the
    final BCE.
    """
    t = config.train
    if t.occupancy_warmup_steps <= 0 or targets.occupancy_points.shape[1] == 0:
        return float("nan")
    groups = [{"params": [*core.occupancy.parameters(), *core.generator.parameters()], "lr": t.occupancy_warmup_lr}]
    if core.shared_grid is not None:  # the grid keeps its ratio to the networks' rate (lr_grid / lr)
        groups.append({"params": [core.shared_grid], "lr": t.occupancy_warmup_lr * t.lr_grid / t.lr})
    opt = torch.optim.Adam(groups)
    z = core.z_shape.weight.detach()
    if bool(z.any()):
        raise ValueError("the occupancy warm-up expects the latent codes at their zero initialisation")
    loss = torch.tensor(float("nan"))
    count = config.sampling.near_per_step
    for _ in range(t.occupancy_warmup_steps):
        pick = torch.randint(targets.occupancy_points.shape[1], (count,), generator=generator)
        volume = core.features(z[:1]).expand(len(z), -1, -1, -1, -1)  # the codes are all zero here
        logits, _ = core.occupancy_logits(targets.occupancy_points[:, pick], betas, volume)
        loss = F.binary_cross_entropy_with_logits(logits, targets.occupancy_labels[:, pick])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return float(loss.detach())


def learning_rate(step: int, config: Config, base: float | None = None) -> float:
    """The cosine schedule at a step (0-based) for a group whose initial rate is ``base`` (default: ``train.lr``)."""
    t = config.train
    progress = min(step / max(t.lr_decay_steps, 1), 1.0)
    return (t.lr if base is None else base) * (t.lr_min_ratio + (1 - t.lr_min_ratio) * 0.5 * (1 + math.cos(math.pi * progress)))


def make_optimizer(core, config: Config) -> torch.optim.Adam:
    """Adam over the networks at ``train.lr``, the latent codes at ``train.lr_latent`` and the
    shared feature grid (when the model has one) at ``train.lr_grid``.

    Each group keeps its initial rate as ``base_lr`` for :func:`set_learning_rates`.
    """
    t = config.train
    latents = [core.z_shape.weight, core.z_detail.weight]
    grids = [core.shared_grid] if core.shared_grid is not None else []
    ids = {id(p) for p in latents + grids}
    networks = [p for p in core.parameters() if id(p) not in ids]
    groups = [{"params": networks, "lr": t.lr, "base_lr": t.lr},
              {"params": latents, "lr": t.lr_latent, "base_lr": t.lr_latent}]
    if grids:
        groups.append({"params": grids, "lr": t.lr_grid, "base_lr": t.lr_grid})
    return torch.optim.Adam(groups)


def set_learning_rates(optimizer: torch.optim.Optimizer, step: int, config: Config) -> None:
    for group in optimizer.param_groups:
        group["lr"] = learning_rate(step, config, group["base_lr"])


# --------------------------------------------------------------------------------------
# Checkpoints and the model file
# --------------------------------------------------------------------------------------


def weights_digest(module: torch.nn.Module) -> str:
    """SHA-256 of every parameter and buffer, in state-dict order (ranks of a DDP run must agree)."""
    import hashlib

    h = hashlib.sha256()
    for name, value in module.state_dict().items():
        h.update(name.encode())
        h.update(value.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def save_checkpoint(path: Path, state: dict) -> None:
    with atomic_output(path) as tmp:
        torch.save(state, tmp)


def truncate_log(path: Path, step: int) -> None:
    """Drop the log lines of steps after ``step`` (the resumed checkpoint's): a killed run logged them, a resumed one redoes them.

    A last line cut short by the kill is dropped too.
    """
    if not path.exists():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and record.get("step", 0) <= step:
            kept.append(line)
    with atomic_output(path) as tmp:
        tmp.write_text("".join(line + "\n" for line in kept))


def load_checkpoint(path: Path) -> dict:
    """Read a checkpoint safely; one-line GdnaError if it is missing, corrupt or foreign."""
    if not path.exists():
        raise GdnaError(f"{path}: no checkpoint to resume from")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated zip, pickle with objects, not a torch file
        raise GdnaError(f"{path}: not a readable gdna checkpoint ({type(exc).__name__})") from None
    if not isinstance(state, dict) or state.get("kind") != "gdna-checkpoint" or state.get("version") != CHECKPOINT_VERSION:
        raise GdnaError(f"{path}: not a gdna-cli checkpoint (or from another version)")
    return state


# --------------------------------------------------------------------------------------
# Evaluation
# --------------------------------------------------------------------------------------


def posed_iou(core, dataset, targets: BodyTargets, config: Config, seed: int) -> float:
    """IoU of posed occupancy on the training scans at fresh (held-out) query points."""
    from gdna_cli.geometry import sample_surface
    from gdna_cli.data.scans import load_scan_mesh
    from gdna_cli.geometry import inside

    ious = []
    for i, entry in enumerate(dataset.entries):
        verts, faces = load_scan_mesh(entry.mesh_path)
        rng = np.random.default_rng([seed, 7919, i])  # distinct from every training draw
        n = config.train.eval_points
        near, _, _ = sample_surface(verts, faces, n // 2, rng)
        near = near + rng.normal(0.0, config.sampling.near_sigma, near.shape)
        lo, hi = verts.min(0) - config.sampling.uniform_padding, verts.max(0) + config.sampling.uniform_padding
        pts = np.concatenate([near, rng.uniform(lo, hi, (n - n // 2, 3))])
        gt = inside(verts, faces, pts)
        index = torch.tensor([i])
        betas = dataset.betas[index]
        transforms = dataset.bone_transforms[index] @ torch.linalg.inv(targets.canonical[index])
        with torch.no_grad():
            z = core.z_shape(index)
            volume = core.features(z)
            pred = []
            for s in range(0, len(pts), EVAL_CHUNK):
                x = torch.from_numpy(pts[s : s + EVAL_CHUNK]).float()[None]
                pred.append(core.posed_occupancy(x, transforms, betas, z, volume, with_gradients=False).logits[0] > 0)
        pred = torch.cat(pred).numpy()
        ious.append((pred & gt).sum() / max((pred | gt).sum(), 1))
    return float(np.mean(ious))


def skinning_l1(core, dataset, data_dir: Path, max_vertices: int = 20000) -> float | None:
    """Mean L1 between learned and GT weights on the GT canonical surface (synthetic sets only)."""
    errors = []
    for i, entry in enumerate(dataset.entries):
        gt_path = data_dir / "gt" / f"{entry.id}.npz"
        if not gt_path.exists():
            continue
        with np.load(gt_path, allow_pickle=False) as gt:
            verts = gt["canonical_vertices"]
            idx, val = gt["weight_index"].astype(np.int64), gt["weight_value"]
        pick = np.random.default_rng(i).choice(len(verts), size=min(max_vertices, len(verts)), replace=False)
        dense = np.zeros((len(pick), core.skinning.mlp.out.out_features), np.float32)
        np.put_along_axis(dense, idx[pick], val[pick], 1)
        with torch.no_grad():
            w = core.skinning_weights(torch.from_numpy(verts[pick])[None], dataset.betas[i : i + 1], core.z_shape(torch.tensor([i])))[0]
        errors.append(float((w - torch.from_numpy(dense)).abs().sum(-1).mean()))
    return float(np.mean(errors)) if errors else None


# --------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------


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


def train(data_dir: Path, out_dir: Path, config: Config, *, max_steps: int | None = None, resume: bool = False,
          device: str | None = None, progress: bool = True) -> dict:
    """Stage one. Writes RUN/checkpoint.pt, log.jsonl, loss.png, model.pt and metrics.json."""
    from gdna_cli.body import RIG, load_body_model
    from gdna_cli.data.dataset import ScanDataset, make_loader
    from gdna_cli.devices import choose_device
    from gdna_cli.model.fields import GDNAModel
    from gdna_cli.train.plots import write_loss_plot

    dev = choose_device(device)
    # Softplus(beta=100) underflows into denormal floats, which run 10-100x slower on x86 CPUs.
    torch.set_flush_denormal(True)
    dist = setup_distributed(dev)
    t = config.train
    steps_total = max_steps if max_steps is not None else t.max_steps
    out_dir = ensure_output_dir(out_dir) if dist.main else Path(out_dir)
    ckpt_path = out_dir / CHECKPOINT_NAME
    state = load_checkpoint(ckpt_path) if resume else None
    if state is not None and state["config"] != config.to_dict():
        raise GdnaError(f"{ckpt_path}: was trained with another config; resume with the same --config")
    if not resume and ckpt_path.exists():
        raise GdnaError(f"{out_dir}: holds a run already; pass --resume to continue it or choose another --out")

    body = load_body_model()
    if dist.world > 1 and not dist.main:
        torch.distributed.barrier()  # rank 0 prepares the caches first
    dataset = ScanDataset(data_dir, split="train", config=config.sampling, seed=t.seed, body=body,
                          prepare=dist.main or dist.world == 1, progress=progress and dist.main)
    if dist.world > 1 and dist.main:
        torch.distributed.barrier()
    if dataset.num_scans == 0:
        raise GdnaError(f"{data_dir}: no training scans")
    if any(e.params.rig != RIG for e in dataset.entries):
        raise GdnaError(f"{data_dir}: scans of another rig than {RIG!r}")
    if state is not None and state["ids"] != dataset.ids:
        raise GdnaError(f"{ckpt_path}: was trained on other scans than {data_dir}")
    batch = min(t.batch_size, dataset.num_scans)
    loader = make_loader(dataset, batch_size=max(batch // dist.world, 1), shuffle=True, seed=t.seed,
                         num_workers=t.workers, distributed=dist.world > 1, drop_last=True)
    targets = body_targets(body, dataset.betas, t.bone_samples_per_bone, t.skinning_prior, t.seed).to(dev)

    torch.manual_seed(t.seed)
    model = GDNAModel(config.model, body.num_bones, len(dataset.betas[0]), dataset.num_scans, body.bone_names).to(dev)
    optimizer = make_optimizer(model, config)
    step, epoch, position, seconds = 0, 0, 0, 0.0
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, epoch, position, seconds = state["step"], state["epoch"], state["position"], state["seconds"]
        torch.set_rng_state(state["rng"]["torch"])
    if state is None:
        warm_up_skinning(model, targets, dataset.betas.to(dev), config, torch.Generator().manual_seed(t.seed + 2))
        warm_up_occupancy(model, targets, dataset.betas.to(dev), config, torch.Generator().manual_seed(t.seed + 3))
    core = model
    noise = torch.Generator().manual_seed(t.seed + 1)
    if state is not None:
        noise.set_state(state["rng"]["warp"])
    runner = StageOneLoss(core, targets, config, noise)
    if dist.world > 1:  # z_detail is unused in stage one
        runner = torch.nn.parallel.DistributedDataParallel(runner, find_unused_parameters=True)
    # after DDP's broadcast of rank 0's weights, so every rank averages the same weights
    average = WeightAverage(model, t.weight_average_decay) if t.weight_average_decay > 0 else None
    if average is not None and state is not None:
        average.load_state_dict(state["average"])

    def checkpoint() -> None:
        if dist.main:
            save_checkpoint(ckpt_path, {
                "kind": "gdna-checkpoint", "version": CHECKPOINT_VERSION, "config": config.to_dict(),
                "model": core.state_dict(), "optimizer": optimizer.state_dict(), "step": step, "epoch": epoch,
                "position": position, "seconds": seconds, "ids": dataset.ids,
                "rng": {"torch": torch.get_rng_state(), "warp": noise.get_state()},
                **({"average": average.state_dict()} if average is not None else {}),
            })

    if state is not None and dist.main:
        truncate_log(out_dir / LOG_NAME, step)
        for stale in out_dir.glob(".*.tmp"):  # temp files of writes a kill interrupted
            stale.unlink(missing_ok=True)
    log = (out_dir / LOG_NAME).open("a") if dist.main else None
    bar = _progress(progress and dist.main, steps_total, step)
    last_ckpt = time.perf_counter()
    batches = _batches(loader, epoch, position + 1 if state is not None else 0)
    try:
        while step < steps_total:
            epoch, position, data = next(batches)
            started = time.perf_counter()
            set_learning_rates(optimizer, step, config)
            data = {k: v.to(dev) for k, v in data.items()}
            losses = runner(data, step)
            if not torch.isfinite(losses["total"]):
                values = ", ".join(f"{k} {float(v.detach()):.4g}" for k, v in losses.items())
                raise GdnaError(f"training stopped at step {step + 1}: the loss became non-finite ({values}); "
                                f"the last good checkpoint is {ckpt_path}")
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), t.grad_clip)
            optimizer.step()
            if average is not None:
                average.update(model)
            step += 1
            seconds += time.perf_counter() - started
            if log is not None and (step % t.log_every == 0 or step == steps_total):
                record = {"step": step, "epoch": epoch, "lr": learning_rate(step - 1, config),
                          "seconds_per_step": seconds / step, **{k: round(float(v.detach()), 6) for k, v in losses.items()}}
                log.write(json.dumps(record) + "\n")
                log.flush()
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
    if average is not None:  # the model file and the metrics come from the averaged weights
        average.copy_to(core)
    digest = weights_digest(core)
    if not dist.main:
        return {"rank": dist.rank, "weights_sha256": digest}
    write_loss_plot(out_dir / LOG_NAME, out_dir / "loss.png")
    write_model_file(out_dir / "model.pt", core, config, body.bone_names, dataset.betas, dataset.ids)
    core.eval()
    metrics = {"steps": step, "seconds_per_step": seconds / max(step, 1), "scans": dataset.num_scans,
               "world_size": dist.world, "weights_sha256": digest,
               "posed_iou_train": posed_iou(core, dataset, targets, config, t.seed),
               "skinning_l1_vs_gt": skinning_l1(core, dataset, Path(data_dir))}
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
